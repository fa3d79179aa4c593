"""The analysis command line, importable without torch: :class:`AnalysisArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.experiments analysis --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.experiments.analysis`, which runs what it parses, imports torch; the description
is that module's docstring, read from its source.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import module_docstring, option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import TEST_SPLITS
from torchrl_riskworld.evaluation.arguments import DataArgs, FigureArgs, ForceArgs, ModelArgs

__all__ = ["AnalysisArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.experiments.analysis"


@dataclass(kw_only=True)
class AnalysisArgs(FigureArgs, ForceArgs, DataArgs, ModelArgs):
    """The analysis command's options; every field is a command-line flag (``--field-name``)."""

    split: str = option("test", "split reported (default: test)", choices=["train", *TEST_SPLITS])
    val_split: str = option(
        "val", "split of the threshold sweep, where η is chosen (default: val)", choices=["train", "val"]
    )
    out: Path = option(help="writes OUT/analysis.json and OUT/figures/*.png")


def parse_args(argv: list[str] | None = None) -> AnalysisArgs:
    """A :class:`AnalysisArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        AnalysisArgs, argv, prog=PROG, description=module_docstring("torchrl_riskworld.experiments.analysis")
    )
