"""Export a generated dataset in RiskBench's own on-disk layout, so that RiskBench's tools run on it.

``python -m torchrl_riskworld.data.export_riskbench --data DIR --out OUT`` writes one scenario folder per
clip in CARLA's left-handed frame (the inverse of the loader's conversion) and the metadata of the exported
clips; ``riskbench.iter_riskbench(OUT, OUT)`` reads them back. What round-trips and what does not
(:func:`export_clip`): ``docs/data.md``, "Export to RiskBench's layout".

Examples:
    >>> import math
    >>> world_to_carla_xy(3.0, -4.0), heading_to_carla_yaw(-math.pi / 2), yaw_rate_to_carla(math.pi)
    ((3.0, 4.0), 90.0, -180.0)
"""

from __future__ import annotations

import os
import shutil
import sys
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.export_riskbench_args import MANIFEST_FILE, ExportArgs, parse_args
from torchrl_riskworld.data.export_riskbench_args import PROG as _PROG

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

from tensordict import TensorDictBase

from torchrl_riskworld import keys
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import (
    ANNOTATION_FILE,
    CLIPS_DIR,
    ClipAnnotation,
    CorruptClipError,
    find_clips,
    load_clip,
)
from torchrl_riskworld.data.dataset_dir import METADATA_DIRS
from torchrl_riskworld.data.json_io import read_json
from torchrl_riskworld.data.lock import LockHeld, is_lock_file, one_writer
from torchrl_riskworld.data.output_paths import (
    UnsafePathError,
    check_name,
    output_path,
    refuse_overlap,
    remove_owned,
)
from torchrl_riskworld.data.riskbench_layout import ID_MODULO, WINDOWED_TYPES, split_scenario_key
from torchrl_riskworld.data.riskbench_records import (  # the public names re-exported: they were defined here
    _CATEGORY_NAMES,
    HEIGHT,  # noqa: F401
    _actor_attribute,
    _bbox,
    _collision_frame,
    _frame_files,
    _obstacle_info,
    carla_box_corners,  # noqa: F401
    heading_to_carla_yaw,  # noqa: F401
    world_to_carla_xy,  # noqa: F401
    yaw_rate_to_carla,  # noqa: F401
)

#: What the export owns in ``--out``: the entries it writes, and the only ones ``--force`` removes.
OWNED = (*keys.SCENARIO_TYPES, *METADATA_DIRS, MANIFEST_FILE)
_STATIC_TOLERANCE = 1e-4  # [m], [rad]: an obstacle whose pose or size varies more is not static


class ExportError(ValueError):
    """The input cannot be exported (no dataset, no metadata entry, a non-empty ``--out``); one readable
    line."""


def scenario_folder_names(annotation: ClipAnnotation, source: str | os.PathLike) -> tuple[str, str]:
    """``(basic, variant)`` of a clip's name, each checked to be a plain folder name
    (:func:`~torchrl_riskworld.data.output_paths.check_name`): a name read from a clip never leads the export
    outside ``--out``.

    Raises:
        UnsafePathError: the name, its basic or its variant is no safe name (the message names ``source``).
        ValueError: the name is not a scenario key ``<basic>_<Weather>_<density>_``.
    """
    check_name(annotation.name, source)
    basic, variant = split_scenario_key(annotation.name)
    return check_name(basic, source), check_name(variant, source)


# --- one clip --------------------------------------------------------------------------------------


def _values(td: TensorDictBase) -> dict:
    """The clip's tensors as nested Python lists (one conversion per key)."""
    names = {
        "frame": keys.CLIP_FRAME,
        "ego_xy": keys.CLIP_EGO_XY,
        "ego_heading": keys.CLIP_EGO_HEADING,
        "ego_speed": keys.CLIP_EGO_SPEED,
        "ego_acc": keys.CLIP_EGO_ACCELERATION,
        "ego_yaw_rate": keys.CLIP_EGO_YAW_RATE,
        "ego_length": keys.CLIP_EGO_LENGTH,
        "ego_width": keys.CLIP_EGO_WIDTH,
        "present": keys.CLIP_ACTOR_PRESENT,
        "xy": keys.CLIP_ACTOR_XY,
        "heading": keys.CLIP_ACTOR_HEADING,
        "velocity": keys.CLIP_ACTOR_VELOCITY,
        "length": keys.CLIP_ACTOR_LENGTH,
        "width": keys.CLIP_ACTOR_WIDTH,
        "category": keys.CLIP_ACTOR_CATEGORY,
        "box_visible": keys.CLIP_ACTOR_BOX_VISIBLE,
    }
    return {name: td.get(key).tolist() for name, key in names.items()}


def ego_id_for(actor_ids: list[int]) -> int:
    """The ego's id in the export: the smallest id ≥ 0 that no actor has, modulo 65536 (RiskBench compares
    so).

    Examples:
        >>> ego_id_for([1, 2, 65536])
        3
    """
    taken = {int(i) % ID_MODULO for i in actor_ids}
    return next(i for i in range(len(taken) + 1) if i not in taken)


def _slots(v: dict, ids: list[int], name: str) -> tuple[list[tuple[int, int, str]], dict[int, int]]:
    """``[(m, id, kind)]`` of the actors present at least once, and each one's first present frame index."""
    slots, first = [], {}
    for m, actor_id in enumerate(ids):
        rows = [t for t, row in enumerate(v["present"]) if row[m]]
        if not rows:
            warnings.warn(
                f"{name}: actor {actor_id} is never present: RiskBench has no record of it, not exported",
                stacklevel=2,
            )
            continue
        category = _CATEGORY_NAMES[v["category"][rows[0]][m]]
        kind = category if category in ("pedestrian", "obstacle") else "vehicle"
        if kind == "obstacle":
            _check_static(v, m, rows, f"{name}: obstacle {actor_id}")
        slots.append((m, actor_id, kind))
        first[m] = rows[0]
    return slots, first


def _check_static(v: dict, m: int, rows: list[int], where: str) -> None:
    def spread(values) -> float:
        return max(values) - min(values)

    varies = max(spread([v[name][t][m] for t in rows]) for name in ("heading", "length", "width"))
    varies = max(varies, *(spread([v["xy"][t][m][i] for t in rows]) for i in (0, 1)))
    moving = max(abs(c) for t in rows for c in v["velocity"][t][m])
    if varies > _STATIC_TOLERANCE or moving > _STATIC_TOLERANCE:
        warnings.warn(
            f"{where} moves, but RiskBench obstacles are static: exported at its first pose, "
            "with zero velocity",
            stacklevel=2,
        )


def export_clip(td: TensorDictBase, annotation: ClipAnnotation, out: str | os.PathLike) -> Path:
    """Write one clip as ``out/{type}/{basic}/variant_scenario/{variant}/`` (atomically) and return that
    folder.

    Files: ``ego_data/%08d.json`` and ``actors_data/%08d.json`` per clip frame (the clip's frame numbers),
    ``actor_attribute.json`` (the clip's ids; the ego gets :func:`ego_id_for`), ``bbox.json``,
    ``collision_frame.json`` (collision: the event's frame, the risk actor) and ``obstacle_info.json``
    (obstacle). What a clip does not record is neutral: actors' acceleration and angular velocity 0,
    ``control`` idle, type ids ``vehicle.riskworld.{category}``, ``walker.pedestrian.riskworld``,
    ``static.prop.riskworld``. ``bbox.json`` lists per frame the actors a camera lists: the detected
    ones when the clip has the perception keys, else those with a visible box, else (no box in the whole
    clip: ``--no-render``) every present actor; each box is the clip's where ``box_visible``, else
    ``[0, 0, 0, 0]``.

    What :func:`~torchrl_riskworld.data.riskbench.load_riskbench_scenario` gives back, slots matched by id
    (it orders them vehicles, pedestrians, obstacles, each by id):

    * equal (float32, up to rounding): frame, every ego key, actor id, present, xy, velocity, length,
      width; heading modulo 2π; category where present for car, truck (the loader's length rule,
      truck over 6.5 m, is the generator's), motorcycle and bicycle (the ``base_type`` written),
      pedestrian and obstacle;
    * mapped: ``box_visible`` = the actors ``bbox.json`` lists, ``box`` = the clip's where both flags
      are set, else 0; where absent, category is the actor's (a clip holds 0);
    * lost: the perception keys (``detected`` comes back as ``box_visible``, observed xy and velocity
      are gone), RGB frames, actors never present, an obstacle's motion, and the annotation's
      ``road_family``, ``split`` (RiskBench's by-map rule applies), ``seed``, ``source``, ``extra``.
      Name, type, risk ids, event interval, behaviour window, critical frame, fps and ``layout_id`` (a
      generated layout id holds no ``_``) round-trip.

    Args:
        td: the clip (``keys.CLIP_*``), valid (``validate_clip``).
        annotation: its annotation; ``name`` is the scenario key ``<basic>_<variant>``.
        out: the export's root.

    Raises:
        FileExistsError: the scenario folder exists.
        UnsafePathError: the name is no safe folder name (:func:`scenario_folder_names`), or a folder on
            the way is a symbolic link.
        ValueError: the name is not a scenario key, or a frame number is negative.

    Shapes:
        td: batch size [T], actor keys [T, M, ...].
    """
    basic, variant = scenario_folder_names(annotation, f"clip {annotation.name!r:.200}")
    folder = (annotation.scenario_type, basic, "variant_scenario")
    target = output_path(out, *folder, variant)
    if target.exists():
        raise FileExistsError(f"{target} already exists")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = output_path(out, *folder, f".{variant}.tmp-{os.getpid()}")  # hidden: the loader skips it
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        _write_scenario(tmp, td, annotation)
        os.replace(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def _write_scenario(directory: Path, td: TensorDictBase, annotation: ClipAnnotation) -> None:
    v = _values(td)
    if v["frame"][0] < 0:
        raise ValueError(f"{annotation.name}: negative frame numbers cannot name RiskBench's %08d.json files")
    ids = td.get(keys.CLIP_ACTOR_ID)[0].tolist()
    slots, first = _slots(v, ids, annotation.name)
    ego_id = ego_id_for(ids)
    for t, frame in enumerate(v["frame"]):
        ego, actors = _frame_files(v, t, slots, ego_id)
        write_json_atomic(directory / "ego_data" / f"{frame:08d}.json", ego)
        write_json_atomic(directory / "actors_data" / f"{frame:08d}.json", actors)
    write_json_atomic(
        directory / "actor_attribute.json", _actor_attribute(v, slots, first, ego_id, annotation)
    )
    write_json_atomic(directory / "bbox.json", _bbox(td, v, slots))
    if annotation.scenario_type == "collision":
        write_json_atomic(directory / "collision_frame.json", _collision_frame(v, slots, first, annotation))
    if annotation.scenario_type == "obstacle":
        write_json_atomic(directory / "obstacle_info.json", _obstacle_info(v, slots, first))


# --- a whole dataset -------------------------------------------------------------------------------


@dataclass
class RiskBenchExport:
    """What :func:`export_riskbench` wrote: the scenario folders, and their count per scenario type."""

    written: list[Path] = field(default_factory=list)
    per_type: Counter = field(default_factory=Counter)


def _read_metadata(data: Path) -> dict[tuple[str, str], dict]:
    tables = {}
    for kind in METADATA_DIRS:
        for scenario_type in WINDOWED_TYPES if kind == "behavior" else keys.SCENARIO_TYPES:
            path = data / kind / f"{scenario_type}.json"
            if not path.is_file():
                raise ExportError(f"{path}: missing (write the metadata: rerun data.generate --out {data})")
            tables[kind, scenario_type] = read_json(path, error=ExportError)
    return tables


def _metadata_subset(
    data: Path, tables: dict, annotations: list[ClipAnnotation]
) -> dict[tuple[str, str], dict]:
    """The generator's metadata entries of the exported clips, per (folder, type); every file is written."""
    subset: dict[tuple[str, str], dict] = {name: {} for name in tables}
    for annotation in annotations:
        t, name = annotation.scenario_type, annotation.name
        for kind in ("GT_risk", "GT_critical_point"):
            if name not in tables[kind, t]:
                raise ExportError(
                    f"{data / kind / f'{t}.json'}: no entry for clip {name!r} "
                    f"(rerun data.generate --out {data} to rewrite the metadata)"
                )
            subset[kind, t][name] = tables[kind, t][name]
        if t in WINDOWED_TYPES:
            basic, variant = split_scenario_key(name)
            window = tables["behavior", t].get(basic, {}).get(variant)
            if window is None:
                raise ExportError(f"{data / 'behavior' / f'{t}.json'}: no entry for clip {name!r}")
            subset["behavior", t].setdefault(basic, {})[variant] = window
    return subset


def _find(data: Path, splits: list[str] | None) -> list[tuple[Path, ClipAnnotation]]:
    if not data.is_dir():
        raise ExportError(f"{data}: no such directory")
    if not (data / CLIPS_DIR).is_dir():
        raise ExportError(f"{data}: not a generated dataset (no {CLIPS_DIR}/ folder)")
    try:
        found = [item for split in (splits or [None]) for item in find_clips(data, split)]
    except (ValueError, FileNotFoundError) as err:
        raise ExportError(str(err)) from err
    unique = {path: annotation for path, annotation in found}  # a clip once, even if listed by two splits
    for path, annotation in unique.items():
        try:
            scenario_folder_names(annotation, path / ANNOTATION_FILE)
        except UnsafePathError:
            raise
        except ValueError as err:
            raise ExportError(f"{path / ANNOTATION_FILE}: clip {annotation.name!r}: {err}") from err
    return sorted(unique.items())


def _prepare_out(out: Path, data: Path, force: bool) -> None:
    # `out` must not overlap the dataset (resolved, each owned entry too); with `force`, only the export's own
    # entries go, and a symbolic link among them is refused rather than followed.
    refuse_overlap(out, data, OWNED)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} exists and is not a directory")
    if out.is_dir() and any(not is_lock_file(entry) for entry in out.iterdir()):  # its own lock aside
        if not force:
            raise ExportError(f"--out {out} is not empty (pass --force to replace a previous export there)")
        remove_owned(out, OWNED)
    out.mkdir(parents=True, exist_ok=True)


def _progress(items: list, enabled: bool):
    if enabled:
        try:
            from tqdm.auto import tqdm
        except ImportError:  # no bar without tqdm
            return items
        return tqdm(items, desc="export", unit="clip")
    return items


#: What the export's manifest keeps of a look-alike clip's annotation (``manifest["lookalike"][name]``), in
#: the clip's frame numbers and actor ids as exported: its decision span is
#: [decision_frame, min(cue_end_frame, reaction[0] - 1)] (docs/metrics.md, "The decision span"); ``pair``
#: names its twin in a paired set (the same scene's other branch, identical up to t_d).
LOOKALIKE_KEYS = ("family", "branch", "decision_frame", "cue_end_frame", "decision_actor", "reaction", "pair")


@one_writer("out")
def export_riskbench(
    data: str | os.PathLike,
    out: str | os.PathLike,
    *,
    splits: list[str] | None = None,
    force: bool = False,
    progress: bool = True,
) -> RiskBenchExport:
    """Export the clips of ``data`` (all, or those of ``splits``) to ``out`` in RiskBench's layout.

    Every input is checked before anything is written; the metadata comes last, so an interrupted
    export has none. ``out/riskworld_export.json`` records the source and each scenario's split
    (RiskBench splits by map name, which a generated layout id is not), and for look-alike clips their
    decision (``"lookalike"``: :data:`LOOKALIKE_KEYS` of each, absent when the export holds none).

    Raises:
        ExportError: ``data`` is no dataset, has no clip of a split, lacks a metadata file or
            entry, or a metadata file is unreadable; ``out`` is not empty without ``force``.
        UnsafePathError: a clip's name is no safe folder name (the message names its annotation file);
            ``out`` overlaps ``data`` once resolved; an entry of ``out`` the export writes or replaces is a
            symbolic link (``docs/data.md``, "Where commands write").
        CorruptClipError: a clip is unreadable (the message names its file).
    """
    data, out = Path(data), Path(out)
    found = _find(data, splits)
    subset = _metadata_subset(data, _read_metadata(data), [annotation for _, annotation in found])
    _prepare_out(out, data, force)
    summary = RiskBenchExport()
    for directory, _ in _progress(found, progress):
        td, annotation = load_clip(directory)
        summary.written.append(export_clip(td, annotation, out))
        summary.per_type[annotation.scenario_type] += 1
    for (kind, scenario_type), table in subset.items():
        write_json_atomic(output_path(out, kind, f"{scenario_type}.json"), table)
    manifest = {
        "source": str(data.resolve()),
        "splits": splits,
        "scenarios": len(found),
        "split_of": {annotation.name: annotation.split for _, annotation in found},
    }
    decisions = {
        annotation.name: {key: annotation.extra[key] for key in LOOKALIKE_KEYS if key in annotation.extra}
        for _, annotation in found
        if "decision_frame" in annotation.extra
    }
    if decisions:
        manifest["lookalike"] = decisions
    write_json_atomic(output_path(out, MANIFEST_FILE), manifest)
    return summary


def run_export(args: ExportArgs) -> int:
    """:func:`export_riskbench` as ``args`` say, with a summary line; returns the exit status.

    0: written; 2: the export is refused (:class:`ExportError`: not a dataset, OUT not empty, ...;
    :class:`~torchrl_riskworld.data.output_paths.UnsafePathError`: an unsafe name, a link, an overlap);
    1: it failed on the way (a corrupt clip, an OS error); each error is one line on stderr.
    """
    try:
        summary = export_riskbench(
            args.data, args.out, splits=args.split, force=args.force, progress=args.progress
        )
    except (ExportError, UnsafePathError, LockHeld) as err:  # LockHeld: another run writes into OUT
        print(f"{_PROG}: error: {err}", file=sys.stderr)
        return 2
    except (CorruptClipError, OSError) as err:
        print(f"{_PROG}: export failed: {err}", file=sys.stderr)
        return 1
    counts = ", ".join(f"{summary.per_type[t]} {t}" for t in keys.SCENARIO_TYPES if summary.per_type[t])
    print(f"{args.out}: {len(summary.written)} scenario(s) written ({counts})")
    return 0


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``ExportArgs`` parsed and run; returns the exit status (:func:`run_export`)."""
    return run_export(parse_args(argv))


if __name__ == "__main__":
    sys.exit(run_main(main))
