"""The generator's command line, importable without torch: :class:`GenerateArgs`, :func:`parse_args` and
:func:`parse_shard` (``--shard I/N``).

``python -m torchrl_riskworld.data.generate --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.data.generate`, which generates, checks and describes datasets, imports torch.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass
from torchrl_riskworld.data.dataset_dir import GENERATED
from torchrl_riskworld.data.scenarios.benchmarks import BENCHMARKS, DEFAULT_BENCHMARK

__all__ = ["GenerateArgs", "PROG", "parse_args", "parse_shard"]

PROG = "python -m torchrl_riskworld.data.generate"
DESCRIPTION = (
    "Generate a RiskBench-like dataset on highway-env (resumable: rerun the same command "
    "to complete an interrupted run), validate one (--check) or describe one (--stats)."
)


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)``, shard i of n counted from 1 (``1/3``, ``2/3``, ``3/3``).

    Raises:
        ValueError: not two integers ``i/n`` with ``1 <= i <= n``.

    Examples:
        >>> parse_shard("2/3")
        (2, 3)
    """
    parts = text.split("/")
    try:
        index, count = (int(part) for part in parts) if len(parts) == 2 else (None, None)
    except ValueError:
        index = count = None
    if index is None or count is None:
        raise ValueError(f"shard must be i/n with integers i and n (e.g. 1/4), got {text!r}")
    if count < 1 or not 1 <= index <= count:
        raise ValueError(f"shard i/n needs 1 <= i <= n (shards are counted from 1), got {text!r}")
    return index, count


def _shard_arg(text: str) -> tuple[int, int]:
    try:
        return parse_shard(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


@dataclass(kw_only=True)
class GenerateArgs:
    """The generator command's options; every field is a command-line flag (``--field-name``).

    One of ``out`` (generate), ``check``, ``add_digests`` and ``stats`` is given.
    """

    out: Path | None = option(
        None,
        "dataset directory to create or complete",
        exclusive="action",
        exclusive_required=True,
        metavar="DIR",
    )
    check: Path | None = option(
        None,
        "validate every clip (digests, types, values), feature cache and metadata file of DIR, "
        "and compare its clips with the plan in its manifest.json",
        exclusive="action",
        metavar="DIR",
    )
    add_digests: Path | None = option(
        None,
        "write digests.json for the clips and feature caches of DIR that have none (data "
        "written before digests); each is value-checked first, existing digests are kept",
        exclusive="action",
        metavar="DIR",
    )
    stats: Path | None = option(
        None,
        "print the dataset card of DIR, with the Range (5m)/(10m) F1 and FA per split",
        exclusive="action",
        metavar="DIR",
    )
    clips_per_type: int = option(40, "clips of each scenario type, >= 1 (default 40)", type=_positive_int)
    seed: int = option(0, "dataset seed (default 0)")
    workers: int = option(
        max(1, (os.cpu_count() or 1)), "worker processes, >= 1 (default: one per core)", type=_positive_int
    )
    render: bool = option(True, "store top-down RGB frames (default: on)")
    shard: tuple[int, int] | None = option(
        None,
        "generate only shard I of N (1 <= I <= N) and no metadata; after copying the N "
        "shards' folders into one, rerun the same command there without --shard to write "
        "the metadata (nothing is regenerated)",
        type=_shard_arg,
        metavar="I/N",
    )
    lead: float = option(
        0.0,
        "anticipation labels: open interactive and obstacle behaviour windows up to SECONDS "
        "before the ego's reaction, not before the manoeuvre's onset (default 0: RiskBench's "
        "reaction windows; the scenes are the same for every value)",
        metavar="SECONDS",
    )
    benchmark: str = option(
        DEFAULT_BENCHMARK,
        "which scenes: 'default' (RiskBench's four types, every manoeuvre family) or 'lookalike' (only "
        "look-alike families, whose risky manoeuvre and hard negative start the same way and part at a "
        "decision time: interactive and obstacle clips take the risky branch, each with its negative twin "
        "among the non-interactive ones; docs/data.md, 'Look-alike families')",
        choices=tuple(BENCHMARKS),
    )
    json: Path | None = option(None, "with --stats: also write the card as JSON to FILE", metavar="FILE")
    force: bool = option(
        False,
        "with --out: generate even where DIR holds another dataset or files without a "
        f"manifest.json, after removing the generator's files there ({', '.join(GENERATED)}); "
        "nothing else is touched",
    )
    progress: bool = option(True, "progress bar (--no-progress: none)")


def parse_args(argv: list[str] | None = None) -> GenerateArgs:
    """A :class:`GenerateArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        GenerateArgs, argv, prog=PROG, description=DESCRIPTION, formatter_class=argparse.HelpFormatter
    )
