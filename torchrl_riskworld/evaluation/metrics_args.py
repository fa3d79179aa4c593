"""The metrics command line, importable without torch: :class:`MetricsArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.evaluation.metrics --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.evaluation.metrics`, which scores the predictions and imports torch.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import SPLITS

__all__ = ["PROG", "MetricsArgs", "parse_args"]


@dataclass(kw_only=True)
class MetricsArgs:
    """The metrics command's options; every field is a command-line flag (``--field-name``)."""

    predictions: Path = option(help="directory of {type}.json predictions", metavar="DIR")
    metadata: Path | None = option(
        None,
        "RiskBench metadata directory holding GT_risk/, GT_critical_point/ and behavior/ (default: --data)",
        metavar="DIR",
    )
    data: Path | None = option(
        None,
        "the generated dataset the predictions are for: frames outside a clip are an error, the "
        "scenarios and frames of the split(s) not predicted are reported",
        metavar="DIR",
    )
    split: list[str] | None = option(
        None,
        "with --data: the split(s) the predictions are for (default: those of the predicted scenarios)",
        nargs="+",
        choices=SPLITS,
    )
    out: Path | None = option(None, "also write the JSON here (atomically)", metavar="FILE")


PROG = "python -m torchrl_riskworld.evaluation.metrics"
DESCRIPTION = (
    "RiskBench risk-identification metrics (TP/FP/FN/TN, precision, recall, F1, accuracy, PIC, "
    "FA, consistency over the last 1/2/3 s), computed as the benchmark computes them. Reads "
    "whichever of interactive.json, collision.json, obstacle.json and non-interactive.json "
    "the predictions directory holds, each {scenario: {frame: {actor_id: bool}}}."
)
EPILOG = (
    "Output: JSON {type: {...}, 'all': {f1, TP, FP, FN, TN}}; rates are fractions in [0, 1]. "
    "PIC and consistency are null for non-interactive; FA is given for non-interactive only. "
    "See docs/metrics.md."
)


def parse_args(argv: Sequence[str] | None = None) -> MetricsArgs:
    """A :class:`MetricsArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        MetricsArgs,
        argv,
        prog=PROG,
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.HelpFormatter,
    )
