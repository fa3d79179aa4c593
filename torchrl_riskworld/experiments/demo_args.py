"""The demo command line, importable without torch: :class:`DemoArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.experiments demo --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.experiments.demo`, which generates, trains and evaluates and imports torch; the
description is that module's docstring, read from its source.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from torchrl_riskworld.cli import module_docstring, parse_dataclass

__all__ = ["DemoArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.experiments demo"


def _arg(default, help: str, **kwargs):
    return field(default=default, metadata={"help": help, **kwargs})


@dataclass
class DemoArgs:
    """The demo's options; every field is a command-line flag (``--field-name``)."""

    out: str = _arg("runs/demo", "output directory: data/, train/, eval/, metrics.json")
    seed: int = _arg(0, "dataset seed")
    clips_per_type: int = _arg(12, "clips per scenario type")
    workers: int = _arg(max(1, os.cpu_count() or 1), "generation workers")
    render: bool = _arg(
        True,
        "store the top-down RGB frames visualize draws (about 50 kB a clip; --no-render: none, and the "
        "baselines and training do not need them)",
    )
    max_steps: int = _arg(600, "training budget: optimiser steps in all (batch 8, the tiny preset's)")
    epochs: int = _arg(2, "training epochs the budget is split into (one validation and checkpoint each)")
    steps_per_epoch: int | None = _arg(
        None, "optimiser steps per epoch (default: the budget over the epochs; the budget still caps the run)"
    )
    threads: int = _arg(
        1,
        "torch intra-op threads while training: the tiny model's steps are too small to share out, and on "
        "a busy machine every step waits for the slowest thread (on 2 shared cores: 0.03 s a step on one "
        "thread, 0.24-0.9 s on two)",
    )
    progress: bool = _arg(True, "progress bars")
    overwrite: bool = _arg(False, "train afresh over an earlier demo's OUT/train (refused without it)")


def parse_args(argv: list[str] | None = None) -> DemoArgs:
    """A :class:`DemoArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        DemoArgs, argv, prog=PROG, description=module_docstring("torchrl_riskworld.experiments.demo")
    )
