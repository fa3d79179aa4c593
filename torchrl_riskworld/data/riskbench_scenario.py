"""One RiskBench scenario folder → a clip in the library's format (:func:`load_riskbench_scenario`).

Reads the paired ego/actor frames, the actors' tracks, the obstacles, the front-camera boxes and the
scenario's metadata entries, converting CARLA's frame to the library's (``riskbench_layout``). Which field
becomes which clip key: ``docs/riskbench.md``, "Field mapping" and "Choices".
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, CorruptClipError, validate_clip
from torchrl_riskworld.data.riskbench_layout import (
    _CATEGORY,
    _FRAME_FILE,
    _KNOWN_TYPES,
    _LIST_KEYS,
    FPS,
    ID_MODULO,
    TRUCK_MIN_LENGTH,
    WINDOWED_TYPES,
    RiskBenchMetadata,
    _cord_size,
    _expect_dict,
    _extent_size,
    _integer,
    _number,
    _read_json,
    _wrap,
    _xyz,
    _yaw,
    carla_to_world_xy,
    carla_yaw_rate,
    carla_yaw_to_heading,
    map_of,
    riskbench_split,
    scenario_key,
    split_scenario_key,
)

# --- one scenario ------------------------------------------------------------------------------


@dataclass
class _Track:
    """One dynamic actor's per-frame values (None where it has no record)."""

    kind: str
    xy: list = field(default_factory=list)
    heading: list = field(default_factory=list)
    velocity: list = field(default_factory=list)
    size: list = field(default_factory=list)


def _frame_files(directory: Path) -> dict[int, Path]:
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such directory (required by the RiskBench layout)")
    frames: dict[int, Path] = {}
    for path in directory.iterdir():
        match = _FRAME_FILE.match(path.name)
        if match:  # anything else (.DS_Store, editor backups) is not a frame
            frame = int(match.group(1))
            if frame in frames:
                raise CorruptClipError(f"{directory}: frame {frame} appears twice ({frames[frame].name}, {path.name})")
            frames[frame] = path
    return frames


def _scenario_names(scenario_dir: Path, key: str | None) -> tuple[str, str, str]:
    if key is None:
        if scenario_dir.parent.name != "variant_scenario":
            raise ValueError(
                f"{scenario_dir} is not a '{{type}}/{{basic}}/variant_scenario/{{variant}}' folder: "
                "pass scenario_key='<basic>_<variant>'"
            )
        basic, variant = scenario_dir.parent.parent.name, scenario_dir.name
        return basic, variant, scenario_key(basic, variant)
    basic, variant = split_scenario_key(key)
    return basic, variant, key


def _pedestrian_heading(record: dict, velocity: tuple[float, float], where: str) -> float | None:
    # Walkers have no rotation in actors_data: their walking direction, else their velocity.
    control = record.get("control")
    if isinstance(control, dict) and isinstance(control.get("direction"), dict):
        dx, dy, _ = _xyz(control, "direction", where)
        if math.hypot(dx, dy) > 1e-6:
            return _wrap(math.atan2(-dy, dx))
    if math.hypot(*velocity) > 1e-3:
        return math.atan2(velocity[1], velocity[0])  # velocity already in the library's frame
    if isinstance(record.get("rotation"), dict):
        return carla_yaw_to_heading(_yaw(record, where))
    return None


def _fill_missing(values: list[float | None]) -> list[float]:
    """Forward-fill, then backward-fill, None entries (0.0 when none is known)."""
    known = [v for v in values if v is not None]
    last = known[0] if known else 0.0
    out = []
    for value in values:
        last = value if value is not None else last
        out.append(last)
    return out


def vehicle_category(attribute: dict | None, longest: float) -> str:
    """A vehicle's category: its blueprint's ``base_type`` when it is a two-wheeler, else "truck" when its
    longest footprint exceeds :data:`TRUCK_MIN_LENGTH` [m], else "car".

    Examples:
        >>> vehicle_category({"attributes": {"base_type": "motorcycle"}}, 2.2), vehicle_category(None, 10.3)
        ('motorcycle', 'truck')
    """
    base_type = ((attribute or {}).get("attributes") or {}).get("base_type", "")
    if base_type in ("motorcycle", "bicycle"):
        return base_type
    return "truck" if longest > TRUCK_MIN_LENGTH else "car"


def _collect_attributes(attributes: dict, path: Path) -> dict[str, dict]:
    groups = {}
    for kind in ("vehicle", "pedestrian", "obstacle", "traffic_light"):
        group = attributes.get(kind, {})
        groups[kind] = _expect_dict(group, str(path), f"'{kind}'")
    return groups


def load_riskbench_scenario(
    scenario_dir: str | os.PathLike,
    scenario_type: str,
    metadata: RiskBenchMetadata | str | os.PathLike,
    *,
    scenario_key: str | None = None,
) -> tuple[TensorDict, ClipAnnotation]:
    """Read one RiskBench scenario into the library's clip format (it passes ``validate_clip``).

    Frames are those with both an ``ego_data`` and an ``actors_data`` file (consecutive). Actors are the
    vehicles (the ego excluded), pedestrians and obstacles, one slot each, ordered by kind then id; traffic
    lights are left out. Positions, headings and rates are converted from CARLA's left-handed frame; boxes
    are matched to actors by id, else by id modulo 65536. The annotation comes from the metadata files.
    Every field, and the choices made: ``docs/riskbench.md``, "Field mapping" and "Choices".

    Args:
        scenario_dir: ``{root}/{type}/{basic}/variant_scenario/{variant}``.
        scenario_type: one of ``keys.SCENARIO_TYPES``.
        metadata: a :class:`~torchrl_riskworld.data.riskbench_layout.RiskBenchMetadata` or the metadata folder.
        scenario_key: ``<basic>_<variant>``; inferred from ``scenario_dir`` when it is in the layout.

    Returns:
        The clip (batch size [T], keys ``keys.CLIP_*``, actor keys [T, M, ...]; no ``rgb``) and its
        :class:`~torchrl_riskworld.data.clip_format.ClipAnnotation`.

    Raises:
        FileNotFoundError: a required file or folder is missing (the message names it).
        CorruptClipError: unparsable JSON or inconsistent records (named), a GT risk actor that is
            not among the scenario's actors, a scenario missing from the metadata
            (:class:`~torchrl_riskworld.data.riskbench_layout.MissingMetadataError`).
    """
    scenario_dir = Path(scenario_dir)
    if scenario_type not in keys.SCENARIO_TYPES:
        raise ValueError(f"scenario_type must be one of {keys.SCENARIO_TYPES}, got {scenario_type!r}")
    if not scenario_dir.is_dir():
        raise FileNotFoundError(f"{scenario_dir}: no such scenario directory")
    basic, variant, key = _scenario_names(scenario_dir, scenario_key)
    meta = metadata if isinstance(metadata, RiskBenchMetadata) else RiskBenchMetadata(metadata)
    where_scenario = f"{scenario_dir} (scenario {key!r})"

    # Metadata first: a scenario without an entry fails before any of its files is read.
    gt_risk = meta.risk_ids(scenario_type, key)
    critical = meta.critical_frame(scenario_type, key)
    window = meta.behavior_window(scenario_type, basic, variant) if scenario_type in WINDOWED_TYPES else None

    attr_path = scenario_dir / "actor_attribute.json"
    attributes = _expect_dict(_read_json(attr_path), str(attr_path), "the file")
    groups = _collect_attributes(attributes, attr_path)
    if "ego_id" not in attributes:
        raise CorruptClipError(f"{attr_path}: no 'ego_id'")
    ego_id = _integer(attributes["ego_id"], str(attr_path), "ego_id")
    frames, ego_files, actor_files, unpaired = _paired_frames(scenario_dir, where_scenario)

    ego = _read_ego(frames, ego_files, groups["vehicle"].get(str(ego_id)), attr_path)
    tracks, obstacle_frames = _read_tracks(frames, actor_files, ego_id, groups, attr_path)
    obstacles = _read_obstacles(scenario_dir, scenario_type, groups, attr_path, tracks, obstacle_frames, where_scenario)
    slot_ids = _slot_ids(tracks, obstacles)
    actors = _actor_arrays(slot_ids, len(frames), tracks, obstacles, obstacle_frames, groups)
    box, box_visible, unmatched = _read_boxes(scenario_dir / "bbox.json", frames, slot_ids)
    risk_actor_ids = _match_risk_ids(gt_risk, slot_ids, meta.path("GT_risk", scenario_type), where_scenario)

    extra: dict = {
        "basic": basic,
        "variant": variant,
        "source_dir": str(scenario_dir),
        "ego_id": ego_id,
        "interactor_id": attributes.get("interactor_id") if isinstance(attributes.get("interactor_id"), int | str) else None,
        "gt_risk_ids": gt_risk,
        "unmatched_box_ids": sorted(unmatched),
        "unpaired_frames": unpaired,
        "has_rgb": (scenario_dir / "rgb" / "front").is_dir(),
    }
    annotation = _annotation(
        scenario_dir, scenario_type, key, basic, risk_actor_ids, window, critical, extra, where_scenario
    )
    td = _clip_tensordict(frames, ego, slot_ids, actors, box, box_visible)
    validate_clip(td, annotation, where=where_scenario)
    return td, annotation


def _slot_ids(tracks: dict, obstacles: dict) -> list[int]:
    # One actor slot each, ordered vehicles, pedestrians, obstacles, each by id.
    return (
        sorted(i for i, tr in tracks.items() if tr.kind == "vehicle")
        + sorted(i for i, tr in tracks.items() if tr.kind == "pedestrian")
        + sorted(obstacles)
    )


def _annotation(
    scenario_dir: Path,
    scenario_type: str,
    key: str,
    basic: str,
    risk_actor_ids: list[int],
    window: list[int] | None,
    critical: int | None,
    extra: dict,
    where: str,
) -> ClipAnnotation:
    # The clip's annotation: the behaviour window is the event interval, except for a collision: [c, c]
    # with c the impact frame of collision_frame.json (whose actor and type go into `extra`).
    event_interval = window
    if scenario_type == "collision":
        impact, extra["collision_actor_id"], extra["collision_actor_type"] = _read_collision(scenario_dir)
        event_interval = [impact, impact]
    map_name = map_of(basic)
    try:
        return ClipAnnotation(
            name=key,
            scenario_type=scenario_type,
            risk_actor_ids=risk_actor_ids,
            event_interval=event_interval,
            behavior_window=window,
            critical_frame=critical,
            road_family="carla",
            layout_id=map_name,
            split=riskbench_split(map_name),
            fps=FPS,
            source="riskbench",
            extra=extra,
        )
    except ValueError as err:
        raise CorruptClipError(f"{where}: inconsistent annotation ({err})") from err


def _clip_tensordict(
    frames: list[int], ego: dict, slot_ids: list[int], actors: dict, box: np.ndarray, box_visible: np.ndarray
) -> TensorDict:
    # The clip's tensors, batch size [T]: frame numbers, ego track, actor ids [T, M] and arrays, boxes.
    T, M = len(frames), len(slot_ids)
    td = TensorDict(batch_size=[T])
    td.set(keys.CLIP_FRAME, torch.tensor(frames, dtype=torch.int64))
    for key_name, values in ego.items():
        td.set(key_name, torch.tensor(values, dtype=torch.float32))
    td.set(keys.CLIP_ACTOR_ID, torch.tensor(slot_ids, dtype=torch.int64).reshape(1, M).expand(T, M).clone())
    for key_name, values in actors.items():
        td.set(key_name, torch.from_numpy(values))
    td.set(keys.CLIP_ACTOR_BOX, torch.from_numpy(box))
    td.set(keys.CLIP_ACTOR_BOX_VISIBLE, torch.from_numpy(box_visible))
    return td


def _paired_frames(scenario_dir: Path, where: str) -> tuple[list[int], dict, dict, list[int]]:
    # The frames with both an ego_data/ and an actors_data/ file (consecutive), their files, and the unpaired ones.
    ego_files = _frame_files(scenario_dir / "ego_data")
    actor_files = _frame_files(scenario_dir / "actors_data")
    frames = sorted(ego_files.keys() & actor_files.keys())
    unpaired = sorted(ego_files.keys() ^ actor_files.keys())
    if not frames:
        raise CorruptClipError(f"{where}: no frame has both an ego_data/ and an actors_data/ file")
    gaps = sorted(set(range(frames[0], frames[-1] + 1)) - set(frames))
    if gaps:
        raise CorruptClipError(f"{where}: frames {frames[0]}..{frames[-1]} are not consecutive (missing {gaps[:10]})")
    return frames, ego_files, actor_files, unpaired


def _read_ego(frames: list[int], ego_files: dict[int, Path], ego_attr: dict | None, attr_path: Path) -> dict:
    """The ego track, ``{keys.CLIP_EGO_*: [T] or [T, 2] list}``, from ``ego_data/`` (world frame)."""
    out: dict = {key: [] for key in (keys.CLIP_EGO_XY, keys.CLIP_EGO_HEADING, keys.CLIP_EGO_SPEED,
                                     keys.CLIP_EGO_ACCELERATION, keys.CLIP_EGO_YAW_RATE, keys.CLIP_EGO_LENGTH,
                                     keys.CLIP_EGO_WIDTH)}  # fmt: skip
    for frame in frames:
        path = ego_files[frame]
        record = _expect_dict(_read_json(path), str(path), "the ego record")
        x, y, _ = _xyz(record, "location", str(path))
        heading = carla_yaw_to_heading(_yaw(record, str(path)))
        vx, vy, _ = _xyz(record, "velocity", str(path))
        ax, ay, _ = _xyz(record, "acceleration", str(path))
        _, _, wz = _xyz(record, "angular_velocity", str(path))
        speed = _number(record["speed"], str(path), "speed") if "speed" in record else math.hypot(vx, vy)
        size = _cord_size(record, (x, y, 0.0), str(path)) or _extent_size(ego_attr, str(attr_path))
        if size is None:
            raise CorruptClipError(f"{path}: no usable ego size (cord_bounding_box nor actor_attribute extent)")
        ax, ay = carla_to_world_xy(ax, ay)
        out[keys.CLIP_EGO_XY].append(carla_to_world_xy(x, y))
        out[keys.CLIP_EGO_HEADING].append(heading)
        out[keys.CLIP_EGO_SPEED].append(speed)
        out[keys.CLIP_EGO_ACCELERATION].append(ax * math.cos(heading) + ay * math.sin(heading))
        out[keys.CLIP_EGO_YAW_RATE].append(carla_yaw_rate(wz))
        out[keys.CLIP_EGO_LENGTH].append(size[0])
        out[keys.CLIP_EGO_WIDTH].append(size[1])
    return out


def _read_tracks(frames: list[int], actor_files: dict[int, Path], ego_id: int, groups: dict,
                 attr_path: Path) -> tuple[dict[int, _Track], dict[int, list[int]]]:  # fmt: skip
    """Vehicles' and pedestrians' tracks (the ego and traffic lights left out), in one pass over ``actors_data/``,
    and the frame indices at which each obstacle is listed."""
    T = len(frames)
    tracks: dict[int, _Track] = {}
    obstacle_frames: dict[int, list[int]] = {}  # obstacle id -> frame indices whose actors_data lists it
    for t, frame in enumerate(frames):
        path = actor_files[frame]
        records = _expect_dict(_read_json(path), str(path), "the file")
        for id_str, record in records.items():
            if id_str in _LIST_KEYS:
                continue
            actor_id = _integer(id_str, str(path), "actor id key")
            where = f"{path} [actor {id_str}]"
            record = _expect_dict(record, where, "the record")
            kind = record.get("type")
            if kind not in _KNOWN_TYPES:
                raise CorruptClipError(f"{where}: unknown actor type {kind!r} (expected one of {_KNOWN_TYPES})")
            if kind == "obstacle":
                obstacle_frames.setdefault(actor_id, []).append(t)
                continue
            if kind == "traffic_light" or actor_id == ego_id:
                continue
            track = tracks.get(actor_id)
            if track is None:
                track = tracks[actor_id] = _Track(kind, [None] * T, [None] * T, [None] * T, [None] * T)
            elif track.kind != kind:
                raise CorruptClipError(f"{where}: type {kind!r}, but {track.kind!r} in another frame")
            x, y, _ = _xyz(record, "location", where)
            velocity = carla_to_world_xy(*_xyz(record, "velocity", where)[:2])
            if kind == "vehicle":
                heading = carla_yaw_to_heading(_yaw(record, where))
            else:
                heading = _pedestrian_heading(record, velocity, where)
            size = _cord_size(record, (x, y, 0.0), where) or _extent_size(groups[kind].get(id_str), str(attr_path))
            if size is None:
                raise CorruptClipError(
                    f"{where}: no usable size (cord_bounding_box nor bounding_box.extent in {attr_path.name})"
                )
            track.xy[t] = carla_to_world_xy(x, y)
            track.heading[t] = heading
            track.velocity[t] = velocity
            track.size[t] = size
    return tracks, obstacle_frames


def _read_obstacles(scenario_dir: Path, scenario_type: str, groups: dict, attr_path: Path, tracks: dict,
                    obstacle_frames: dict, where_scenario: str) -> dict:  # fmt: skip
    """``{obstacle id: ((x, y), heading, (length, width))}`` from ``obstacle_info.json``, else ``actor_attribute.json``."""
    info_path = scenario_dir / "obstacle_info.json"
    if scenario_type == "obstacle" or info_path.exists():
        obstacle_info = _expect_dict(_read_json(info_path), str(info_path), "the file")
    else:
        obstacle_info = {}
    obstacles: dict[int, tuple[tuple[float, float], float, tuple[float, float]]] = {}
    obstacle_keys = {_integer(k, str(info_path), "obstacle id") for k in obstacle_info}
    obstacle_keys |= {_integer(k, str(attr_path), "obstacle id") for k in groups["obstacle"]}
    for actor_id in sorted(obstacle_keys | obstacle_frames.keys()):
        if actor_id in tracks:
            raise CorruptClipError(f"{where_scenario}: actor {actor_id} is both an obstacle and a {tracks[actor_id].kind}")
        info, attr = obstacle_info.get(str(actor_id)), groups["obstacle"].get(str(actor_id))
        source, source_path = (info, info_path) if isinstance(info, dict) else (attr, attr_path)
        if not isinstance(source, dict):
            raise CorruptClipError(
                f"{where_scenario}: obstacle {actor_id} has no location in obstacle_info.json nor actor_attribute.json"
            )
        where = f"{source_path} [obstacle {actor_id}]"
        x, y, _ = _xyz(source, "location", where)
        heading = carla_yaw_to_heading(_yaw(source, where))
        size = _extent_size(attr, f"{attr_path} [obstacle {actor_id}]")
        if size is None:
            raise CorruptClipError(f"{attr_path}: obstacle {actor_id} has no bounding_box.extent")
        obstacles[actor_id] = (carla_to_world_xy(x, y), heading, size)
    return obstacles


def _actor_arrays(slot_ids: list[int], T: int, tracks: dict, obstacles: dict, obstacle_frames: dict,
                  groups: dict) -> dict:  # fmt: skip
    """The actor keys of the clip, ``{keys.CLIP_ACTOR_*: numpy [T, M, ...]}``, zeros where an actor is absent."""
    M = len(slot_ids)
    present = np.zeros((T, M), dtype=bool)
    xy = np.zeros((T, M, 2), dtype=np.float32)
    heading = np.zeros((T, M), dtype=np.float32)
    velocity = np.zeros((T, M, 2), dtype=np.float32)
    length = np.zeros((T, M), dtype=np.float32)
    width = np.zeros((T, M), dtype=np.float32)
    category = np.zeros((T, M), dtype=np.int64)
    for m, actor_id in enumerate(slot_ids):
        if actor_id in obstacles:
            (ox, oy), oh, (ol, ow) = obstacles[actor_id]
            rows = obstacle_frames.get(actor_id, slice(None))
            present[rows, m] = True
            xy[rows, m] = (ox, oy)
            heading[rows, m] = oh
            length[rows, m], width[rows, m] = ol, ow
            category[:, m] = _CATEGORY["obstacle"]
            continue
        track = tracks[actor_id]
        headings = _fill_missing(track.heading)
        for t in range(T):
            if track.xy[t] is None:
                continue
            present[t, m] = True
            xy[t, m] = track.xy[t]
            heading[t, m] = headings[t]
            velocity[t, m] = track.velocity[t]
            length[t, m], width[t, m] = track.size[t]
        if track.kind == "pedestrian":
            category[:, m] = _CATEGORY["pedestrian"]
        else:
            longest = max(size[0] for size in track.size if size is not None)
            category[:, m] = _CATEGORY[vehicle_category(groups["vehicle"].get(str(actor_id)), longest)]
    return {
        keys.CLIP_ACTOR_PRESENT: present, keys.CLIP_ACTOR_XY: xy, keys.CLIP_ACTOR_HEADING: heading,
        keys.CLIP_ACTOR_VELOCITY: velocity, keys.CLIP_ACTOR_LENGTH: length, keys.CLIP_ACTOR_WIDTH: width,
        keys.CLIP_ACTOR_CATEGORY: category,
    }  # fmt: skip


def _slots_by_modulo(slot_ids: list[int]) -> dict[int, list[int]]:
    # id % 65536 -> the slots of the actors with that 16-bit id (RiskBench compares ids modulo 65536)
    by_modulo: dict[int, list[int]] = {}
    for m, actor_id in enumerate(slot_ids):
        by_modulo.setdefault(actor_id % ID_MODULO, []).append(m)
    return by_modulo


def _read_boxes(bbox_path: Path, frames: list[int], slot_ids: list[int]) -> tuple[np.ndarray, np.ndarray, set[int]]:
    """``bbox.json``'s boxes per frame and slot (matched by id, else by id modulo 65536), their
    visibility, and the box ids matching no slot. Shapes: [T, M, 4], [T, M]."""
    bbox_raw = _expect_dict(_read_json(bbox_path), str(bbox_path), "the file")
    bbox_by_frame = {_integer(k, str(bbox_path), "frame key"): v for k, v in bbox_raw.items()}
    exact = {actor_id: m for m, actor_id in enumerate(slot_ids)}
    by_modulo = _slots_by_modulo(slot_ids)
    T, M = len(frames), len(slot_ids)
    box = np.zeros((T, M, 4), dtype=np.float32)
    box_visible = np.zeros((T, M), dtype=bool)
    unmatched: set[int] = set()
    for t, frame in enumerate(frames):
        entry = bbox_by_frame.get(frame)
        if entry is None:
            continue  # no box at all in this frame
        where = f"{bbox_path} [frame {frame:08d}]"
        for id_str, values in _expect_dict(entry, where, "the frame's boxes").items():
            box_id = _integer(id_str, where, "box id")
            if not isinstance(values, list) or len(values) != 4:
                raise CorruptClipError(f"{where}: box of {id_str} must be [x1, y1, x2, y2], got {values!r}")
            x1, y1, x2, y2 = (_number(v, where, f"box of {id_str}") for v in values)
            if x2 < x1 or y2 < y1:
                raise CorruptClipError(f"{where}: box of {id_str} has x2 < x1 or y2 < y1: {values}")
            m = exact.get(box_id)
            if m is None:
                candidates = by_modulo.get(box_id % ID_MODULO, [])
                m = candidates[0] if len(candidates) == 1 else None
            if m is None:
                unmatched.add(box_id)
                continue
            box[t, m] = (x1, y1, x2, y2)
            box_visible[t, m] = True
    return box, box_visible, unmatched


def _match_risk_ids(gt_risk: list[int], slot_ids: list[int], gt_path: Path, where_scenario: str) -> list[int]:
    """``GT_risk``'s ids as the clip's actor ids: exact, else the one actor equal modulo 65536 (RiskBench's rule)."""
    exact, by_modulo = set(slot_ids), _slots_by_modulo(slot_ids)
    risk_actor_ids: list[int] = []
    for gt_id in gt_risk:
        if gt_id in exact:
            match = gt_id
        else:
            candidates = [slot_ids[m] for m in by_modulo.get(gt_id % ID_MODULO, [])]
            if len(candidates) > 1:
                raise CorruptClipError(
                    f"{where_scenario}: GT risk id {gt_id} ({gt_path}) matches several actors modulo "
                    f"{ID_MODULO}: {candidates}"
                )
            if not candidates:
                raise CorruptClipError(
                    f"{where_scenario}: GT risk actor {gt_id} ({gt_path}) is not among the scenario's actors "
                    f"(compared modulo {ID_MODULO})"
                )
            match = candidates[0]
        if match not in risk_actor_ids:
            risk_actor_ids.append(match)
    return risk_actor_ids


def _read_collision(scenario_dir: Path) -> tuple[int, object, object]:
    # collision_frame.json: (impact frame, the actor's id, its type)
    col_path = scenario_dir / "collision_frame.json"
    collision = _expect_dict(_read_json(col_path), str(col_path), "the file")
    if "frame" not in collision:
        raise CorruptClipError(f"{col_path}: no 'frame'")
    return _integer(collision["frame"], str(col_path), "frame"), collision.get("id"), collision.get("type")
