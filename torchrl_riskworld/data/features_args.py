"""The feature-cache command line, importable without torch: :class:`FeaturesArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.data.features --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.data.features`, which computes the cache and imports torch; the description is the
first line of that module's docstring, read from its source.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import module_docstring, option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import SPLITS

__all__ = ["PROG", "FeaturesArgs", "parse_args"]

#: How the command line is called (its errors begin with it).
PROG = "python -m torchrl_riskworld.data.features"


@dataclass(kw_only=True)
class FeaturesArgs:
    """The feature-cache command's options; every field is a command-line flag (``--field-name``)."""

    data: Path = option(help="dataset directory (DIR/clips/{type}/{name}/)")
    backbone: str = option(help="conv (CPU, no download) or vjepa2", choices=("conv", "vjepa2"))
    model: str | None = option(
        None,
        "vjepa2: hub id, directory or native .pt (default: the paper's ViT-L); conv: a state dict .pt of "
        "the default ConvBackbone (default: seeded random init)",
    )
    device: str = option("cpu", "torch device of the backbone")
    fp16: bool = option(False, "store float16 (and run under float16 autocast on CUDA)")
    history_len: int = option(16, "K frames per window (default 16)")
    batch_size: int = option(8, "windows per backbone call")
    split: str | None = option(None, "default: every clip", choices=SPLITS)
    tag: str | None = option(None, "cache directory name (default: derived from backbone and model)")
    overwrite: bool = option(False, "recompute clips already cached")
    progress: bool = option(True, "progress bar")


def parse_args(argv: Sequence[str] | None = None) -> FeaturesArgs:
    """A :class:`FeaturesArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    description = module_docstring("torchrl_riskworld.data.features").split("\n")[0]
    return parse_dataclass(FeaturesArgs, argv, prog=PROG, description=description)
