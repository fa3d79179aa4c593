"""The forecasting command line, importable without torch: :class:`ForecastArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.evaluation.forecast --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.evaluation.forecast`, which rolls the checkpoint out and imports torch; the
description is that module's docstring, read from its source.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import module_docstring, option, parse_dataclass
from torchrl_riskworld.evaluation.arguments import DataArgs, ForceArgs, ModelArgs, ProgressArgs, split_option
from torchrl_riskworld.keys import PERCEPTIONS

__all__ = ["PROG", "ForecastArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.evaluation.forecast"


@dataclass(kw_only=True)
class ForecastArgs(ForceArgs, DataArgs, ModelArgs, ProgressArgs):
    """The forecasting command's options; every field is a command-line flag (``--field-name``)."""

    out: Path = option(help="write forecast.json and forecast.md here")
    split: list[str] = split_option()
    train_split: str = option(
        "train", "where the train mean and the Kalman noises are fitted (never a test split)"
    )
    perception: str = option(
        "camera",
        "how the windows perceive actors (the model and the baselines read the same)",
        choices=PERCEPTIONS,
    )
    num_samples: int = option(0, "sampled rollouts per window under ExplorationType.RANDOM (0: none)")
    bootstrap: int = option(1000, "bootstrap resamples of whole clips for the 95 %% intervals")
    seed: int = option(0, "seed of the bootstrap and of the sampled rollouts")


def parse_args(argv: list[str] | None = None) -> ForecastArgs:
    """A :class:`ForecastArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        ForecastArgs, argv, prog=PROG, description=module_docstring("torchrl_riskworld.evaluation.forecast")
    )
