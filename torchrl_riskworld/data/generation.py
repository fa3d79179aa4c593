"""The generation engine: the plan of a dataset's clips, its shards, and the worker processes that write them.

:func:`generate` fills (or completes) an output folder deterministically per seed, resumable and safe to
run in shards on several machines; ``python -m torchrl_riskworld.data.generate`` is its command line. The
output layout, the split rule and sharding: ``docs/data.md``, "Generating a dataset".

Examples:
    >>> [split_of_index(i) for i in range(5)]
    ['test', 'test', 'val', 'test_novel', 'train']
    >>> len(plan(2, seed=0)), len(shard_jobs(plan(2, seed=0), (1, 3)))
    (8, 3)
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import queue
import shutil
import signal
import sys
import zlib
from collections import Counter, defaultdict
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import (
    ANNOTATION_FILE,
    CLIPS_DIR,
    save_clip,
)
from torchrl_riskworld.data.dataset_dir import FAILED_FILE, GENERATED, MANIFEST_FILE
from torchrl_riskworld.data.generate_args import parse_shard as parse_shard  # importable here too
from torchrl_riskworld.data.json_io import JSONFileError, read_json
from torchrl_riskworld.data.lock import WRITER_LOCK, DirectoryLock, is_lock_file, shard_lock
from torchrl_riskworld.data.metadata import write_metadata
from torchrl_riskworld.data.output_paths import remove_owned
from torchrl_riskworld.data.scenarios.benchmarks import (
    DEFAULT_BENCHMARK,
    PAIRED_BENCHMARKS,
    benchmark_road_families,
    benchmark_types,
    manifest_paired,
    manifest_road_families,
    manifest_types,
    pair_road_families,
)
from torchrl_riskworld.data.scenarios.episode import GenerationFailed, clip_name, generate_clip, generate_pair
from torchrl_riskworld.data.scenarios.roads import FAMILIES, layouts_in


class OutDirRefused(RuntimeError, ValueError):
    """``--out`` holds another dataset or files that are not the generator's; nothing was written."""


class Interrupted(KeyboardInterrupt):
    """The run got SIGTERM (``signum``); its workers were stopped and the run can be resumed."""

    def __init__(self, signum: int):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


@dataclass(frozen=True)
class Job:
    """One clip to generate.

    ``pair_seed``: in a paired plan (a look-alike set), the seed of the scene this clip shares with its
    twin, as that scene's other branch (``episode.generate_pair``); ``seed`` then names the clip only.
    ``pair``: the pair's risky type and index (both twins hold it). None: the clip's own scene, drawn from
    ``seed``.
    """

    scenario_type: str
    index: int
    family: str
    layout_index: int
    seed: int
    split: str
    benchmark: str = DEFAULT_BENCHMARK
    pair_seed: int | None = None
    pair: tuple[str, int] | None = None


def split_of_index(index: int) -> str:
    """The split of a type's i-th clip: 20 % test, 10 % val, 10 % test_novel, 60 % train, interleaved."""
    rest = index % 10
    return "test" if rest < 2 else "val" if rest == 2 else "test_novel" if rest == 3 else "train"


def plan(
    clips_per_type: int,
    seed: int,
    benchmark: str = DEFAULT_BENCHMARK,
    road_families: tuple[str, ...] | None = None,
    paired: bool | None = None,
    types: tuple[str, ...] | None = None,
) -> list[Job]:
    """Every clip of a dataset, in a fixed order: ``clips_per_type`` of each of the benchmark's scenario
    types, alternating its road families (``scenarios.benchmarks``; the default: all four types and
    families). ``road_families`` and ``types``: those a dataset's manifest records
    (:func:`~torchrl_riskworld.data.scenarios.benchmarks.manifest_road_families`, ``manifest_types``); None:
    the benchmark's. ``paired``: each risky clip (every type but the last, ``non-interactive``) and its
    negative twin share one scene and layout (:attr:`Job.pair_seed`), so the last type holds one twin per
    risky clip, those of the first risky type at their indices, the next ones' after them; a risky type's
    pairs alternate over the road families its family drives on (``benchmarks.pair_road_families``). None:
    where the benchmark pairs them (``benchmarks.PAIRED_BENCHMARKS``)."""
    if types is None:
        types = keys.SCENARIO_TYPES if benchmark == DEFAULT_BENCHMARK else benchmark_types(benchmark)
    if road_families is None:
        road_families = FAMILIES if benchmark == DEFAULT_BENCHMARK else benchmark_road_families(benchmark)
    if paired is None:
        paired = benchmark in PAIRED_BENCHMARKS
    elif paired and benchmark not in PAIRED_BENCHMARKS:
        raise ValueError(
            f"the {benchmark} benchmark does not pair its clips (those that do: {sorted(PAIRED_BENCHMARKS)})"
        )
    if not paired:
        return [
            job
            for scenario_type in types
            for job in _type_jobs(scenario_type, clips_per_type, seed, benchmark, road_families)
        ]
    *risky_types, negative = types
    jobs: dict[str, list[Job]] = {scenario_type: [] for scenario_type in types}
    for k, risky in enumerate(risky_types):
        families = pair_road_families(benchmark, risky, road_families)
        for job in _type_jobs(risky, clips_per_type, seed, benchmark, families, paired_as=k):
            twin = k * clips_per_type + job.index
            twin_seed = zlib.crc32(f"{seed}:{negative}:{twin}".encode())
            jobs[risky].append(job)
            jobs[negative].append(replace(job, scenario_type=negative, index=twin, seed=twin_seed))
    return [job for scenario_type in types for job in jobs[scenario_type]]


def _type_jobs(
    scenario_type: str,
    clips_per_type: int,
    seed: int,
    benchmark: str,
    families: tuple[str, ...],
    paired_as: int | None = None,
) -> list[Job]:
    # A type's clips, alternating road families per split; `paired_as`: the k-th risky type of a paired
    # plan (its pairs' scene seeds; the first type's are those the plan had before it held a second).
    per_split: Counter = Counter()
    out = []
    for index in range(clips_per_type):
        split = split_of_index(index)
        family = families[per_split[split] % len(families)]
        per_split[split] += 1
        clip_seed = zlib.crc32(f"{seed}:{scenario_type}:{index}".encode())
        pair_seed = None
        if paired_as is not None:
            key = f"{seed}:pair:{index}" if paired_as == 0 else f"{seed}:pair:{scenario_type}:{index}"
            pair_seed = zlib.crc32(key.encode())
        layouts = layouts_in(family, split)
        layout_index = (clip_seed if pair_seed is None else pair_seed) % len(layouts)
        pair = None if paired_as is None else (scenario_type, index)
        out.append(
            Job(scenario_type, index, family, layout_index, clip_seed, split, benchmark, pair_seed, pair)
        )
    return out


def plan_of_manifest(manifest: dict) -> list[Job]:
    """The plan of the dataset a ``manifest.json`` describes (its size, seed, benchmark, types, road
    families and pairing).

    Raises:
        KeyError: the manifest lacks ``clips_per_type`` or ``seed``.
        ValueError: an unknown benchmark or a malformed ``road_families`` / ``pairs`` / ``types``.
    """
    return plan(
        manifest["clips_per_type"],
        manifest["seed"],
        manifest.get("benchmark", DEFAULT_BENCHMARK),
        manifest_road_families(manifest),
        manifest_paired(manifest),
        manifest_types(manifest),
    )


def generation_units(jobs: list[Job]) -> list[list[Job]]:
    """The plan's jobs as the units a worker generates at once: a pair's two clips together (one scene,
    both branches: :attr:`Job.pair`), every other job alone; in the order of their first job."""
    units: dict[tuple, list[Job]] = {}
    for job in jobs:
        key = ("pair", job.pair) if job.pair is not None else ("clip", job)
        units.setdefault(key, []).append(job)
    return list(units.values())


def shard_jobs(jobs: list[Job], shard: tuple[int, int] | None) -> list[Job]:
    """The jobs of shard (i, n): every n-th unit of the plan (:func:`generation_units`: a job, or a
    look-alike pair's two) from the (i-1)-th, so shards are disjoint, their union is the plan, a pair is
    never split, and each one mixes every type and family; None: all."""
    if shard is None:
        return list(jobs)
    index, count = shard
    if count < 1 or not 1 <= index <= count:
        raise ValueError(f"shard (i, n) needs 1 <= i <= n, got {shard}")
    return [job for unit in generation_units(jobs)[index - 1 :: count] for job in unit]


def _clip_dir(out: Path, job: Job, name: str) -> Path:
    return out / CLIPS_DIR / job.scenario_type / name


def _job_name(job: Job) -> str:
    return clip_name(layouts_in(job.family, job.split)[job.layout_index], job.index, job.seed)


def _run_jobs(units: list[tuple[list[Job], list[Job]]], out: str, render: bool, results, lead: int = 0):
    # Worker process: one road family per process (highway-env keeps process-wide state). Each unit is
    # (its jobs, those of them to write): a pair is generated whole even when one of its clips exists.
    torch.set_num_threads(1)
    parent = os.getppid()
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops the workers
    for unit, write in units:
        if os.getppid() != parent:  # the parent is gone: stop writing into its --out
            return
        unreported = list(write)  # one result per job to write, whatever happens
        try:
            made = _generate_unit(unit, render, lead)
            while unreported:
                job = unreported[0]
                clip, annotation = made[job.scenario_type]
                annotation.split = job.split
                save_clip(_clip_dir(Path(out), job, annotation.name), clip, annotation)
                results.put(("ok", job.scenario_type, annotation.name, annotation.name))
                unreported.pop(0)
        except GenerationFailed as err:
            for job in unreported:
                results.put(("failed", job.scenario_type, str(err), _job_name(job)))
        except Exception as err:  # report and stop this worker; the run can be resumed
            for job in unreported:
                results.put(("error", job.scenario_type, f"{type(err).__name__}: {err}", _job_name(job)))
            return


def _generate_unit(unit: list[Job], render: bool, lead: int) -> dict:
    # scenario type -> (clip, annotation) of a unit's jobs (generation_units).
    first = unit[0]
    layout = layouts_in(first.family, first.split)[first.layout_index]
    novel = first.split == "test_novel"
    common = dict(render=render, novel=novel, lead=lead, benchmark=first.benchmark)
    if first.pair_seed is None:
        clip = generate_clip(first.scenario_type, layout, first.seed, index=first.index, **common)
        return {first.scenario_type: clip}
    names = {job.scenario_type: (job.index, job.seed) for job in unit}
    return generate_pair(layout, first.pair_seed, names, **common)


def _die_with_parent() -> None:
    # Linux: the kernel sends this worker SIGTERM when the parent exits, even by SIGKILL (PR_SET_PDEATHSIG).
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))
    except (OSError, AttributeError):  # pragma: no cover - no prctl: the ppid check between clips remains
        pass


def _stop_workers(processes: list, timeout: float = 10.0) -> None:
    # Terminate the workers still running and wait for them: none outlives the run.
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout)
        if process.is_alive():
            process.kill()
            process.join()


@contextlib.contextmanager
def _sigterm_interrupts():
    # SIGTERM raises Interrupted in the main thread, so `finally` blocks stop the workers and free the lock.
    def handler(signum, frame):
        raise Interrupted(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _progress(total: int, initial: int):
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, initial=initial, unit="clip", desc="generating")


def generate(
    out: str | os.PathLike,
    clips_per_type: int,
    seed: int,
    *,
    workers: int = 1,
    render: bool = True,
    progress: bool = True,
    shard: tuple[int, int] | None = None,
    force: bool = False,
    lead: int = 0,
    benchmark: str = DEFAULT_BENCHMARK,
) -> dict[str, int]:
    """Generate (or complete) a dataset in ``out``; returns counts of written, skipped and failed clips.

    ``benchmark``: which scenes (``scenarios.benchmarks``): ``"default"``, every manoeuvre family of the
    four types, or ``"lookalike"``, only look-alike families (interactive and obstacle: their risky
    branch, each with its negative twin among the non-interactive clips; docs/data.md, "Look-alike
    families").

    ``lead`` [frames]: anticipation labels, interactive and obstacle windows opened up to ``lead``
    frames before the ego's reaction (:func:`~torchrl_riskworld.data.labels.anticipation_window`);
    0 (default): RiskBench's reaction windows. The same seed gives the same scenes and frames
    for every ``lead``; only the labels differ.

    ``shard=(i, n)`` generates only shard i of n (:func:`shard_jobs`) and writes no metadata:
    several machines run shards 1..n with the same arguments, their ``out`` folders are copied
    into one, and an unsharded run there (every clip found, none generated) writes the metadata
    and split.json, byte-identical to a single unsharded run (docs/data.md).

    ``out`` must be new, empty, or hold the dataset of these same arguments (its ``manifest.json``);
    ``force=True`` first removes the generator's files (:data:`GENERATED`) there, and nothing else; a
    symbolic link among them is refused (``data.output_paths.remove_owned``).
    While it runs, a lock file in ``out`` keeps a second run (of the same shard, or any run beside
    an unsharded one) out. Workers are stopped and joined on any exit, an interrupt included.

    Raises:
        ValueError: ``clips_per_type`` or ``workers`` below 1.
        OutDirRefused: ``out`` holds another dataset (another manifest) or files without a manifest.
        LockHeld: another live run writes into ``out`` (the message names its pid).
        RuntimeError: a worker failed; rerun the same command to resume.
    """
    if clips_per_type < 1 or workers < 1:
        raise ValueError(f"clips_per_type and workers must be >= 1, got {clips_per_type}, {workers}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutDirRefused(f"{out}: not a directory")
    # The same manifest for every shard, so that copying shards into one folder agrees.
    if lead < 0:
        raise ValueError(f"lead must be >= 0 frames, got {lead}")
    benchmark_types(benchmark)  # an unknown benchmark is a ValueError before anything is written
    manifest = {
        "clips_per_type": clips_per_type,
        "seed": seed,
        "render": render,
        "lead": lead,
        "generator": "torchrl_riskworld.data.generate",
    }
    if benchmark != DEFAULT_BENCHMARK:  # a default dataset's manifest stays as it was
        manifest["benchmark"] = benchmark
        manifest["road_families"] = list(benchmark_road_families(benchmark))
    if benchmark in PAIRED_BENCHMARKS:
        manifest["pairs"] = True
        manifest["types"] = list(benchmark_types(benchmark))
    # The writer lock of every command (data.lock); a shard takes its own, which shards share a folder with
    lock = DirectoryLock(out) if shard is None else DirectoryLock(out, shard_lock(*shard), (WRITER_LOCK,))
    with lock:
        _refuse_to_mix(out, manifest, force)
        return _generate_locked(out, manifest, workers=workers, render=render, progress=progress, shard=shard)


def _earlier_plan(previous: dict, manifest: dict) -> list[str]:
    # The plan keys (road_families, pairs) that `previous` predates, when it differs from `manifest` in
    # them only: a set of the benchmark's plan before a family joined it or before its clips were paired.
    differ = {key for key in set(previous) | set(manifest) if previous.get(key) != manifest.get(key)}
    plan_keys = {"road_families", "pairs", "types"}
    return sorted(differ) if differ and differ <= plan_keys and not differ & set(previous) else []


def _earlier_plan_why(earlier: list[str], previous: dict, manifest: dict) -> str:
    # How a set of an earlier plan (`_earlier_plan`) differs from this version's.
    parts = []
    if "road_families" in earlier:
        then, now = (", ".join(manifest_road_families(m)) for m in (previous, manifest))
        parts.append(f"over its earlier road families ({then}; this version plans {now})")
    if "pairs" in earlier:
        parts.append("with unpaired clips (this version draws each index's two clips from one scene)")
    if "types" in earlier:
        then, now = (", ".join(manifest_types(m)) for m in (previous, manifest))
        parts.append(f"over its earlier types ({then}; this version plans {now})")
    return (
        f"holds a {manifest['benchmark']} set planned {' and '.join(parts)}: it can be read and checked, but "
        "is completed only by the version that made it"
    )


def _refuse_to_mix(out: Path, manifest: dict, force: bool) -> None:
    # `out` is new or empty, or holds the dataset of this manifest; else refused, or cleared of the
    # generator's files with `force`.
    entries = sorted(path.name for path in out.iterdir() if not is_lock_file(path))
    if not entries:
        return
    manifest_path = out / MANIFEST_FILE
    try:
        previous = read_json(manifest_path) if manifest_path.is_file() else None
    except (OSError, JSONFileError):
        previous = "unreadable"
    if isinstance(previous, dict) and "lead" not in previous:
        previous = {**previous, "lead": 0}  # written before anticipation labels existed: reaction windows
    if previous == manifest:
        return
    if not force:
        if previous is None:
            shown = ", ".join(entries[:5]) + (f" and {len(entries) - 5} more" if len(entries) > 5 else "")
            why = f"is not empty ({shown}) and holds no {MANIFEST_FILE}: not a dataset of this generator"
        elif not isinstance(previous, dict):
            why = f"holds an unreadable {manifest_path}"
        else:
            differ = [
                f"{key} {previous.get(key)!r} there, {manifest.get(key)!r} asked"
                for key in sorted(set(previous) | set(manifest))
                if previous.get(key) != manifest.get(key)
            ]
            why = f"holds a dataset generated with other arguments ({'; '.join(differ)})"
            earlier = _earlier_plan(previous, manifest)
            if earlier:
                why = _earlier_plan_why(earlier, previous, manifest)
        raise OutDirRefused(
            f"{out} {why}; refusing to mix or overwrite. Use a new or empty --out, rerun the "
            f"command that made it to resume it, or pass --force to remove the generator's "
            f"files there ({', '.join(GENERATED)}) and generate anew"
        )
    remove_owned(out, GENERATED)  # a symbolic link among them is refused, never followed


def _generate_locked(
    out: Path, manifest: dict, *, workers: int, render: bool, progress: bool, shard: tuple[int, int] | None
) -> dict[str, int]:
    jobs = shard_jobs(plan_of_manifest(manifest), shard)
    names = {job: _job_name(job) for job in jobs}
    (out / CLIPS_DIR).mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / MANIFEST_FILE, manifest)
    for stale in (out / CLIPS_DIR).glob("*/.*.tmp-*"):  # left by an interrupted run
        # A shard may share `out` with shards running elsewhere: it removes only its own clips' leftovers.
        if shard is None or any(
            stale.name.startswith(f".{names[job]}.tmp-")
            for job in jobs
            if job.scenario_type == stale.parent.name
        ):
            shutil.rmtree(stale, ignore_errors=True)
    todo = [job for job in jobs if not (_clip_dir(out, job, names[job]) / ANNOTATION_FILE).is_file()]
    counts = Counter(skipped=len(jobs) - len(todo))
    failed: dict[str, str] = {}
    if todo:
        missing = set(todo)
        by_family: dict[str, list] = defaultdict(list)
        for unit in generation_units(jobs):
            write = [job for job in unit if job in missing]
            if write:
                by_family[unit[0].family].append((unit, write))
        chunks = _chunks(by_family, max(1, workers))
        context = multiprocessing.get_context("spawn")
        results = context.Queue()
        bar = _progress(len(jobs), counts["skipped"]) if progress else None
        pending, running, errors, done = list(chunks), [], [], 0
        started = []  # every worker, stopped and joined however the loop ends
        try:
            while done < len(todo):
                while pending and len(running) < workers:
                    process = context.Process(
                        target=_run_jobs,
                        args=(pending.pop(0), str(out), render, results, manifest["lead"]),
                        daemon=True,
                    )
                    process.start()
                    running.append(process)
                    started.append(process)
                try:
                    status, scenario_type, message, name = results.get(timeout=1.0)
                except queue.Empty:
                    running = [p for p in running if p.is_alive()]
                    if not running and not pending and results.empty():
                        errors.append(f"{len(todo) - done} clip(s) not reported: a worker died")
                        counts["error"] += 1
                        break
                    continue
                done += 1
                counts["written" if status == "ok" else status] += 1
                if status == "failed":
                    failed[name] = message
                if status != "ok":
                    errors.append(f"{scenario_type}: {message}")
                    print(f"warning: {scenario_type}: {message}", file=sys.stderr)
                if bar is not None:
                    bar.update(1)
            for process in running:
                process.join()
        finally:
            _stop_workers(started)
            if bar is not None:
                bar.close()
        if counts["error"]:
            raise RuntimeError(
                f"{counts['error']} worker error(s); fix and rerun the same command to resume:\n"
                + "\n".join(errors)
            )
    if shard is None:
        write_metadata(out)
        # Every missing clip of the plan was retried above, so this run's failures are all of them.
        if failed:
            write_json_atomic(out / FAILED_FILE, failed)
        else:
            (out / FAILED_FILE).unlink(missing_ok=True)
    return dict(counts)


def _chunks(by_family: dict[str, list], workers: int) -> list[list]:
    # Split each family's units into pieces of at most half a worker's share, so that `workers` processes
    # stay busy when one family holds most units (a look-alike set's highways); a piece never mixes
    # families. Largest first.
    total = sum(len(units) for units in by_family.values())
    size = max(1, -(-total // (2 * workers)))
    pieces = []
    for units in by_family.values():
        count = -(-len(units) // size)
        step = -(-len(units) // count)
        pieces += [units[i : i + step] for i in range(0, len(units), step)]
    return sorted(pieces, key=len, reverse=True)
