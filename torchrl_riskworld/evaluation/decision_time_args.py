"""The decision-time command line, importable without torch: :class:`DecisionTimeArgs` and :func:`parse_args`.

``python -m torchrl_riskworld.evaluation.decision_time --help`` (and a wrong flag) is answered from here
before :mod:`torchrl_riskworld.evaluation.decision_time`, which fits the methods and imports torch.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass
from torchrl_riskworld.evaluation.arguments import BenchmarkArgs
from torchrl_riskworld.evaluation.baselines_args import METHODS

__all__ = ["DEFAULT_METHODS", "PROG", "DecisionTimeArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.evaluation.decision_time"
DESCRIPTION = (
    "On look-alike clips: how well each method tells the risky branch's decision actor from the negative "
    "branch's, per bin of time to the decision t - t_d (AUROC and flag rates, clip-bootstrap intervals)."
)
#: The rows analysed by default: the rule, the probes with and without history, the future-aware reference.
DEFAULT_METHODS = ("ttc", "probe", "history_probe", "future")


@dataclass(kw_only=True)
class DecisionTimeArgs(BenchmarkArgs):
    """The decision-time command's options; every field is a command-line flag (``--field-name``)."""

    methods: list[str] = option(
        list(DEFAULT_METHODS),
        "Table 2's rows to analyse (default: ttc probe history_probe future)",
        nargs="+",
        choices=METHODS,
    )
    results: Path | None = option(
        None,
        "analyse the predictions an evaluation command wrote ({split}/{method}/{type}.json of its --out, "
        "scores from {method}/scores/ where written) instead of fitting --methods",
    )
    start: float = option(-2.0, "first bin's start, t - t_d [s] (default -2)")
    stop: float = option(3.0, "last bin's end, t - t_d [s] (default 3)")
    bin_width: float = option(0.25, "bin width [s] (default 0.25)")
    resamples: int = option(1000, "clip-bootstrap resamples (default 1000)")
    seed: int = option(0, "bootstrap seed (default 0)")
    out: Path | None = option(None, "write decision_time.json here")

    def __post_init__(self) -> None:
        if self.resamples < 1:
            raise ValueError(f"resamples must be >= 1, got {self.resamples}")


def parse_args(argv: list[str] | None = None) -> DecisionTimeArgs:
    """A :class:`DecisionTimeArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        DecisionTimeArgs, argv, prog=PROG, description=DESCRIPTION, formatter_class=argparse.HelpFormatter
    )
