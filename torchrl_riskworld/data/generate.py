"""Command line of the RiskBench-like generator: generate, ``--check``, ``--add-digests``, ``--stats``.

The engine is :mod:`~torchrl_riskworld.data.generation`, the checks
:mod:`~torchrl_riskworld.data.dataset_check`;
their public names are importable from here too. This module adds the dataset card (:func:`summary`,
:func:`stats`). Usage, the output layout and what is refused: ``docs/data.md``, "Generating a dataset".

Examples:
    >>> args = parse_args(["--out", "data/small", "--shard", "1/2"])
    >>> args.shard, args.clips_per_type  # run_generate(args) generates shard 1 of 2
    ((1, 2), 40)
"""

from __future__ import annotations

import os
import signal
import sys
from collections import Counter, defaultdict
from pathlib import Path

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.generate_args import PROG as _PROG
from torchrl_riskworld.data.generate_args import GenerateArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import CLIPS_DIR, SPLITS, load_clip
from torchrl_riskworld.data.dataset_check import add_digests, check
from torchrl_riskworld.data.dataset_dir import GENERATOR_FPS
from torchrl_riskworld.data.generation import (
    FAILED_FILE,
    GENERATED,
    MANIFEST_FILE,
    Interrupted,
    Job,
    OutDirRefused,
    _sigterm_interrupts,
    generate,
    parse_shard,
    plan,
    shard_jobs,
    split_of_index,
)
from torchrl_riskworld.data.lock import LockHeld
from torchrl_riskworld.data.metadata import (  # moved; importable here too (deprecated)
    METADATA_DIRS,
    metadata_files,
    write_metadata,
)
from torchrl_riskworld.data.metadata import WINDOWED as WINDOWED  # deprecated alias
from torchrl_riskworld.data.metadata import annotations as annotations  # deprecated alias
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.data.scenarios.benchmarks import DEFAULT_BENCHMARK
from torchrl_riskworld.geometry import distance

__all__ = [
    "FAILED_FILE",
    "GENERATED",
    "GenerateArgs",
    "MANIFEST_FILE",
    "METADATA_DIRS",
    "WINDOWED",
    "Interrupted",
    "Job",
    "OutDirRefused",
    "add_digests",
    "annotations",
    "check",
    "generate",
    "main",
    "metadata_files",
    "parse_shard",
    "plan",
    "run_generate",
    "shard_jobs",
    "split_of_index",
    "stats",
    "summary",
    "write_metadata",
]


def summary(out: str | os.PathLike) -> dict:
    """The numbers of the dataset card, per scenario type.

    Returns:
        ``{type: {"splits": {split: clips}, "frames_per_clip", "objects_per_frame",
        "perceived_per_frame", "window_frames", "risk_distance_m"}}``, each but the first
        ``{"mean", "min", "max"}`` or None when there is no value (objects: recorded within the
        radius; perceived: detected by the front camera, :mod:`~torchrl_riskworld.data.perception`;
        window: the behaviour window's length; risk distance: the main risk actor's centre distance
        to the ego's at the critical frame [m]).
    """
    out = Path(out)
    rows = defaultdict(Counter)
    values: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for directory in sorted((out / CLIPS_DIR).glob("*/[!.]*")):
        clip, annotation = load_clip(directory)
        t = annotation.scenario_type
        rows[t][annotation.split] += 1
        values[t]["frames_per_clip"].append(clip.batch_size[0])
        values[t]["objects_per_frame"].append(clip.get(keys.CLIP_ACTOR_PRESENT).sum(-1).float().mean().item())
        values[t]["perceived_per_frame"].append(perceived(clip)[0].sum(-1).float().mean().item())
        if annotation.behavior_window is not None:
            values[t]["window_frames"].append(
                annotation.behavior_window[1] - annotation.behavior_window[0] + 1
            )
        if annotation.risk_actor_ids and annotation.critical_frame is not None:
            slot = clip.get(keys.CLIP_ACTOR_ID)[0].tolist().index(annotation.risk_actor_ids[0])
            at = annotation.critical_frame - 1
            gap = distance(clip.get(keys.CLIP_ACTOR_XY)[at, slot], clip.get(keys.CLIP_EGO_XY)[at])
            values[t]["risk_distance_m"].append(gap.item())

    def spread(found: list[float]) -> dict | None:
        if not found:
            return None
        v = torch.tensor(found, dtype=torch.float32)
        return {"mean": v.mean().item(), "min": v.min().item(), "max": v.max().item()}

    columns = (
        "frames_per_clip",
        "objects_per_frame",
        "perceived_per_frame",
        "window_frames",
        "risk_distance_m",
    )
    return {
        t: {
            "splits": {split: rows[t][split] for split in SPLITS},
            **{c: spread(values[t][c]) for c in columns},
        }
        for t in keys.SCENARIO_TYPES
    }


def stats(out: str | os.PathLike, numbers: dict | None = None) -> str:
    """The dataset card: counts per type and split, clip lengths, objects per frame, risk distances.

    ``numbers``: :func:`summary` of ``out`` if already computed. The Range rules' F1/FA per split
    (``evaluation.card``) are added by the CLI, ``--stats``.
    """

    def cell(values: dict | None) -> str:
        return (
            "-"
            if values is None
            else f"{values['mean']:.1f} (min {values['min']:.1f}, max {values['max']:.1f})"
        )

    columns = (
        "frames_per_clip",
        "objects_per_frame",
        "perceived_per_frame",
        "window_frames",
        "risk_distance_m",
    )
    header = [
        "type",
        *SPLITS,
        "frames per clip",
        "objects per frame (recorded)",
        "perceived per frame (camera)",
        "behaviour window [frames]",
        "risk object distance at the critical frame [m]",
    ]
    lines = [f"# Dataset card: {out}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for t, row in (summary(out) if numbers is None else numbers).items():
        counts = [str(row["splits"][split]) for split in SPLITS]
        lines.append("| " + " | ".join([t, *counts, *(cell(row[column]) for column in columns)]) + " |")
    return "\n".join(lines)


def _print_card(out: Path, json_path: Path | None) -> int:
    # The issue asks the data card to show the evaluation's rules and audit: the one import of
    # `evaluation` from `data` (DESIGN §3), lazy, and allowed by name in tests/test_imports.py.
    from torchrl_riskworld.evaluation.card import audit_card, format_audit_card, format_range_card, range_card

    if not (out / CLIPS_DIR).is_dir():
        print(f"{_PROG}: error: {out / CLIPS_DIR}: missing (not a generated dataset?)", file=sys.stderr)
        return 2
    numbers = summary(out)
    print(stats(out, numbers))
    try:
        card = range_card(out)
    except (FileNotFoundError, ValueError) as err:
        print(
            f"{_PROG}: error: Range rules not scored: {err} (rerun generate without --shard to write the "
            "metadata)",
            file=sys.stderr,
        )
        return 2
    print("\nRange rules per split (All-F1 over the four types, FA on non-interactive) [%]:\n")
    print(format_range_card(card))
    try:
        audit = audit_card(out)
    except ValueError as err:  # e.g. no val split to choose the rules' parameters on
        audit = None
        print(f"\nData audit not computed: {err}")
    else:
        print("\n## Data audit\n")
        print(format_audit_card(audit))
    if json_path is not None:
        write_json_atomic(json_path, {"dataset": str(out), "types": numbers, "range": card, "audit": audit})
    return 0


def _refuse_misplaced(args: GenerateArgs) -> None:
    # The options that go with one action only.
    if args.shard is not None and args.out is None:
        raise ValueError("--shard goes with --out")
    if args.force and args.out is None:
        raise ValueError("--force goes with --out")
    if args.json is not None and args.stats is None:
        raise ValueError("--json goes with --stats")
    if args.benchmark != DEFAULT_BENCHMARK and args.out is None:
        raise ValueError("--benchmark goes with --out")


def run_generate(args: GenerateArgs) -> int:
    """What ``args`` ask: generate into ``out``, or ``check``, ``add_digests``, ``stats``; the exit status.

    0: done; 1: problems found (``check``, ``add_digests``, ``stats``); 2: ``out`` refused (another
    dataset, a live run's lock); 128 + signal: interrupted.

    Raises:
        ValueError: an option given with an action it does not go with, or ``lead`` outside [0, 10] seconds.
    """
    _refuse_misplaced(args)
    if args.check is not None:
        problems = check(args.check)
        for problem in problems:
            print(problem)
        print(f"{len(problems)} problem(s) in {args.check}")
        return 1 if problems else 0
    if args.stats is not None:
        return _print_card(args.stats, args.json)
    if not 0.0 <= args.lead <= 10.0:  # NaN fails too
        raise ValueError(f"--lead must be in [0, 10] seconds, got {args.lead}")
    if args.add_digests is not None:
        written, problems = add_digests(args.add_digests)
        for problem in problems:
            print(problem)
        print(f"{args.add_digests}: {written} digest file(s) written, {len(problems)} problem(s)")
        return 1 if problems else 0
    return _generate_command(args, lead=round(args.lead * GENERATOR_FPS))


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``GenerateArgs`` parsed and run; the exit status (:func:`run_generate`)."""
    return run_generate(parse_args(argv))


def _generate_command(args: GenerateArgs, lead: int) -> int:
    # `--out DIR`: generate, with exit status 2 for a refused DIR, 128 + signal for an interrupt.
    try:
        with _sigterm_interrupts():
            counts = generate(
                args.out,
                args.clips_per_type,
                args.seed,
                workers=args.workers,
                render=args.render,
                progress=args.progress,
                shard=args.shard,
                force=args.force,
                lead=lead,
                benchmark=args.benchmark,
            )
    except (OutDirRefused, LockHeld) as err:
        print(f"{_PROG}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM (Interrupted): the workers are stopped and joined
        signum = getattr(err, "signum", signal.SIGINT)
        print(
            f"{args.out}: interrupted by {signal.Signals(signum).name}; workers stopped. Rerun the same "
            "command "
            f"to resume",
            file=sys.stderr,
        )
        return 128 + signum
    print(
        f"{args.out}: {counts.get('written', 0)} written, {counts.get('skipped', 0)} already there, "
        f"{counts.get('failed', 0)} failed"
    )
    if args.shard is not None:
        index, count = args.shard
        print(
            f"shard {index}/{count} done; no metadata written. Once all {count} shards are copied into one "
            f"folder, run there: python -m torchrl_riskworld.data.generate --out DIR "
            f"--clips-per-type {args.clips_per_type} --seed "
            f"{args.seed}{'' if args.render else ' --no-render'}"
            f"{f' --lead {args.lead:g}' if lead else ''}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
