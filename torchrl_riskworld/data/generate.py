"""Generate a RiskBench-like dataset on highway-env: parallel, resumable, deterministic per seed.

Usage::

    python -m torchrl_riskworld.data.generate --out data/small --clips-per-type 40 --seed 0 --workers 2
    python -m torchrl_riskworld.data.generate --check data/small     # validate every file
    python -m torchrl_riskworld.data.generate --stats data/small     # the dataset card (--json FILE too)
    python -m torchrl_riskworld.data.generate --out DIR --clips-per-type 200 --seed 0 --shard 2/4  # one machine's part

Layout of ``--out``::

    clips/{type}/{name}/            one clip (memory-mapped TensorDict + annotation.json)
    GT_risk/{type}.json             {name: [risk actor ids]} (RiskBench format; [null] if none)
    GT_critical_point/{type}.json   {name: frame}
    behavior/{type}.json            {basic: {variant: [start, end]}} (interactive, obstacle)
    split.json                      {"layouts": {layout_id: split}, "clips": {name: split}}
    manifest.json                   the generation arguments

Clip i of a type goes to split test when i % 10 < 2, val when i % 10 == 2, test_novel when
i % 10 == 3 (on the test maps, with the held-out manoeuvre families and parameter ranges), train
otherwise, on a layout of that split (layouts never cross train / val / test), alternating road families; its seed
is derived from (seed, type, i) alone, so the same seed gives the same clips whatever the
number of workers and however often the run was interrupted. Each clip is written atomically
and skipped when already present.

``--shard i/n`` (1 <= i <= n) generates every n-th clip of the plan, from the i-th, and no
metadata. Copy the n shards' folders into one and rerun the command there without ``--shard``:
it finds every clip, generates none, and writes the metadata and split.json from the union,
byte-identical to one unsharded run with the same seed.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import queue
import shutil
import sys
import zlib
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.cli import add_verbose_flag
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip import (
    ANNOTATION_FILE,
    CLIPS_DIR,
    SPLIT_FILE,
    SPLITS,
    ClipAnnotation,
    CorruptClipError,
    load_annotation,
    load_clip,
)

METADATA_DIRS = ("GT_risk", "GT_critical_point", "behavior")
WINDOWED = ("interactive", "obstacle")


@dataclass(frozen=True)
class Job:
    """One clip to generate."""

    scenario_type: str
    index: int
    family: str
    layout_index: int
    seed: int
    split: str


def split_of_index(index: int) -> str:
    """The split of a type's i-th clip: 20 % test, 10 % val, 10 % test_novel, 60 % train, interleaved."""
    rest = index % 10
    return "test" if rest < 2 else "val" if rest == 2 else "test_novel" if rest == 3 else "train"


def plan(clips_per_type: int, seed: int) -> list[Job]:
    """Every clip of a dataset, in a fixed order."""
    from torchrl_riskworld.data.scenarios.roads import FAMILIES, layouts_in

    jobs = []
    for scenario_type in keys.SCENARIO_TYPES:
        per_split: Counter = Counter()
        for index in range(clips_per_type):
            split = split_of_index(index)
            family = FAMILIES[per_split[split] % len(FAMILIES)]
            per_split[split] += 1
            clip_seed = zlib.crc32(f"{seed}:{scenario_type}:{index}".encode())
            layouts = layouts_in(family, split)
            jobs.append(Job(scenario_type, index, family, clip_seed % len(layouts), clip_seed, split))
    return jobs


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


def shard_jobs(jobs: list[Job], shard: tuple[int, int] | None) -> list[Job]:
    """The jobs of shard (i, n): every n-th job of the plan from the (i-1)-th, so shards are
    disjoint, their union is the plan, and each one mixes every type and family; None: all."""
    if shard is None:
        return list(jobs)
    index, count = shard
    if count < 1 or not 1 <= index <= count:
        raise ValueError(f"shard (i, n) needs 1 <= i <= n, got {shard}")
    return jobs[index - 1 :: count]


def _clip_dir(out: Path, job: Job, name: str) -> Path:
    return out / CLIPS_DIR / job.scenario_type / name


def _job_name(job: Job) -> str:
    from torchrl_riskworld.data.scenarios.episode import clip_name
    from torchrl_riskworld.data.scenarios.roads import layouts_in

    return clip_name(layouts_in(job.family, job.split)[job.layout_index], job.index, job.seed)


def _run_jobs(jobs: list[Job], out: str, render: bool, results, lead: int = 0) -> None:
    # Worker process: one road family per process (highway-env keeps process-wide state).
    from torchrl_riskworld.data.clip import save_clip
    from torchrl_riskworld.data.scenarios.episode import GenerationFailed, generate_clip
    from torchrl_riskworld.data.scenarios.roads import layouts_in

    torch.set_num_threads(1)
    for job in jobs:
        layout = layouts_in(job.family, job.split)[job.layout_index]
        try:
            clip, annotation = generate_clip(job.scenario_type, layout, job.seed, index=job.index, render=render,
                                             novel=job.split == "test_novel", lead=lead)  # fmt: skip
            annotation.split = job.split
            save_clip(_clip_dir(Path(out), job, annotation.name), clip, annotation)
            results.put(("ok", job.scenario_type, annotation.name))
        except GenerationFailed as err:
            results.put(("failed", job.scenario_type, str(err)))
        except Exception as err:  # report and stop this worker; the run can be resumed
            results.put(("error", job.scenario_type, f"{type(err).__name__}: {err}"))
            return


def _progress(total: int, initial: int):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, initial=initial, unit="clip", desc="generating")


def generate(out: str | os.PathLike, clips_per_type: int, seed: int, *, workers: int = 1, render: bool = True,
             progress: bool = True, shard: tuple[int, int] | None = None, lead: int = 0) -> dict[str, int]:  # fmt: skip
    """Generate (or complete) a dataset in ``out``; returns counts of written, skipped and failed clips.

    ``lead`` [frames]: anticipation labels, interactive and obstacle windows opened up to ``lead``
    frames before the ego's reaction (:func:`~torchrl_riskworld.data.labels.anticipation_window`);
    0 (default): RiskBench's reaction windows. The same seed gives the same scenes and frames
    for every ``lead``; only the labels differ.

    ``shard=(i, n)`` generates only shard i of n (:func:`shard_jobs`) and writes no metadata:
    several machines run shards 1..n with the same arguments, their ``out`` folders are copied
    into one, and an unsharded run there (every clip found, none generated) writes the metadata
    and split.json, byte-identical to a single unsharded run (docs/data.md).
    """
    out = Path(out)
    jobs = shard_jobs(plan(clips_per_type, seed), shard)
    names = {job: _job_name(job) for job in jobs}
    (out / CLIPS_DIR).mkdir(parents=True, exist_ok=True)
    # The same manifest for every shard, so that copying shards into one folder agrees.
    write_json_atomic(out / "manifest.json", {"clips_per_type": clips_per_type, "seed": seed, "render": render,
                                              "lead": lead, "generator": "torchrl_riskworld.data.generate"})  # fmt: skip
    for stale in (out / CLIPS_DIR).glob("*/.*.tmp-*"):  # left by an interrupted run
        # A shard may share `out` with shards running elsewhere: it removes only its own clips' leftovers.
        if shard is None or any(stale.name.startswith(f".{names[job]}.tmp-") for job in jobs
                                if job.scenario_type == stale.parent.name):  # fmt: skip
            shutil.rmtree(stale, ignore_errors=True)
    todo = [job for job in jobs if not (_clip_dir(out, job, names[job]) / ANNOTATION_FILE).is_file()]
    counts = Counter(skipped=len(jobs) - len(todo))
    if todo:
        by_family: dict[str, list[Job]] = defaultdict(list)
        for job in todo:
            by_family[job.family].append(job)
        chunks = _chunks(by_family, max(1, workers))
        context = multiprocessing.get_context("spawn")
        results = context.Queue()
        bar = _progress(len(jobs), counts["skipped"]) if progress else None
        pending, running, errors, done = list(chunks), [], [], 0
        while done < len(todo):
            while pending and len(running) < workers:
                process = context.Process(target=_run_jobs, args=(pending.pop(0), str(out), render, results, lead))
                process.start()
                running.append(process)
            try:
                status, scenario_type, message = results.get(timeout=1.0)
            except queue.Empty:
                running = [p for p in running if p.is_alive()]
                if not running and not pending and results.empty():
                    errors.append(f"{len(todo) - done} clip(s) not reported: a worker died")
                    counts["error"] += 1
                    break
                continue
            done += 1
            counts["written" if status == "ok" else status] += 1
            if status != "ok":
                errors.append(f"{scenario_type}: {message}")
                print(f"warning: {scenario_type}: {message}", file=sys.stderr)
            if bar is not None:
                bar.update(1)
        for process in running:
            process.join()
        if bar is not None:
            bar.close()
        if counts["error"]:
            raise RuntimeError(
                f"{counts['error']} worker error(s); fix and rerun the same command to resume:\n" + "\n".join(errors)
            )
    if shard is None:
        write_metadata(out)
    return dict(counts)


def _chunks(by_family: dict[str, list[Job]], workers: int) -> list[list[Job]]:
    # Split each family's jobs into pieces so that `workers` processes stay busy; a piece never
    # mixes families.
    total = sum(len(jobs) for jobs in by_family.values())
    pieces = []
    for jobs in by_family.values():
        count = max(1, round(workers * len(jobs) / total))
        size = -(-len(jobs) // count)
        pieces += [jobs[i : i + size] for i in range(0, len(jobs), size)]
    return sorted(pieces, key=len, reverse=True)




def annotations(out: str | os.PathLike) -> list[ClipAnnotation]:
    """Every clip annotation of a dataset, sorted by type and name."""
    found = []
    for directory in sorted((Path(out) / CLIPS_DIR).glob("*/*")):
        if directory.is_dir() and not directory.name.startswith("."):
            found.append(load_annotation(directory))
    return found


def write_metadata(out: str | os.PathLike) -> None:
    """Write the RiskBench-format metadata and split.json from the clips on disk."""
    from torchrl_riskworld.data.scenarios.roads import map_split

    out = Path(out)
    risk: dict[str, dict] = {t: {} for t in keys.SCENARIO_TYPES}
    critical: dict[str, dict] = {t: {} for t in keys.SCENARIO_TYPES}
    behavior: dict[str, dict] = {t: {} for t in WINDOWED}
    split = {"layouts": {}, "clips": {}}
    for annotation in annotations(out):
        t, name = annotation.scenario_type, annotation.name
        risk[t][name] = [str(i) for i in annotation.risk_actor_ids] or [None]
        critical[t][name] = annotation.critical_frame
        if t in WINDOWED:
            parts = name.split("_")
            basic, variant = "_".join(parts[:-3]), "_".join(parts[-3:])
            behavior[t].setdefault(basic, {})[variant] = annotation.behavior_window
        split["clips"][name] = annotation.split
        split["layouts"][annotation.layout_id] = map_split(annotation.split)  # test_novel draws on the test maps
    for t in keys.SCENARIO_TYPES:
        write_json_atomic(out / "GT_risk" / f"{t}.json", risk[t])
        write_json_atomic(out / "GT_critical_point" / f"{t}.json", critical[t])
    for t in WINDOWED:
        write_json_atomic(out / "behavior" / f"{t}.json", behavior[t])
    write_json_atomic(out / SPLIT_FILE, split)


def check(out: str | os.PathLike) -> list[str]:
    """Validate every clip and the metadata of a dataset; returns one message per problem."""
    from torchrl_riskworld.data.scenarios.roads import map_split

    out = Path(out)
    problems = []
    if not (out / CLIPS_DIR).is_dir():
        return [f"{out / CLIPS_DIR}: missing (not a generated dataset?)"]
    names = {}
    for directory in sorted((out / CLIPS_DIR).glob("*/*")):
        if directory.name.startswith("."):
            problems.append(f"{directory}: leftover temporary directory (an interrupted write)")
            continue
        try:
            _, annotation = load_clip(directory)
        except (CorruptClipError, FileNotFoundError) as err:
            problems.append(str(err))
            continue
        if annotation.scenario_type != directory.parent.name:
            problems.append(f"{directory}: a {annotation.scenario_type} clip in the {directory.parent.name} folder")
        names[annotation.name] = annotation
    layout_splits: dict[str, set] = defaultdict(set)
    for annotation in names.values():
        layout_splits[annotation.layout_id].add(map_split(annotation.split or ""))
    for layout_id, splits in layout_splits.items():
        if len(splits) > 1:
            problems.append(f"layout {layout_id} is in several splits: {sorted(map(str, splits))}")
    for t in keys.SCENARIO_TYPES:
        path = out / "GT_risk" / f"{t}.json"
        try:
            listed = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            problems.append(f"{path}: {err}")
            continue
        on_disk = {n for n, a in names.items() if a.scenario_type == t}
        if set(listed) != on_disk:
            problems.append(f"{path}: lists {len(listed)} clips, {len(on_disk)} on disk (rerun generate to rewrite)")
    return problems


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
    from torchrl_riskworld.data.perception import perceived
    from torchrl_riskworld.geometry import distance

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
            values[t]["window_frames"].append(annotation.behavior_window[1] - annotation.behavior_window[0] + 1)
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

    columns = ("frames_per_clip", "objects_per_frame", "perceived_per_frame", "window_frames", "risk_distance_m")
    return {
        t: {"splits": {split: rows[t][split] for split in SPLITS}, **{c: spread(values[t][c]) for c in columns}}
        for t in keys.SCENARIO_TYPES
    }


def stats(out: str | os.PathLike, numbers: dict | None = None) -> str:
    """The dataset card: counts per type and split, clip lengths, objects per frame, risk distances.

    ``numbers``: :func:`summary` of ``out`` if already computed. The Range rules' F1/FA per split
    (``evaluation.card``) are added by the CLI, ``--stats``.
    """

    def cell(values: dict | None) -> str:
        return "-" if values is None else f"{values['mean']:.1f} (min {values['min']:.1f}, max {values['max']:.1f})"

    columns = ("frames_per_clip", "objects_per_frame", "perceived_per_frame", "window_frames", "risk_distance_m")
    header = ["type", *SPLITS, "frames per clip", "objects per frame (recorded)", "perceived per frame (camera)",
              "behaviour window [frames]", "risk object distance at the critical frame [m]"]  # fmt: skip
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
        print(f"error: {out / CLIPS_DIR}: missing (not a generated dataset?)", file=sys.stderr)
        return 1
    numbers = summary(out)
    print(stats(out, numbers))
    try:
        card = range_card(out)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: Range rules not scored: {err} (rerun generate without --shard to write the metadata)",
              file=sys.stderr)  # fmt: skip
        return 1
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


def _shard_arg(text: str) -> tuple[int, int]:
    try:
        return parse_shard(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_riskworld.data.generate",
        description="Generate a RiskBench-like dataset on highway-env (resumable: rerun the same command "
        "to complete an interrupted run), validate one (--check) or describe one (--stats).",
    )
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--out", type=Path, help="dataset directory to create or complete")
    action.add_argument("--check", type=Path, metavar="DIR", help="validate every clip and metadata file of DIR")
    action.add_argument("--stats", type=Path, metavar="DIR",
                        help="print the dataset card of DIR, with the Range (5m)/(10m) F1 and FA per split")  # fmt: skip
    parser.add_argument("--clips-per-type", type=int, default=40, help="clips of each scenario type (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)),
                        help="worker processes (default: one per core)")  # fmt: skip
    parser.add_argument("--render", action=argparse.BooleanOptionalAction, default=True,
                        help="store top-down RGB frames (default: on)")  # fmt: skip
    parser.add_argument("--shard", type=_shard_arg, metavar="I/N", default=None,
                        help="generate only shard I of N (1 <= I <= N) and no metadata; after copying the N "
                        "shards' folders into one, rerun the same command there without --shard to write "
                        "the metadata (nothing is regenerated)")  # fmt: skip
    parser.add_argument("--lead", type=float, default=0.0, metavar="SECONDS",
                        help="anticipation labels: open interactive and obstacle behaviour windows up to SECONDS "
                        "before the ego's reaction, not before the manoeuvre's onset (default 0: RiskBench's "
                        "reaction windows; the scenes are the same for every value)")  # fmt: skip
    parser.add_argument("--json", type=Path, metavar="FILE", default=None,
                        help="with --stats: also write the card as JSON to FILE")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbose_flag(parser)
    args = parser.parse_args(argv)
    if args.shard is not None and args.out is None:
        parser.error("--shard goes with --out")
    if args.json is not None and args.stats is None:
        parser.error("--json goes with --stats")
    if args.check is not None:
        problems = check(args.check)
        for problem in problems:
            print(problem)
        print(f"{len(problems)} problem(s) in {args.check}")
        return 1 if problems else 0
    if args.stats is not None:
        return _print_card(args.stats, args.json)
    if args.clips_per_type < 1:
        parser.error("--clips-per-type must be >= 1")
    if not 0.0 <= args.lead <= 10.0:  # NaN fails too
        parser.error(f"--lead must be in [0, 10] seconds, got {args.lead}")
    lead = round(args.lead * 20)  # frames at 20 FPS
    counts = generate(args.out, args.clips_per_type, args.seed, workers=args.workers, render=args.render,
                      progress=not args.no_progress, shard=args.shard, lead=lead)  # fmt: skip
    print(f"{args.out}: {counts.get('written', 0)} written, {counts.get('skipped', 0)} already there, "
          f"{counts.get('failed', 0)} failed")  # fmt: skip
    if args.shard is not None:
        index, count = args.shard
        print(f"shard {index}/{count} done; no metadata written. Once all {count} shards are copied into one "
              f"folder, run there: python -m torchrl_riskworld.data.generate --out DIR "
              f"--clips-per-type {args.clips_per_type} --seed {args.seed}{'' if args.render else ' --no-render'}"
              f"{f' --lead {args.lead:g}' if lead else ''}")  # fmt: skip
    return 0


if __name__ == "__main__":
    from torchrl_riskworld.cli import run_main  # a user error: one line, exit status 2

    sys.exit(run_main(main))
