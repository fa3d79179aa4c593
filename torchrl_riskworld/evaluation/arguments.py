"""The options the evaluation commands share, each defined once: dataclasses a command's ``Args`` inherits.

:func:`~torchrl_riskworld.cli.dataclass_parser` turns the ``Args`` into the command line (a field
``batch_size`` is ``--batch-size``); Python calls build the same object. All are keyword-only.

Examples:
    >>> from torchrl_riskworld.cli import parse_dataclass
    >>> args = parse_dataclass(BenchmarkArgs, ["--data", "D", "--split", "val"], prog="demo")
    >>> args.data, args.split, args.perception, args.force
    (PosixPath('D'), ['val'], 'camera', False)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option
from torchrl_riskworld.data.clip_annotation import SPLITS, TEST_SPLITS
from torchrl_riskworld.keys import PERCEPTIONS

#: What ``--split`` of a command reporting Table 2 accepts: a split, or ``all`` (every clip).
SPLIT_CHOICES = (*SPLITS, "all")


def split_option():
    """The ``--split`` flag of the commands that report the test splits (a fresh field for each class)."""
    return option(
        list(TEST_SPLITS),
        "splits to report (default: test test_novel; a split without clips is skipped)",
        nargs="+",
        choices=SPLIT_CHOICES,
    )


@dataclass(kw_only=True)
class DataArgs:
    """``--data``: the dataset a command reads."""

    data: Path = option(help="dataset directory (clips/ and metadata)")


@dataclass(kw_only=True)
class ForceArgs:
    """``--force``: replace an earlier command's results in ``--out``."""

    force: bool = option(False, "write into a non-empty --out (replacing its results)")


@dataclass(kw_only=True)
class BenchmarkArgs(ForceArgs, DataArgs):
    """What every command reporting Table 2 reads: ``--data``, ``--split``, ``--perception``, ``--force``."""

    split: list[str] = split_option()
    perception: str = option(
        "camera",
        "how the baselines perceive actors: camera (default: the clips' detections, ground truth where "
        "absent) "
        "or oracle (ground truth)",
        choices=PERCEPTIONS,
    )


@dataclass(kw_only=True)
class ModelArgs:
    """A trained model's ``--checkpoint`` and how it is run: ``--features``, ``--batch-size``."""

    checkpoint: Path = option(help="checkpoint (best.pt) of the training script")
    features: str = option("auto", "feature-cache tag ('auto': the checkpoint's; 'none': no features)")
    batch_size: int = option(256, "windows per forward (default 256)")

    def feature_tag(self) -> str | None:
        """``--features`` as the library reads it: None for ``none``."""
        return None if self.features == "none" else self.features

    def check_checkpoint(self) -> None:
        """Raises ``FileNotFoundError`` (``CHECKPOINT: no such checkpoint``) before anything is read."""
        if not Path(self.checkpoint).is_file():
            raise FileNotFoundError(f"{self.checkpoint}: no such checkpoint")


@dataclass(kw_only=True)
class ProgressArgs:
    """``--progress/--no-progress``: tqdm bars."""

    progress: bool = option(True, "tqdm bars")


@dataclass(kw_only=True)
class FigureArgs(ProgressArgs):
    """``--figures/--no-figures`` (and ``--progress``) of an analysis that draws."""

    figures: bool = option(True, "draw the figures (--no-figures: numbers only, no matplotlib)")


__all__ = [
    "SPLIT_CHOICES",
    "BenchmarkArgs",
    "DataArgs",
    "FigureArgs",
    "ForceArgs",
    "ModelArgs",
    "ProgressArgs",
]
