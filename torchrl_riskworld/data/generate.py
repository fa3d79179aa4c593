"""Generate a RiskBench-like dataset on highway-env: parallel, resumable, deterministic per seed.

Usage::

    python -m torchrl_riskworld.data.generate --out data/small --clips-per-type 40 --seed 0 --workers 2
    python -m torchrl_riskworld.data.generate --check data/small     # validate every file, digests, the plan
    python -m torchrl_riskworld.data.generate --add-digests data/old # digests for clips written before them
    python -m torchrl_riskworld.data.generate --stats data/small     # the dataset card (--json FILE too)
    python -m torchrl_riskworld.data.generate --out DIR --clips-per-type 200 --seed 0 --shard 2/4  # one machine's part

Layout of ``--out``::

    clips/{type}/{name}/            one clip (memory-mapped TensorDict + annotation.json)
    GT_risk/{type}.json             {name: [risk actor ids]} (RiskBench format; [null] if none)
    GT_critical_point/{type}.json   {name: frame}
    behavior/{type}.json            {basic: {variant: [start, end]}} (interactive, obstacle)
    split.json                      {"layouts": {layout_id: split}, "clips": {name: split}}
    manifest.json                   the generation arguments
    failed.json                     {name: reason} of the planned clips whose generation failed (if any)
    .generate.lock                  while a run writes here (one per shard: .generate-shard-I-of-N.lock)

Clip i of a type goes to split test when i % 10 < 2, val when i % 10 == 2, test_novel when
i % 10 == 3 (on the test maps, with the held-out manoeuvre families and parameter ranges), train
otherwise, on a layout of that split (layouts never cross train / val / test), alternating road families; its seed
is derived from (seed, type, i) alone, so the same seed gives the same clips whatever the
number of workers and however often the run was interrupted. Each clip is written atomically
and skipped when already present.

``--out`` must be new, empty, or hold the dataset of the same command (same ``manifest.json``);
anything else is refused unless ``--force`` (docs/data.md, "What generate and --check refuse").

``--shard i/n`` (1 <= i <= n) generates every n-th clip of the plan, from the i-th, and no
metadata. Copy the n shards' folders into one and rerun the command there without ``--shard``:
it finds every clip, generates none, and writes the metadata and split.json from the union,
byte-identical to one unsharded run with the same seed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import queue
import shutil
import signal
import sys
import warnings
import zlib
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.cli import add_verbose_flag, run_main
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import (
    ANNOTATION_FILE,
    CLIPS_DIR,
    DIGEST_SKIP,
    SPLIT_FILE,
    SPLITS,
    ClipAnnotation,
    CorruptClipError,
    load_annotation,
    load_clip,
    read_split_file,
    save_clip,
)
from torchrl_riskworld.data.feature_cache import FEATURES_DIR, load_features
from torchrl_riskworld.data.integrity import MissingDigestsWarning, has_digests, write_digests
from torchrl_riskworld.data.lock import DirectoryLock, LockHeld
from torchrl_riskworld.data.metadata import (  # moved; importable here too (deprecated)
    METADATA_DIRS,
    metadata_files,
    write_metadata,
)
from torchrl_riskworld.data.metadata import WINDOWED as WINDOWED  # deprecated alias
from torchrl_riskworld.data.metadata import annotations as annotations  # deprecated alias
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.data.scenarios.episode import GenerationFailed, clip_name, generate_clip
from torchrl_riskworld.data.scenarios.roads import FAMILIES, layouts_in, map_split
from torchrl_riskworld.geometry import distance

MANIFEST_FILE = "manifest.json"
FAILED_FILE = "failed.json"
#: What the generator writes in ``--out``: all that ``--force`` removes, nothing else.
GENERATED = (CLIPS_DIR, *METADATA_DIRS, SPLIT_FILE, MANIFEST_FILE, FAILED_FILE)
_LOCK, _SHARD_LOCKS = ".generate.lock", ".generate-shard-*.lock"


class OutDirRefused(RuntimeError, ValueError):
    """``--out`` holds another dataset or files that are not the generator's; nothing was written."""


class Interrupted(KeyboardInterrupt):
    """The run got SIGTERM (``signum``); its workers were stopped and the run can be resumed."""

    def __init__(self, signum: int):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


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
    return clip_name(layouts_in(job.family, job.split)[job.layout_index], job.index, job.seed)


def _run_jobs(jobs: list[Job], out: str, render: bool, results, lead: int = 0) -> None:
    # Worker process: one road family per process (highway-env keeps process-wide state).
    torch.set_num_threads(1)
    parent = os.getppid()
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops the workers
    for job in jobs:
        if os.getppid() != parent:  # the parent is gone: stop writing into its --out
            return
        layout = layouts_in(job.family, job.split)[job.layout_index]
        try:
            clip, annotation = generate_clip(job.scenario_type, layout, job.seed, index=job.index, render=render,
                                             novel=job.split == "test_novel", lead=lead)  # fmt: skip
            annotation.split = job.split
            save_clip(_clip_dir(Path(out), job, annotation.name), clip, annotation)
            results.put(("ok", job.scenario_type, annotation.name, annotation.name))
        except GenerationFailed as err:
            results.put(("failed", job.scenario_type, str(err), _job_name(job)))
        except Exception as err:  # report and stop this worker; the run can be resumed
            results.put(("error", job.scenario_type, f"{type(err).__name__}: {err}", _job_name(job)))
            return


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


def generate(out: str | os.PathLike, clips_per_type: int, seed: int, *, workers: int = 1, render: bool = True,
             progress: bool = True, shard: tuple[int, int] | None = None, force: bool = False,
             lead: int = 0) -> dict[str, int]:  # fmt: skip
    """Generate (or complete) a dataset in ``out``; returns counts of written, skipped and failed clips.

    ``lead`` [frames]: anticipation labels, interactive and obstacle windows opened up to ``lead``
    frames before the ego's reaction (:func:`~torchrl_riskworld.data.labels.anticipation_window`);
    0 (default): RiskBench's reaction windows. The same seed gives the same scenes and frames
    for every ``lead``; only the labels differ.

    ``shard=(i, n)`` generates only shard i of n (:func:`shard_jobs`) and writes no metadata:
    several machines run shards 1..n with the same arguments, their ``out`` folders are copied
    into one, and an unsharded run there (every clip found, none generated) writes the metadata
    and split.json, byte-identical to a single unsharded run (docs/data.md).

    ``out`` must be new, empty, or hold the dataset of these same arguments (its ``manifest.json``);
    ``force=True`` first removes the generator's files (:data:`GENERATED`) there, and nothing else.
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
    manifest = {"clips_per_type": clips_per_type, "seed": seed, "render": render, "lead": lead,
                "generator": "torchrl_riskworld.data.generate"}  # fmt: skip
    name = _LOCK if shard is None else f".generate-shard-{shard[0]}-of-{shard[1]}.lock"
    with DirectoryLock(out, name, excludes=(_SHARD_LOCKS,) if shard is None else (_LOCK,)):
        _refuse_to_mix(out, manifest, force)
        return _generate_locked(out, manifest, workers=workers, render=render, progress=progress, shard=shard)


def _refuse_to_mix(out: Path, manifest: dict, force: bool) -> None:
    # `out` is new or empty, or holds the dataset of this manifest; else refused, or cleared of the
    # generator's files with `force`.
    entries = sorted(path.name for path in out.iterdir() if not path.name.startswith(".generate"))
    if not entries:
        return
    manifest_path = out / MANIFEST_FILE
    try:
        previous = json.loads(manifest_path.read_text()) if manifest_path.is_file() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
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
            differ = [f"{key} {previous.get(key)!r} there, {manifest.get(key)!r} asked"
                      for key in sorted(set(previous) | set(manifest)) if previous.get(key) != manifest.get(key)]  # fmt: skip
            why = f"holds a dataset generated with other arguments ({'; '.join(differ)})"
        raise OutDirRefused(f"{out} {why}; refusing to mix or overwrite. Use a new or empty --out, rerun the "
                            f"command that made it to resume it, or pass --force to remove the generator's "
                            f"files there ({', '.join(GENERATED)}) and generate anew")  # fmt: skip
    for entry in GENERATED:
        path = out / entry
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def _generate_locked(out: Path, manifest: dict, *, workers: int, render: bool, progress: bool,
                     shard: tuple[int, int] | None) -> dict[str, int]:  # fmt: skip
    clips_per_type, seed = manifest["clips_per_type"], manifest["seed"]
    jobs = shard_jobs(plan(clips_per_type, seed), shard)
    names = {job: _job_name(job) for job in jobs}
    (out / CLIPS_DIR).mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / MANIFEST_FILE, manifest)
    for stale in (out / CLIPS_DIR).glob("*/.*.tmp-*"):  # left by an interrupted run
        # A shard may share `out` with shards running elsewhere: it removes only its own clips' leftovers.
        if shard is None or any(stale.name.startswith(f".{names[job]}.tmp-") for job in jobs
                                if job.scenario_type == stale.parent.name):  # fmt: skip
            shutil.rmtree(stale, ignore_errors=True)
    todo = [job for job in jobs if not (_clip_dir(out, job, names[job]) / ANNOTATION_FILE).is_file()]
    counts = Counter(skipped=len(jobs) - len(todo))
    failed: dict[str, str] = {}
    if todo:
        by_family: dict[str, list[Job]] = defaultdict(list)
        for job in todo:
            by_family[job.family].append(job)
        chunks = _chunks(by_family, max(1, workers))
        context = multiprocessing.get_context("spawn")
        results = context.Queue()
        bar = _progress(len(jobs), counts["skipped"]) if progress else None
        pending, running, errors, done = list(chunks), [], [], 0
        started = []  # every worker, stopped and joined however the loop ends
        try:
            while done < len(todo):
                while pending and len(running) < workers:
                    process = context.Process(target=_run_jobs, args=(pending.pop(0), str(out), render, results,
                                                                          manifest["lead"]),
                                              daemon=True)  # fmt: skip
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
                f"{counts['error']} worker error(s); fix and rerun the same command to resume:\n" + "\n".join(errors)
            )
    if shard is None:
        write_metadata(out)
        # Every missing clip of the plan was retried above, so this run's failures are all of them.
        if failed:
            write_json_atomic(out / FAILED_FILE, failed)
        else:
            (out / FAILED_FILE).unlink(missing_ok=True)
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




def check(out: str | os.PathLike) -> list[str]:
    """Validate a dataset; returns one message per problem, each naming its file, and never raises on bad data.

    Every clip is loaded with its digests verified and its values checked (``load_clip``), every
    feature cache too (``load_features``); a clip without digests is a problem (``--add-digests``).
    The metadata and split.json must be what the clips' annotations give (:func:`metadata_files`),
    layouts must not cross splits, and, when ``manifest.json`` is there, the clips on disk must be
    the plan it describes: planned clips missing (but those ``failed.json`` lists) and clips of no
    plan (mixed in from another run) are reported.
    """
    out = Path(out)
    if not (out / CLIPS_DIR).is_dir():
        return [f"{out / CLIPS_DIR}: missing (not a generated dataset?)"]
    problems: list[str] = []
    valid: dict[str, ClipAnnotation] = {}
    readable: list[ClipAnnotation] = []  # what the metadata was written from
    on_disk: set[tuple[str, str]] = set()
    for directory in sorted((out / CLIPS_DIR).glob("*/*")):
        if directory.name.startswith("."):
            problems.append(f"{directory}: leftover temporary directory (an interrupted write)")
            continue
        on_disk.add((directory.parent.name, directory.name))
        try:
            problems += _check_clip(directory, valid, readable)
        except Exception as err:  # noqa: BLE001 -- --check reports, it never crashes on a bad file
            problems.append(f"{directory}: could not be checked ({type(err).__name__}: {err})")
    problems += _check_layouts(valid)
    problems += _check_metadata(out, readable)
    problems += _check_plan(out, on_disk)
    return problems


def _check_clip(directory: Path, valid: dict, readable: list) -> list[str]:
    if not directory.is_dir():
        return [f"{directory}: not a clip directory"]
    try:
        readable.append(load_annotation(directory))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MissingDigestsWarning)  # reported below, as a problem
            td, annotation = load_clip(directory)
    except (CorruptClipError, FileNotFoundError) as err:
        return [str(err)]
    problems = []
    if not has_digests(directory):
        problems.append(f"{directory}: no digests.json (written before clips carried digests), so a changed byte "
                        f"cannot be detected; add them with python -m torchrl_riskworld.data.generate "
                        f"--add-digests {directory.parent.parent.parent}")  # fmt: skip
    if annotation.scenario_type != directory.parent.name:
        problems.append(f"{directory}: a {annotation.scenario_type} clip in the {directory.parent.name} folder")
    if annotation.name != directory.name:
        problems.append(f"{directory / ANNOTATION_FILE}: names the clip {annotation.name!r}, its folder is "
                        f"{directory.name!r}")  # fmt: skip
    T, M = td.batch_size[0], td.get(keys.CLIP_ACTOR_ID).shape[1]
    for cache in sorted((directory / FEATURES_DIR).glob("[!.]*")):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", MissingDigestsWarning)
                load_features(directory, cache.name, num_frames=T, num_slots=M)
        except (CorruptClipError, FileNotFoundError, ValueError) as err:
            problems.append(str(err))
            continue
        if not has_digests(cache):
            problems.append(f"{cache}: no digests.json (cached before caches carried digests); add them with "
                            f"python -m torchrl_riskworld.data.generate --add-digests {directory.parent.parent.parent}")  # fmt: skip
    valid[annotation.name] = annotation
    return problems


def _check_layouts(valid: dict[str, ClipAnnotation]) -> list[str]:
    layout_splits: dict[str, set] = defaultdict(set)
    for annotation in valid.values():
        layout_splits[annotation.layout_id].add(map_split(annotation.split or ""))
    return [f"layout {layout_id} is in several splits: {sorted(map(str, splits))}"
            for layout_id, splits in layout_splits.items() if len(splits) > 1]  # fmt: skip


def _check_metadata(out: Path, readable: list[ClipAnnotation]) -> list[str]:
    problems = []
    for relative, expected in metadata_files(readable).items():
        path = out / relative
        try:
            stored = read_split_file(path) if relative == SPLIT_FILE else json.loads(path.read_text())
        except CorruptClipError as err:
            problems.append(str(err))
            continue
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            problems.append(f"{path}: {type(err).__name__}: {err} (rerun generate without --shard to write it)")
            continue
        if stored == expected:
            continue
        if not isinstance(stored, dict):
            problems.append(f"{path}: a JSON {type(stored).__name__}, expected an object (rerun generate to rewrite)")
            continue
        inner = stored.get("clips", {}) if relative == SPLIT_FILE else stored
        listed = expected["clips"] if relative == SPLIT_FILE else expected
        unlisted, unknown = sorted(set(listed) - set(inner)), sorted(set(inner) - set(listed))
        wrong = sorted(name for name in set(inner) & set(listed) if inner[name] != listed[name])
        detail = "; ".join(f"{what}: {names[0]!r}" + (f" and {len(names) - 1} more" if len(names) > 1 else "")
                           for what, names in (("not listed", unlisted), ("no such clip", unknown),
                                               ("another value", wrong)) if names)  # fmt: skip
        problems.append(f"{path}: lists {len(inner)} entries, the clips' annotations give {len(listed)} "
                        f"({detail or 'the layouts differ'}); rerun generate to rewrite it")  # fmt: skip
    return problems


def _check_plan(out: Path, on_disk: set[tuple[str, str]]) -> list[str]:
    path = out / MANIFEST_FILE
    if not path.is_file():
        return []  # a dataset assembled by other means: nothing to compare with
    try:
        manifest = json.loads(path.read_text())
        clips_per_type, seed = manifest["clips_per_type"], manifest["seed"]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (clips_per_type, seed)) \
                or not 1 <= clips_per_type <= 10**6:  # fmt: skip
            raise TypeError(f"clips_per_type must be an integer in [1, 1e6] and seed an integer, got "
                            f"{clips_per_type!r}, {seed!r}")  # fmt: skip
        failed = json.loads((out / FAILED_FILE).read_text()) if (out / FAILED_FILE).is_file() else {}
        if not isinstance(failed, dict):
            raise TypeError(f"{out / FAILED_FILE} must be a JSON object {{name: reason}}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as err:
        return [f"{path}: unreadable manifest ({type(err).__name__}: {err}); the clips cannot be compared with a plan"]
    planned = {(job.scenario_type, _job_name(job)) for job in plan(clips_per_type, seed)}
    missing = sorted(key for key in planned - on_disk if key[1] not in failed)
    extra = sorted(on_disk - planned)
    problems = []
    if missing:
        problems.append(f"{out / CLIPS_DIR}: {len(missing)} clip(s) of the plan in {path.name} are missing "
                        f"(first: {'/'.join(missing[0])}); rerun the generate command to complete the dataset")  # fmt: skip
    if extra:
        problems.append(f"{out / CLIPS_DIR}: {len(extra)} clip(s) are not in the plan of {path.name} "
                        f"(clips_per_type={clips_per_type}, seed={seed}; first: {'/'.join(extra[0])}): "
                        f"mixed in from another run?")  # fmt: skip
    return problems


def add_digests(out: str | os.PathLike) -> tuple[int, list[str]]:
    """Write ``digests.json`` for every clip and feature cache of a dataset that has none (older data).

    Each one is loaded and value-checked first; an existing digest file is never replaced (a
    mismatch stays a problem for :func:`check`). Returns (digest files written, problems).
    """
    written, problems = 0, []
    for directory in sorted((Path(out) / CLIPS_DIR).glob("*/[!.]*")):
        try:
            if not has_digests(directory):
                load_clip(directory, verify=False)
                write_digests(directory, skip=DIGEST_SKIP)
                written += 1
            for cache in sorted((directory / FEATURES_DIR).glob("[!.]*")):
                if not has_digests(cache):
                    load_features(directory, cache.name, verify=False)
                    write_digests(cache)
                    written += 1
        except (CorruptClipError, FileNotFoundError, ValueError) as err:
            problems.append(f"{err} (no digests written)")
    return written, problems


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


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_riskworld.data.generate",
        description="Generate a RiskBench-like dataset on highway-env (resumable: rerun the same command "
        "to complete an interrupted run), validate one (--check) or describe one (--stats).",
    )
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--out", type=Path, help="dataset directory to create or complete")
    action.add_argument("--check", type=Path, metavar="DIR",
                        help="validate every clip (digests, types, values), feature cache and metadata file of DIR, "
                        "and compare its clips with the plan in its manifest.json")  # fmt: skip
    action.add_argument("--add-digests", type=Path, metavar="DIR",
                        help="write digests.json for the clips and feature caches of DIR that have none (data "
                        "written before digests); each is value-checked first, existing digests are kept")  # fmt: skip
    action.add_argument("--stats", type=Path, metavar="DIR",
                        help="print the dataset card of DIR, with the Range (5m)/(10m) F1 and FA per split")  # fmt: skip
    parser.add_argument("--clips-per-type", type=_positive_int, default=40,
                        help="clips of each scenario type, >= 1 (default 40)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--workers", type=_positive_int, default=max(1, (os.cpu_count() or 1)),
                        help="worker processes, >= 1 (default: one per core)")  # fmt: skip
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
    parser.add_argument("--force", action="store_true",
                        help="with --out: generate even where DIR holds another dataset or files without a "
                        f"manifest.json, after removing the generator's files there ({', '.join(GENERATED)}); "
                        "nothing else is touched")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verbose_flag(parser)
    args = parser.parse_args(argv)
    if args.shard is not None and args.out is None:
        parser.error("--shard goes with --out")
    if args.force and args.out is None:
        parser.error("--force goes with --out")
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
    if not 0.0 <= args.lead <= 10.0:  # NaN fails too
        parser.error(f"--lead must be in [0, 10] seconds, got {args.lead}")
    lead = round(args.lead * 20)  # frames at 20 FPS
    if args.add_digests is not None:
        written, problems = add_digests(args.add_digests)
        for problem in problems:
            print(problem)
        print(f"{args.add_digests}: {written} digest file(s) written, {len(problems)} problem(s)")
        return 1 if problems else 0
    try:
        with _sigterm_interrupts():
            counts = generate(args.out, args.clips_per_type, args.seed, workers=args.workers, render=args.render,
                              progress=not args.no_progress, shard=args.shard, force=args.force,
                              lead=lead)  # fmt: skip
    except (OutDirRefused, LockHeld) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM (Interrupted): the workers are stopped and joined
        signum = getattr(err, "signum", signal.SIGINT)
        print(f"{args.out}: interrupted by {signal.Signals(signum).name}; workers stopped. Rerun the same command "
              f"to resume", file=sys.stderr)  # fmt: skip
        return 128 + signum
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
    sys.exit(run_main(main))
