"""The decision-space command line, importable without torch: :class:`DecisionSpaceArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.experiments decision-space --help`` (and a wrong flag) is answered from here
before :mod:`torchrl_riskworld.experiments.decision_space`, which runs what it parses, imports torch; the
description is that module's docstring, read from its source.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import module_docstring, option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import SPLITS
from torchrl_riskworld.evaluation.arguments import DataArgs, FigureArgs, ForceArgs, ModelArgs

__all__ = ["DecisionSpaceArgs", "NUM_POINTS", "parse_args"]

PROG = "python -m torchrl_riskworld.experiments.decision_space"
#: Balanced points of the paper's Figure 4b.
NUM_POINTS = 1500


@dataclass(kw_only=True)
class DecisionSpaceArgs(FigureArgs, ForceArgs, DataArgs, ModelArgs):
    """The decision-space command's options; every field is a command-line flag (``--field-name``)."""

    split: str = option("test", "default: test", choices=SPLITS)
    points: int = option(NUM_POINTS, f"balanced points (default {NUM_POINTS})")
    seed: int = option(0, "seed of the sampling and of t-SNE (default 0)")
    perplexity: float = option(30.0, "t-SNE perplexity (default 30)")
    out: Path | None = option(None, "writes OUT/decision_space.json and .png")


def parse_args(argv: list[str] | None = None) -> DecisionSpaceArgs:
    """A :class:`DecisionSpaceArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        DecisionSpaceArgs,
        argv,
        prog=PROG,
        description=module_docstring("torchrl_riskworld.experiments.decision_space"),
    )
