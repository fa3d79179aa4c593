"""The planning command line, importable without torch: :class:`PlanningArgs`, :func:`parse_args` and the
methods and scenario types it offers.

``python -m torchrl_riskworld.experiments planning --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.experiments.planning`, which runs the study and imports torch.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import TEST_SPLITS
from torchrl_riskworld.evaluation.arguments import ForceArgs, ProgressArgs

__all__ = ["DEFAULT_METHODS", "METHOD_LABELS", "PLANNING_TYPES", "PlanningArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.experiments.planning"
#: Scenario types of the paper's Table 4.
PLANNING_TYPES = ("interactive", "obstacle")
#: Row labels of the methods; the CLI runs (and tabulates) methods in this order, the paper's.
METHOD_LABELS = {
    "full": "Full observation",
    "ground_truth": "Ground-truth risk",
    "blind": "No observation",
    "random": "Random",
    "range10": "Range (10m)",
    "kalman": "Kalman filter",
    "riskworld": "RiskWorld",
}
DEFAULT_METHODS = ("full", "ground_truth", "random", "range10", "kalman", "riskworld")


@dataclass(kw_only=True)
class PlanningArgs(ForceArgs, ProgressArgs):
    """The planning study's options; every field is a command-line flag (``--field-name``)."""

    checkpoint: Path | None = option(
        None, "RiskWorld checkpoint (best.pt); without it the 'riskworld' method is skipped"
    )
    scenarios: int = option(20, "test scenarios per type (default 20)")
    seed: int = option(0, "the generator's dataset seed (default 0)")
    split: str = option(
        "test",
        "the generator's test split to draw the scenes from (default test; test_novel: the held-out families "
        "and ranges)",
        choices=list(TEST_SPLITS),
    )
    out: Path = option(help="writes planning.json and planning.md here")
    methods: list[str] | None = option(
        None,
        f"default: {' '.join(DEFAULT_METHODS)} (riskworld only with --checkpoint)",
        nargs="+",
        choices=list(METHOD_LABELS),
    )
    types: list[str] = option(
        list(PLANNING_TYPES),
        "scenario types (default: interactive obstacle)",
        nargs="+",
        choices=list(PLANNING_TYPES),
    )
    ego_lane_changes: str = option(
        "recipe",
        "recipe (default): the generator's IDM/MOBIL ego, lane changes where its recipe allows them; "
        "off: IDM only, the ego keeps its lane",
        choices=["recipe", "off"],
    )


def parse_args(argv: list[str] | None = None) -> PlanningArgs:
    """A :class:`PlanningArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    description = (
        "Planning-aware evaluation (the paper's Table 4): the ego's IDM/MOBIL planner perceives only the "
        "objects a method selects; Influenced Ratio and Collision Rate on the generator's test scenarios."
    )
    labels = ", ".join(f"{k} = {v}" for k, v in METHOD_LABELS.items())
    epilog = f"Methods: {labels}. 'full' is always run (IR's reference). See docs/planning.md."
    return parse_dataclass(
        PlanningArgs,
        argv,
        prog=PROG,
        description=description,
        epilog=epilog,
        formatter_class=argparse.HelpFormatter,
    )
