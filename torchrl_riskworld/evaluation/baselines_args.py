"""The baselines command line, importable without torch: :class:`BaselinesArgs`, :func:`parse_args` and the
names of Table 2's methods (:data:`METHODS`, the choices of ``--methods`` and of the evaluation's
``--baselines``).

``python -m torchrl_riskworld.evaluation.baselines --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.evaluation.baselines`, which fits and scores the methods and imports torch; its
``BASELINES`` and ``FITTED`` hold the methods under these names.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass
from torchrl_riskworld.evaluation.arguments import BenchmarkArgs

__all__ = ["METHODS", "PROG", "BaselinesArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.evaluation.baselines"
DESCRIPTION = "Fit Table 2's baselines on train / val, score them like RiskBench on the test splits."
#: Every method of Table 2, in its row order: RiskBench's rules used as they are (``baselines.BASELINES``),
#: then those whose parameters are fitted on train / val first (``baselines.FITTED``).
METHODS = (
    "random",
    "range5",
    "range10",
    "kalman",
    "ttc",
    "probe",
    "probe_no_ego",
    "history_probe",
    "future",
    "reaction_future",
)


@dataclass(kw_only=True)
class BaselinesArgs(BenchmarkArgs):
    """The baselines command's options; every field is a command-line flag (``--field-name``)."""

    methods: list[str] | None = option(
        None, "default: all (the probe only with scikit-learn installed)", nargs="+", choices=METHODS
    )
    out: Path | None = option(None, "write {split}/{method}/{type}.json and metrics.json here")


def parse_args(argv: list[str] | None = None) -> BaselinesArgs:
    """A :class:`BaselinesArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        BaselinesArgs, argv, prog=PROG, description=DESCRIPTION, formatter_class=argparse.HelpFormatter
    )
