"""The per-family scoring command line, importable without torch: :class:`FamilyScoresArgs` and
:func:`parse_args` (``--help`` and a wrong flag are answered before
:mod:`torchrl_riskworld.evaluation.family_scores` imports torch)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass
from torchrl_riskworld.evaluation.arguments import DataArgs

__all__ = ["PROG", "FamilyScoresArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.evaluation.family_scores"
DESCRIPTION = (
    "Score the predictions an evaluation command wrote (--out of evaluation.baselines or evaluation) per "
    "behaviour family of the dataset's clips (annotation extra['family']): All-F1 and per-type metrics."
)


@dataclass(kw_only=True)
class FamilyScoresArgs(DataArgs):
    """The per-family scoring command's options; every field is a command-line flag (``--field-name``)."""

    results: Path = option(help="an evaluation command's --out: {split}/{method}/{type}.json")
    frames: str = option(
        "all",
        "which frames are scored: all, or each look-alike clip's decision span (from t_d to the end of the "
        "branch's cue, before the ego reacts)",
        choices=("all", "decision"),
    )
    json: Path | None = option(None, "also write {split: {method: {family: metrics}}} to this file")


def parse_args(argv: list[str] | None = None) -> FamilyScoresArgs:
    """A :class:`FamilyScoresArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        FamilyScoresArgs, argv, prog=PROG, description=DESCRIPTION, formatter_class=argparse.HelpFormatter
    )
