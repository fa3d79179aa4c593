"""A RiskBench scenario's tracks: paired frames, the ego's and the actors' tracks, obstacles, per-slot arrays.

Readers of ``ego_data/``, ``actors_data/``, ``obstacle_info.json`` and ``actor_attribute.json`` that
:func:`~.riskbench_scenario.load_riskbench_scenario` assembles into a clip, converting CARLA's frame to the
library's (``riskbench_layout``); the field mapping is ``docs/riskbench.md``'s.

Examples:
    >>> vehicle_category({"attributes": {"base_type": "bicycle"}}, 1.8)
    'bicycle'
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import CorruptClipError
from torchrl_riskworld.data.riskbench_layout import (
    _CATEGORY,
    _FRAME_FILE,
    _KNOWN_TYPES,
    _LIST_KEYS,
    TRUCK_MIN_LENGTH,
    _cord_size,
    _expect_dict,
    _extent_size,
    _inside_root,
    _integer,
    _number,
    _read_json,
    _wrap,
    _xyz,
    _yaw,
    carla_to_world_xy,
    carla_yaw_rate,
    carla_yaw_to_heading,
)


@dataclass
class _Track:
    """One dynamic actor's per-frame values (None where it has no record)."""

    kind: str
    xy: list = field(default_factory=list)
    heading: list = field(default_factory=list)
    velocity: list = field(default_factory=list)
    size: list = field(default_factory=list)


def _frame_files(directory: Path, root: Path) -> dict[int, Path]:
    # {frame: file} of the %08d.json files in `directory`, each inside `root` (no link out of the scenario
    # folder). A name of other digits ("١٦١.json": Unicode ones; 19 or more) is refused; any other name is no
    # frame (.DS_Store, editor backups).
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such directory (required by the RiskBench layout)")
    _inside_root(directory, root)
    frames: dict[int, Path] = {}
    for path in directory.iterdir():
        if path.suffix != ".json" or not path.stem.isdigit():  # isdigit: any script's digits
            continue
        match = _FRAME_FILE.fullmatch(path.name)
        if match is None:
            raise CorruptClipError(
                f"{path}: not a frame file name (ASCII digits 0-9, at most 18, then .json: 00000001.json)"
            )
        frame = int(match.group(1))
        if frame in frames:
            raise CorruptClipError(
                f"{directory}: frame {frame} appears twice ({frames[frame].name}, {path.name})"
            )
        frames[frame] = _inside_root(path, root)
    return frames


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


def _slot_ids(tracks: dict, obstacles: dict) -> list[int]:
    # One actor slot each, ordered vehicles, pedestrians, obstacles, each by id.
    return (
        sorted(i for i, tr in tracks.items() if tr.kind == "vehicle")
        + sorted(i for i, tr in tracks.items() if tr.kind == "pedestrian")
        + sorted(obstacles)
    )


def _paired_frames(scenario_dir: Path, where: str) -> tuple[list[int], dict, dict, list[int]]:
    # The frames with both an ego_data/ and an actors_data/ file (consecutive), their files, and the unpaired
    # ones. Built from the files present: memory grows with their number, not with the largest frame number.
    root = scenario_dir.resolve()
    ego_files = _frame_files(scenario_dir / "ego_data", root)
    actor_files = _frame_files(scenario_dir / "actors_data", root)
    frames = sorted(ego_files.keys() & actor_files.keys())
    unpaired = sorted(ego_files.keys() ^ actor_files.keys())
    if not frames:
        raise CorruptClipError(f"{where}: no frame has both an ego_data/ and an actors_data/ file")
    if frames[-1] - frames[0] + 1 != len(frames):
        gaps = [(a + 1, b - 1) for a, b in itertools.pairwise(frames) if b > a + 1]
        shown = ", ".join(str(a) if a == b else f"{a}..{b}" for a, b in gaps[:10])
        raise CorruptClipError(
            f"{where}: frames {frames[0]}..{frames[-1]} are not consecutive (missing {shown}"
            + (f" and {len(gaps) - 10} more gaps)" if len(gaps) > 10 else ")")
        )
    return frames, ego_files, actor_files, unpaired


def _read_ego(
    frames: list[int], ego_files: dict[int, Path], ego_attr: dict | None, attr_path: Path, root: Path
) -> dict:
    """The ego track, ``{keys.CLIP_EGO_*: [T] or [T, 2] list}``, from ``ego_data/`` (world frame); every file
    inside ``root``."""
    out: dict = {
        key: []
        for key in (
            keys.CLIP_EGO_XY,
            keys.CLIP_EGO_HEADING,
            keys.CLIP_EGO_SPEED,
            keys.CLIP_EGO_ACCELERATION,
            keys.CLIP_EGO_YAW_RATE,
            keys.CLIP_EGO_LENGTH,
            keys.CLIP_EGO_WIDTH,
        )
    }
    for frame in frames:
        path = ego_files[frame]
        record = _expect_dict(_read_json(path, root), str(path), "the ego record")
        x, y, _ = _xyz(record, "location", str(path))
        heading = carla_yaw_to_heading(_yaw(record, str(path)))
        vx, vy, _ = _xyz(record, "velocity", str(path))
        ax, ay, _ = _xyz(record, "acceleration", str(path))
        _, _, wz = _xyz(record, "angular_velocity", str(path))
        speed = _number(record["speed"], str(path), "speed") if "speed" in record else math.hypot(vx, vy)
        size = _cord_size(record, (x, y, 0.0), str(path)) or _extent_size(ego_attr, str(attr_path))
        if size is None:
            raise CorruptClipError(
                f"{path}: no usable ego size (cord_bounding_box nor actor_attribute extent)"
            )
        ax, ay = carla_to_world_xy(ax, ay)
        out[keys.CLIP_EGO_XY].append(carla_to_world_xy(x, y))
        out[keys.CLIP_EGO_HEADING].append(heading)
        out[keys.CLIP_EGO_SPEED].append(speed)
        out[keys.CLIP_EGO_ACCELERATION].append(ax * math.cos(heading) + ay * math.sin(heading))
        out[keys.CLIP_EGO_YAW_RATE].append(carla_yaw_rate(wz))
        out[keys.CLIP_EGO_LENGTH].append(size[0])
        out[keys.CLIP_EGO_WIDTH].append(size[1])
    return out


def _read_tracks(
    frames: list[int], actor_files: dict[int, Path], ego_id: int, groups: dict, attr_path: Path, root: Path
) -> tuple[dict[int, _Track], dict[int, list[int]]]:
    """Vehicles' and pedestrians' tracks (the ego and traffic lights left out), in one pass over
    ``actors_data/``,
    and the frame indices at which each obstacle is listed."""
    T = len(frames)
    tracks: dict[int, _Track] = {}
    obstacle_frames: dict[int, list[int]] = {}  # obstacle id -> frame indices whose actors_data lists it
    for t, frame in enumerate(frames):
        path = actor_files[frame]
        records = _expect_dict(_read_json(path, root), str(path), "the file")
        for id_str, record in records.items():
            if id_str in _LIST_KEYS:
                continue
            actor_id = _integer(id_str, str(path), "actor id key")
            where = f"{path} [actor {id_str}]"
            record = _expect_dict(record, where, "the record")
            kind = record.get("type")
            if kind not in _KNOWN_TYPES:
                raise CorruptClipError(
                    f"{where}: unknown actor type {kind!r} (expected one of {_KNOWN_TYPES})"
                )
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
            size = _cord_size(record, (x, y, 0.0), where) or _extent_size(
                groups[kind].get(id_str), str(attr_path)
            )
            if size is None:
                raise CorruptClipError(
                    f"{where}: no usable size (cord_bounding_box nor bounding_box.extent in {attr_path.name})"
                )
            track.xy[t] = carla_to_world_xy(x, y)
            track.heading[t] = heading
            track.velocity[t] = velocity
            track.size[t] = size
    return tracks, obstacle_frames


def _read_obstacles(
    scenario_dir: Path,
    scenario_type: str,
    groups: dict,
    attr_path: Path,
    tracks: dict,
    obstacle_frames: dict,
    where_scenario: str,
) -> dict:
    """``{obstacle id: ((x, y), heading, (length, width))}`` from ``obstacle_info.json``, else
    ``actor_attribute.json``."""
    info_path = scenario_dir / "obstacle_info.json"
    if scenario_type == "obstacle" or info_path.exists():
        obstacle_info = _expect_dict(_read_json(info_path, scenario_dir), str(info_path), "the file")
    else:
        obstacle_info = {}
    obstacles: dict[int, tuple[tuple[float, float], float, tuple[float, float]]] = {}
    obstacle_keys = {_integer(k, str(info_path), "obstacle id") for k in obstacle_info}
    obstacle_keys |= {_integer(k, str(attr_path), "obstacle id") for k in groups["obstacle"]}
    for actor_id in sorted(obstacle_keys | obstacle_frames.keys()):
        if actor_id in tracks:
            raise CorruptClipError(
                f"{where_scenario}: actor {actor_id} is both an obstacle and a {tracks[actor_id].kind}"
            )
        info, attr = obstacle_info.get(str(actor_id)), groups["obstacle"].get(str(actor_id))
        source, source_path = (info, info_path) if isinstance(info, dict) else (attr, attr_path)
        if not isinstance(source, dict):
            raise CorruptClipError(
                f"{where_scenario}: obstacle {actor_id} has no location in obstacle_info.json nor "
                "actor_attribute.json"
            )
        where = f"{source_path} [obstacle {actor_id}]"
        x, y, _ = _xyz(source, "location", where)
        heading = carla_yaw_to_heading(_yaw(source, where))
        size = _extent_size(attr, f"{attr_path} [obstacle {actor_id}]")
        if size is None:
            raise CorruptClipError(f"{attr_path}: obstacle {actor_id} has no bounding_box.extent")
        obstacles[actor_id] = (carla_to_world_xy(x, y), heading, size)
    return obstacles


def _actor_arrays(
    slot_ids: list[int], T: int, tracks: dict, obstacles: dict, obstacle_frames: dict, groups: dict
) -> dict:
    """The actor keys of the clip, ``{keys.CLIP_ACTOR_*: numpy [T, M, ...]}``, zeros where an actor is
    absent."""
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
        keys.CLIP_ACTOR_PRESENT: present,
        keys.CLIP_ACTOR_XY: xy,
        keys.CLIP_ACTOR_HEADING: heading,
        keys.CLIP_ACTOR_VELOCITY: velocity,
        keys.CLIP_ACTOR_LENGTH: length,
        keys.CLIP_ACTOR_WIDTH: width,
        keys.CLIP_ACTOR_CATEGORY: category,
    }
