"""The clips command line, importable without torch: :class:`ClipsArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.experiments clips --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.experiments.clips`, which lists the clips and imports torch; the description is that
module's docstring, read from its source.
"""

from __future__ import annotations

from dataclasses import dataclass

from torchrl_riskworld.cli import module_docstring, option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import SPLITS
from torchrl_riskworld.evaluation.arguments import DataArgs

__all__ = ["ClipsArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.experiments clips"


@dataclass(kw_only=True)
class ClipsArgs(DataArgs):
    """The listing's options; every field is a command-line flag (``--field-name``)."""

    split: str | None = option(None, "only the clips of this split (default: every clip)", choices=SPLITS)
    rendered: bool = option(False, "only the clips with rendered frames (those visualize can draw)")


def parse_args(argv: list[str] | None = None) -> ClipsArgs:
    """A :class:`ClipsArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        ClipsArgs, argv, prog=PROG, description=module_docstring("torchrl_riskworld.experiments.clips")
    )
