"""``--check`` and ``--add-digests`` of the generator: validate a generated dataset, add digests to older
data.

:func:`check` never raises on bad data: it returns one message per problem, each naming its file (clips,
feature caches, metadata, split.json, and the clips against the plan of ``manifest.json``). What is
refused and why: ``docs/data.md``, "Integrity".
"""

from __future__ import annotations

import os
import warnings
from collections import defaultdict
from pathlib import Path

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import (
    ANNOTATION_FILE,
    CLIPS_DIR,
    DIGEST_SKIP,
    SPLIT_FILE,
    ClipAnnotation,
    CorruptClipError,
    load_annotation,
    load_clip,
    read_split_file,
)
from torchrl_riskworld.data.feature_cache import FEATURES_DIR, load_features
from torchrl_riskworld.data.generation import FAILED_FILE, MANIFEST_FILE, _job_name, plan_of_manifest
from torchrl_riskworld.data.integrity import MissingDigestsWarning, has_digests, write_digests
from torchrl_riskworld.data.json_io import JSONFileError, read_json
from torchrl_riskworld.data.metadata import (
    metadata_files,
)
from torchrl_riskworld.data.scenarios.roads import map_split


def check(out: str | os.PathLike) -> list[str]:
    """Validate a dataset; returns one message per problem, each naming its file, and never raises on bad
    data.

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
    problems += _check_pairs(valid)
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
        problems.append(
            f"{directory}: no digests.json (written before clips carried digests), so a changed byte "
            f"cannot be detected; add them with python -m torchrl_riskworld.data.generate "
            f"--add-digests {directory.parent.parent.parent}"
        )
    if annotation.scenario_type != directory.parent.name:
        problems.append(
            f"{directory}: a {annotation.scenario_type} clip in the {directory.parent.name} folder"
        )
    if annotation.name != directory.name:
        problems.append(
            f"{directory / ANNOTATION_FILE}: names the clip {annotation.name!r}, its folder is "
            f"{directory.name!r}"
        )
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
            problems.append(
                f"{cache}: no digests.json (cached before caches carried digests); add them with "
                f"python -m torchrl_riskworld.data.generate --add-digests {directory.parent.parent.parent}"
            )
    valid[annotation.name] = annotation
    return problems


def _check_layouts(valid: dict[str, ClipAnnotation]) -> list[str]:
    layout_splits: dict[str, set] = defaultdict(set)
    for annotation in valid.values():
        layout_splits[annotation.layout_id].add(map_split(annotation.split or ""))
    return [
        f"layout {layout_id} is in several splits: {sorted(map(str, splits))}"
        for layout_id, splits in layout_splits.items()
        if len(splits) > 1
    ]


#: What a look-alike pair's two clips share (the scene, where it is cut, the split): an annotation's field or
#: ``extra`` key.
PAIR_SHARES = ("split", "layout_id", "scene_seed", "decision_frame", "family")


def _check_pairs(valid: dict[str, ClipAnnotation]) -> list[str]:
    # A paired clip's twin names it back, takes the other branch and shares its scene; a twin that is not
    # there is the plan check's (a missing clip) or the clip check's to report.
    problems, seen = [], set()
    for name, annotation in sorted(valid.items()):
        twin = valid.get(annotation.extra.get("pair"))
        if twin is None or frozenset((name, twin.name)) in seen:  # each pair once
            continue
        seen.add(frozenset((name, twin.name)))
        differ = [
            key
            for key in PAIR_SHARES
            if getattr(annotation, key, annotation.extra.get(key)) != getattr(twin, key, twin.extra.get(key))
        ]
        if twin.extra.get("pair") != name:
            differ.append("pair (it names another clip)")
        if annotation.extra.get("branch") == twin.extra.get("branch"):
            differ.append("branch (both the same)")
        if differ:
            problems.append(
                f"look-alike pair {name} / {twin.name}: the two clips differ in {', '.join(differ)}; they "
                "must be one scene's two branches (regenerate them)"
            )
    return problems


def _check_metadata(out: Path, readable: list[ClipAnnotation]) -> list[str]:
    problems = []
    for relative, expected in metadata_files(readable).items():
        path = out / relative
        try:
            stored = read_split_file(path) if relative == SPLIT_FILE else read_json(path)
        except CorruptClipError as err:
            problems.append(str(err))
            continue
        except (OSError, JSONFileError) as err:
            problems.append(
                f"{path}: {type(err).__name__}: {err} (rerun generate without --shard to write it)"
            )
            continue
        if stored == expected:
            continue
        if not isinstance(stored, dict):
            problems.append(
                f"{path}: a JSON {type(stored).__name__}, expected an object (rerun generate to rewrite)"
            )
            continue
        inner = stored.get("clips", {}) if relative == SPLIT_FILE else stored
        listed = expected["clips"] if relative == SPLIT_FILE else expected
        unlisted, unknown = sorted(set(listed) - set(inner)), sorted(set(inner) - set(listed))
        wrong = sorted(name for name in set(inner) & set(listed) if inner[name] != listed[name])
        detail = "; ".join(
            f"{what}: {names[0]!r}" + (f" and {len(names) - 1} more" if len(names) > 1 else "")
            for what, names in (("not listed", unlisted), ("no such clip", unknown), ("another value", wrong))
            if names
        )
        problems.append(
            f"{path}: lists {len(inner)} entries, the clips' annotations give {len(listed)} "
            f"({detail or 'the layouts differ'}); rerun generate to rewrite it"
        )
    return problems


def _check_plan(out: Path, on_disk: set[tuple[str, str]]) -> list[str]:
    path = out / MANIFEST_FILE
    if not path.is_file():
        return []  # a dataset assembled by other means: nothing to compare with
    try:
        manifest = read_json(path)
        clips_per_type, seed = manifest["clips_per_type"], manifest["seed"]
        if (
            not all(isinstance(v, int) and not isinstance(v, bool) for v in (clips_per_type, seed))
            or not 1 <= clips_per_type <= 10**6
        ):
            raise TypeError(
                f"clips_per_type must be an integer in [1, 1e6] and seed an integer, got "
                f"{clips_per_type!r}, {seed!r}"
            )
        failed = read_json(out / FAILED_FILE) if (out / FAILED_FILE).is_file() else {}
        if not isinstance(failed, dict):
            raise TypeError(f"{out / FAILED_FILE} must be a JSON object {{name: reason}}")
    except (OSError, JSONFileError, KeyError, TypeError) as err:
        return [
            f"{path}: unreadable manifest ({type(err).__name__}: {err}); the clips cannot be compared with a "
            "plan"
        ]
    try:
        jobs = plan_of_manifest(manifest)
    except ValueError as err:
        return [f"{path}: {err}; the clips cannot be compared with a plan"]
    planned = {(job.scenario_type, _job_name(job)) for job in jobs}
    missing = sorted(key for key in planned - on_disk if key[1] not in failed)
    extra = sorted(on_disk - planned)
    problems = []
    if missing:
        problems.append(
            f"{out / CLIPS_DIR}: {len(missing)} clip(s) of the plan in {path.name} are missing "
            f"(first: {'/'.join(missing[0])}); rerun the generate command to complete the dataset"
        )
    if extra:
        problems.append(
            f"{out / CLIPS_DIR}: {len(extra)} clip(s) are not in the plan of {path.name} "
            f"(clips_per_type={clips_per_type}, seed={seed}; first: {'/'.join(extra[0])}): "
            f"mixed in from another run?"
        )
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
