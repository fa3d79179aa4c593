"""The calibration command line, importable without torch: :class:`CalibrationArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.experiments calibration --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.experiments.calibration`, which runs what it parses, imports torch; the description
is that module's docstring, read from its source.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import module_docstring, option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import SPLITS
from torchrl_riskworld.evaluation.arguments import DataArgs, FigureArgs, ForceArgs, ModelArgs

__all__ = ["CalibrationArgs", "NUM_BINS", "parse_args"]

PROG = "python -m torchrl_riskworld.experiments.calibration"
#: Bins of the reliability diagram (equal width on [0, 1]).
NUM_BINS = 15


@dataclass(kw_only=True)
class CalibrationArgs(FigureArgs, ForceArgs, DataArgs, ModelArgs):
    """The calibration command's options; every field is a command-line flag (``--field-name``)."""

    split: str = option("test", "split reported (default test)", choices=SPLITS)
    val_split: str = option(
        "val",
        "split the temperature is fitted on ('none': no temperature; default val)",
        choices=["train", "val", "none"],
    )
    write_temperature: bool = option(
        False, "store the fitted temperature in the checkpoint (extra['temperature'])"
    )
    num_samples: int = option(0, "sampled rollouts per window for the uncertainty analysis (default 0: none)")
    seed: int = option(0, "seed of the sampled rollouts (default 0)")
    bins: int = option(NUM_BINS, f"reliability bins (default {NUM_BINS})")
    out: Path | None = option(None, "writes OUT/calibration.json and OUT/reliability.png")


def parse_args(argv: list[str] | None = None) -> CalibrationArgs:
    """A :class:`CalibrationArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        CalibrationArgs,
        argv,
        prog=PROG,
        description=module_docstring("torchrl_riskworld.experiments.calibration"),
    )
