"""The visualize command line, importable without torch: :class:`VisualizeArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.experiments visualize --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.experiments.visualize`, which runs what it parses, imports torch; the description
is that module's docstring, read from its source.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import module_docstring, option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import SPLITS
from torchrl_riskworld.evaluation.arguments import DataArgs, ModelArgs, ProgressArgs

__all__ = ["VisualizeArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.experiments.visualize"


@dataclass(kw_only=True)
class VisualizeArgs(ProgressArgs, DataArgs, ModelArgs):
    """The visualisation's options; every field is a command-line flag (``--field-name``)."""

    clip: list[str] = option(
        [],
        "clip name (annotation name or directory); with --panel repeat it (default: the first rendered "
        "interactive, obstacle and collision clips of --split)",
        action="append",
        metavar="NAME",
    )
    out: Path = option(help=".gif / .mp4 (animation) or .png (--panel, --future)")
    force: bool = option(False, "replace an existing --out file")
    panel: bool = option(
        False, "a PNG panel of several clips (the paper's Figure 5)", action="store_true", exclusive="mode"
    )
    future: bool = option(
        False,
        "a PNG of the decoded trajectories of the top candidates",
        action="store_true",
        exclusive="mode",
    )
    split: str = option(
        "test",
        "split the --panel clips are picked from when no --clip is given (default test)",
        choices=SPLITS,
    )
    frame: int | None = option(None, "displayed clip frame number (--panel, --future)")
    offset: float = option(-1.0, "displayed frame as seconds from the critical frame (default -1.0)")
    top_k: int = option(3, "trajectories drawn by --future (default 3)")
    stride: int = option(1, "animation: every STRIDE-th frame (default 1)")
    fps: float | None = option(None, "animation playback fps (default: real time)")
    dpi: int = option(100, "pixels per inch (default 100)")


def parse_args(argv: list[str] | None = None) -> VisualizeArgs:
    """A :class:`VisualizeArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        VisualizeArgs,
        argv,
        prog=PROG,
        description=module_docstring("torchrl_riskworld.experiments.visualize"),
    )
