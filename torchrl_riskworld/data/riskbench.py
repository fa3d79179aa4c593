"""Loader for the real RiskBench on-disk layout (CARLA 0.9.14, 20 FPS) into the library's clip format.

A RiskBench copy is a tree ``{root}/{type}/{basic}/variant_scenario/{variant}/`` (``type`` one of
``keys.SCENARIO_TYPES``) next to a metadata folder holding ``GT_risk/{type}.json``,
``GT_critical_point/{type}.json`` and ``behavior/{type}.json``. One scenario folder holds:

=============================  ==========================================================================
``actors_data/%08d.json``      every actor's state at one frame (required)
``ego_data/%08d.json``         the ego's state at one frame (required)
``bbox.json``                  ``{"%08d": {actor_id: [x1, y1, x2, y2]}}`` front-camera boxes [px] (required)
``actor_attribute.json``       static attributes per actor, ``ego_id``, ``interactor_id`` (required)
``collision_frame.json``       ``{frame, id, type}`` (required for collision scenarios)
``obstacle_info.json``         ``{id: {obstacle_type, location, rotation, ...}}`` (required for obstacle scenarios)
``rgb/front/%08d.jpg``         front-camera frames (optional; not decoded here, see ``extra["has_rgb"]``)
=============================  ==========================================================================

The scenario key of the metadata files is ``f"{basic}_{variant}"``, e.g.
``10_i-1_1_c_f_f_1_rl_ClearSunset_low_`` (the variant ``ClearSunset_low_`` keeps its trailing
underscore); the map (and the train/val/test unit) is the basic's first ``_``-separated field.

Coordinates: CARLA's world frame is left-handed (x forward, y right, z up; yaw in degrees,
clockwise seen from above; angular velocity in [deg/s]). The library's world frame is
right-handed with headings counter-clockwise from +x, so every position and velocity has its
y negated, every yaw becomes ``-radians(yaw)`` (wrapped to [-π, π)) and every yaw rate
``-radians(angular_velocity.z)``.

Examples:
    >>> riskbench_split("10"), riskbench_split("5"), riskbench_split("A1")
    ('test', 'val', 'train')
    >>> carla_to_world_xy(3.0, 4.0)
    (3.0, -4.0)
    >>> round(carla_yaw_to_heading(90.0), 4)  # CARLA yaw 90° points along +y_carla = -y here
    -1.5708
    >>> split_scenario_key("10_i-1_1_c_f_f_1_rl_ClearSunset_low_")
    ('10_i-1_1_c_f_f_1_rl', 'ClearSunset_low_')
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, CorruptClipError, save_clip, validate_clip

#: Maps whose scenarios form RiskBench's test split (Town10HD, A6, B3), matched as name prefixes.
TEST_MAPS = ("10", "A6", "B3")
#: Maps whose scenarios form the validation split (Town05), matched exactly.
VAL_MAPS = ("5",)
#: RiskBench compares actor ids modulo 2^16 (instance-segmentation ids are 16-bit).
ID_MODULO = 65536
#: A vehicle whose footprint is longer than this [m] is a "truck" (buses, vans over 6.5 m), else a "car".
TRUCK_MIN_LENGTH = 6.5
#: A record's ``cord_bounding_box`` is trusted only if its centre lies within this [m] of ``location``.
CORD_CENTRE_TOLERANCE = 2.0
#: Frames per second of every RiskBench recording.
FPS = 20
#: Types whose risk actor counts over a behaviour window (``behavior/{type}.json`` exists for them).
WINDOWED_TYPES = ("interactive", "obstacle")

_FRAME_FILE = re.compile(r"^(\d+)\.json$")
_LIST_KEYS = ("vehicles_ids", "pedestrian_ids", "traffic_light_ids", "obstacle_ids")
_DYNAMIC_TYPES = ("vehicle", "pedestrian")
_KNOWN_TYPES = ("vehicle", "pedestrian", "obstacle", "traffic_light")
_SPLITS = ("train", "val", "test")
_CATEGORY = {name: index for index, name in enumerate(keys.OBJECT_CATEGORIES)}


class MissingMetadataError(CorruptClipError):
    """A scenario has no entry in one of the metadata files; the message names the file and the key."""


# --- names, split, coordinates -------------------------------------------------------------------


def riskbench_split(map_name: str) -> str:
    """RiskBench's split of a map (DESIGN §5): test = ``10``, ``A6``, ``B3``; val = ``5``; train = the rest.

    Args:
        map_name: the map field of a scenario (``"10"``, ``"A6"``, ``"5"``, ...). A whole basic
            scenario name (``"10_i-1_1_c_f_f_1_rl"``) is accepted too: its first field is used.

    Returns:
        ``"train"``, ``"val"`` or ``"test"``.

    Examples:
        >>> [riskbench_split(m) for m in ("10", "A6", "B3", "5", "1", "A1", "B7", "10_i-1_1")]
        ['test', 'test', 'test', 'val', 'train', 'train', 'train', 'test']
    """
    name = str(map_name).split("_")[0]
    if not name:
        raise ValueError(f"empty map name {map_name!r}")
    if name.startswith(TEST_MAPS):
        return "test"
    if name in VAL_MAPS:
        return "val"
    return "train"


def scenario_key(basic: str, variant: str) -> str:
    """The metadata key of a scenario: ``f"{basic}_{variant}"``."""
    return f"{basic}_{variant}"


def split_scenario_key(key: str) -> tuple[str, str]:
    """``(basic, variant)`` of a scenario key: the variant is its last three ``_``-separated fields."""
    parts = key.split("_")
    if len(parts) < 4 or not parts[0]:
        raise ValueError(f"{key!r} is not a RiskBench scenario key '<basic>_<Weather>_<density>_'")
    return "_".join(parts[:-3]), "_".join(parts[-3:])


def map_of(basic: str) -> str:
    """The map of a basic scenario name: its first ``_``-separated field (``"10_i-1_1_..."`` → ``"10"``)."""
    return basic.split("_")[0]


def carla_to_world_xy(x: float, y: float) -> tuple[float, float]:
    """A CARLA (left-handed) x/y [m] or x/y velocity [m/s] in the library's right-handed frame."""
    return float(x), -float(y)


def carla_yaw_to_heading(yaw: float) -> float:
    """A CARLA yaw [deg, clockwise seen from above] as a heading [rad, counter-clockwise], in [-π, π)."""
    return _wrap(-math.radians(float(yaw)))


def carla_yaw_rate(angular_velocity_z: float) -> float:
    """CARLA's ``angular_velocity.z`` [deg/s, clockwise seen from above] as a yaw rate [rad/s, counter-clockwise]."""
    return -math.radians(float(angular_velocity_z))


def _wrap(angle: float) -> float:
    # Same convention as geometry.wrap_angle: [-π, π).
    return (angle + math.pi) % (2 * math.pi) - math.pi


# --- file reading ------------------------------------------------------------------------------


def _read_json(path: Path, what: str = "required by the RiskBench layout"):
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file ({what})")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CorruptClipError(f"{path}: unparsable JSON ({err})") from err


def _expect_dict(value, where: str, what: str) -> dict:
    if not isinstance(value, dict):
        raise CorruptClipError(f"{where}: {what} must be a JSON object, got {type(value).__name__}")
    return value


def _number(value, where: str, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CorruptClipError(f"{where}: {what} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise CorruptClipError(f"{where}: {what} is not finite ({value})")
    return value


def _integer(value, where: str, what: str) -> int:
    # Ids and frames appear both as JSON ints and as decimal strings in RiskBench files.
    if isinstance(value, bool):
        raise CorruptClipError(f"{where}: {what} must be an integer, got {value!r}")
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str) and re.fullmatch(r"-?\d+", value.strip()):
        return int(value)
    raise CorruptClipError(f"{where}: {what} must be an integer, got {value!r}")


def _xyz(record: dict, name: str, where: str) -> tuple[float, float, float]:
    vec = record.get(name)
    if not isinstance(vec, dict) or not {"x", "y"} <= vec.keys():
        raise CorruptClipError(f"{where}: field {name!r} missing or not {{x, y, z}}")
    return (
        _number(vec["x"], where, f"{name}.x"),
        _number(vec["y"], where, f"{name}.y"),
        _number(vec.get("z", 0.0), where, f"{name}.z"),
    )


def _yaw(record: dict, where: str) -> float:
    rotation = record.get("rotation")
    if not isinstance(rotation, dict) or "yaw" not in rotation:
        raise CorruptClipError(f"{where}: field 'rotation.yaw' missing")
    return _number(rotation["yaw"], where, "rotation.yaw")


def _extent_size(attribute: dict | None, where: str) -> tuple[float, float] | None:
    """(length, width) [m] = 2 × ``bounding_box.extent`` x/y, or None when absent or zero."""
    if not isinstance(attribute, dict) or not isinstance(attribute.get("bounding_box"), dict):
        return None
    extent = attribute["bounding_box"].get("extent")
    if not isinstance(extent, dict) or not {"x", "y"} <= extent.keys():
        return None
    length = 2.0 * _number(extent["x"], where, "bounding_box.extent.x")
    width = 2.0 * _number(extent["y"], where, "bounding_box.extent.y")
    return (length, width) if length > 1e-3 and width > 1e-3 else None


def _cord_size(record: dict, location: tuple[float, float, float], where: str) -> tuple[float, float] | None:
    """(length, width) [m] from the 8 world corners ``cord_bounding_box``, or None when implausible.

    CARLA's vertex order puts cord_0 → cord_4 along the box's x (length) and cord_0 → cord_2
    along its y (width). Corners whose centre is far from the record's location are rejected:
    in the sample scenario one pedestrian carries a traffic light's trigger box.
    """
    cords = record.get("cord_bounding_box")
    if not isinstance(cords, dict):
        return None
    try:
        corners = np.array([cords[f"cord_{i}"][:2] for i in range(8)], dtype=np.float64)
    except (KeyError, TypeError, ValueError, IndexError) as err:
        raise CorruptClipError(f"{where}: malformed cord_bounding_box ({err!r})") from None
    if corners.shape != (8, 2) or not np.isfinite(corners).all():
        raise CorruptClipError(f"{where}: malformed cord_bounding_box")
    centre = corners.mean(axis=0)
    if math.hypot(centre[0] - location[0], centre[1] - location[1]) > CORD_CENTRE_TOLERANCE:
        return None
    length = float(np.linalg.norm(corners[4] - corners[0]))
    width = float(np.linalg.norm(corners[2] - corners[0]))
    return (length, width) if length > 1e-3 and width > 1e-3 else None


# --- metadata ----------------------------------------------------------------------------------


class RiskBenchMetadata:
    """RiskBench's metadata folder (``GT_risk``, ``GT_critical_point``, ``behavior``), read per type on first use.

    Args:
        directory: the folder holding ``GT_risk/``, ``GT_critical_point/`` and ``behavior/``.

    Every look-up raises :class:`FileNotFoundError` naming a missing file,
    :class:`CorruptClipError` naming an unreadable one and :class:`MissingMetadataError` naming
    the file and key when a scenario has no entry.
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise FileNotFoundError(f"{self.directory}: no such RiskBench metadata directory")
        self._tables: dict[tuple[str, str], dict] = {}

    def path(self, kind: str, scenario_type: str) -> Path:
        """``{directory}/{kind}/{scenario_type}.json``."""
        return self.directory / kind / f"{scenario_type}.json"

    def table(self, kind: str, scenario_type: str) -> dict:
        """The parsed JSON object of one metadata file (cached)."""
        if (kind, scenario_type) not in self._tables:
            path = self.path(kind, scenario_type)
            self._tables[kind, scenario_type] = _expect_dict(
                _read_json(path, "RiskBench metadata"), str(path), "the file"
            )
        return self._tables[kind, scenario_type]

    def _entry(self, kind: str, scenario_type: str, key: str):
        table = self.table(kind, scenario_type)
        if key not in table:
            raise MissingMetadataError(f"{self.path(kind, scenario_type)}: no entry for scenario {key!r}")
        return table[key]

    def risk_ids(self, scenario_type: str, key: str) -> list[int]:
        """The ``GT_risk`` ids of a scenario as written (first = the one the metrics use); [] for ``[null]``."""
        where = f"{self.path('GT_risk', scenario_type)} [{key!r}]"
        raw = self._entry("GT_risk", scenario_type, key)
        if not isinstance(raw, list):
            raise CorruptClipError(f"{where}: expected a list of actor ids, got {raw!r}")
        ids = [_integer(value, where, "actor id") for value in raw if value is not None]
        if scenario_type == "non-interactive":
            if ids:
                raise CorruptClipError(f"{where}: a non-interactive scenario has no risk actor, got {raw!r}")
        elif not ids or len(ids) != len(raw):
            raise CorruptClipError(f"{where}: a {scenario_type} scenario needs risk actor ids, got {raw!r}")
        return ids

    def critical_frame(self, scenario_type: str, key: str) -> int | None:
        """The ``GT_critical_point`` frame of a scenario, None for ``[null]`` / ``null``."""
        where = f"{self.path('GT_critical_point', scenario_type)} [{key!r}]"
        raw = self._entry("GT_critical_point", scenario_type, key)
        if isinstance(raw, list):
            if len(raw) != 1:
                raise CorruptClipError(f"{where}: expected a frame, got {raw!r}")
            raw = raw[0]
        if raw is None:
            if scenario_type != "non-interactive":
                raise CorruptClipError(f"{where}: a {scenario_type} scenario needs a critical frame")
            return None
        return _integer(raw, where, "critical frame")

    def behavior_window(self, scenario_type: str, basic: str, variant: str) -> list[int]:
        """The inclusive ``behavior[basic][variant]`` window ``[start, end]`` [frames] (interactive, obstacle)."""
        path = self.path("behavior", scenario_type)
        where = f"{path} [{basic!r}][{variant!r}]"
        table = self.table("behavior", scenario_type)
        per_basic = table.get(basic)
        if per_basic is None or variant not in _expect_dict(per_basic, where, "the basic's entry"):
            raise MissingMetadataError(f"{path}: no entry for scenario {scenario_key(basic, variant)!r}")
        raw = per_basic[variant]
        if not isinstance(raw, list) or len(raw) != 2:
            raise CorruptClipError(f"{where}: expected [start, end], got {raw!r}")
        start, end = (_integer(value, where, "window bound") for value in raw)
        if start > end:
            raise CorruptClipError(f"{where}: window start {start} > end {end}")
        return [start, end]


def load_riskbench_metadata(metadata_dir: str | os.PathLike) -> RiskBenchMetadata:
    """Open a RiskBench metadata folder (files are read lazily, per scenario type)."""
    return RiskBenchMetadata(metadata_dir)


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

    Frames are those with both an ``ego_data`` and an ``actors_data`` file; they must be
    consecutive. Actors are the vehicles (the ego excluded: it is the ego track), pedestrians and
    obstacles, one slot each, ordered vehicles, pedestrians, obstacles, each by id; traffic lights
    are left out. Everything is converted from CARLA's left-handed frame (y right, yaw clockwise
    [deg]) to the library's right-handed one: y → -y, yaw → -radians(yaw), yaw rate →
    -radians(angular_velocity.z).

    * Vehicles: ``location``, ``rotation.yaw``, ``velocity`` of each record; length/width from the
      record's ``cord_bounding_box`` (CARLA reports a zero extent for two-wheelers), else
      ``actor_attribute.json``'s ``bounding_box.extent`` × 2. Category "truck" when the longest
      footprint over the clip exceeds :data:`TRUCK_MIN_LENGTH` [m], else "car"; "motorcycle" or
      "bicycle" when ``actor_attribute.json`` gives that ``base_type`` (:func:`vehicle_category`).
    * Pedestrians: as vehicles, but the heading is ``control.direction`` (walkers have no
      rotation), else the velocity direction, else the last known heading; size from the extent
      × 2 when the corners are implausible.
    * Obstacles: static, from ``obstacle_info.json`` (location, rotation), else
      ``actor_attribute.json["obstacle"]``; size from its extent × 2; zero velocity; present in
      the frames whose ``actors_data`` lists it, or in every frame when no ``actors_data`` does.
    * Ego: position, heading, ``speed`` (|velocity| when absent), longitudinal acceleration
      (``acceleration`` projected on the heading) and yaw rate per frame.
    * Boxes: ``bbox.json`` [px], matched to actors by id, else by id modulo 65536 (the boxes come
      from 16-bit instance ids); ``box_visible`` is False (box zeros) where an actor has no box.
      Boxes of ids that are no actor slot (the three unknown ids of the sample scenario, the ego,
      traffic lights) are ignored and listed in ``annotation.extra["unmatched_box_ids"]``.
    * Values of absent actors are zeros (``present`` is False).

    The annotation takes the risk ids from ``GT_risk`` (matched to the clip's source ids exactly,
    else modulo 65536 as RiskBench compares them; ``[null]`` → []), ``behavior_window`` and
    ``event_interval`` from ``behavior`` (interactive, obstacle) or ``[c, c]`` with c the
    ``collision_frame.json`` frame (collision), ``critical_frame`` from ``GT_critical_point``,
    ``road_family="carla"``, ``layout_id`` = the map, ``split`` = :func:`riskbench_split` of the map.

    Args:
        scenario_dir: ``{root}/{type}/{basic}/variant_scenario/{variant}``.
        scenario_type: one of ``keys.SCENARIO_TYPES``.
        metadata: a :class:`RiskBenchMetadata` or the metadata folder.
        scenario_key: ``<basic>_<variant>``; inferred from ``scenario_dir`` when it is in the layout.

    Returns:
        The clip (batch size [T], keys ``keys.CLIP_*``; no ``rgb``) and its :class:`ClipAnnotation`.

    Raises:
        FileNotFoundError: a required file or folder is missing (the message names it).
        CorruptClipError: unparsable JSON or inconsistent records (named), a GT risk actor that is
            not among the scenario's actors, a scenario missing from the metadata
            (:class:`MissingMetadataError`).

    Shapes:
        Returns a TensorDict with batch size [T]; actor keys are [T, M, ...].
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
    slot_ids = (
        sorted(i for i, tr in tracks.items() if tr.kind == "vehicle")
        + sorted(i for i, tr in tracks.items() if tr.kind == "pedestrian")
        + sorted(obstacles)
    )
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
    event_interval = window
    if scenario_type == "collision":
        impact, extra["collision_actor_id"], extra["collision_actor_type"] = _read_collision(scenario_dir)
        event_interval = [impact, impact]
    map_name = map_of(basic)
    try:
        annotation = ClipAnnotation(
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
        raise CorruptClipError(f"{where_scenario}: inconsistent annotation ({err})") from err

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
    validate_clip(td, annotation, where=where_scenario)
    return td, annotation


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


# --- a whole copy ------------------------------------------------------------------------------


class RiskBenchScenario(NamedTuple):
    """One scenario folder of a RiskBench copy."""

    scenario_type: str
    basic: str
    variant: str
    path: Path

    @property
    def key(self) -> str:
        """The metadata key ``<basic>_<variant>``."""
        return scenario_key(self.basic, self.variant)

    @property
    def map_name(self) -> str:
        return map_of(self.basic)

    @property
    def split(self) -> str:
        return riskbench_split(self.map_name)


def _check_types_and_split(scenario_types: Iterable[str] | None, split: str | None) -> list[str] | None:
    if split not in (None, *_SPLITS):
        raise ValueError(f"split must be None or one of {_SPLITS}, got {split!r}")
    if scenario_types is None:
        return None
    if isinstance(scenario_types, str):
        scenario_types = [scenario_types]
    types = list(scenario_types)
    unknown = [t for t in types if t not in keys.SCENARIO_TYPES]
    if unknown:
        raise ValueError(f"unknown scenario types {unknown}; expected among {keys.SCENARIO_TYPES}")
    return types


def list_riskbench_scenarios(
    root: str | os.PathLike,
    *,
    scenario_types: Iterable[str] | None = None,
    split: str | None = None,
) -> list[RiskBenchScenario]:
    """The scenario folders of a RiskBench copy, in type order then sorted by basic and variant.

    Args:
        root: the folder holding ``interactive/``, ``collision/``, ``obstacle/``, ``non-interactive/``.
        scenario_types: types to list; default every type folder present under ``root``. A named
            type without its folder raises :class:`FileNotFoundError`.
        split: keep only the scenarios of this split (``"train"``, ``"val"``, ``"test"``), by map.

    Hidden entries and plain files inside the type and ``variant_scenario`` folders are ignored.
    """
    root = Path(root)
    types = _check_types_and_split(scenario_types, split)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such RiskBench root directory")
    if types is None:
        types = [t for t in keys.SCENARIO_TYPES if (root / t).is_dir()]
        if not types:
            raise FileNotFoundError(f"{root}: no scenario type folder (expected some of {keys.SCENARIO_TYPES})")
    scenarios = []
    for scenario_type in types:
        type_dir = root / scenario_type
        if not type_dir.is_dir():
            raise FileNotFoundError(f"{type_dir}: no such scenario type directory")
        for basic_dir in sorted(p for p in type_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if split is not None and riskbench_split(map_of(basic_dir.name)) != split:
                continue
            variants_dir = basic_dir / "variant_scenario"
            if not variants_dir.is_dir():
                raise FileNotFoundError(f"{variants_dir}: no such directory (required by the RiskBench layout)")
            for variant_dir in sorted(p for p in variants_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
                scenarios.append(RiskBenchScenario(scenario_type, basic_dir.name, variant_dir.name, variant_dir))
    return scenarios


def _check_on_missing(on_missing_metadata: str) -> None:
    if on_missing_metadata not in ("raise", "skip"):
        raise ValueError(f"on_missing_metadata must be 'raise' or 'skip', got {on_missing_metadata!r}")


def iter_riskbench(
    root: str | os.PathLike,
    metadata_dir: str | os.PathLike | RiskBenchMetadata,
    *,
    scenario_types: Iterable[str] | None = None,
    split: str | None = None,
    on_missing_metadata: str = "raise",
) -> Iterator[tuple[TensorDict, ClipAnnotation]]:
    """Yield ``(clip, annotation)`` for every scenario of a RiskBench copy, loading one at a time.

    Args:
        root: the RiskBench root (see :func:`list_riskbench_scenarios`).
        metadata_dir: the metadata folder (or a :class:`RiskBenchMetadata`).
        scenario_types: types to read (default: every type folder present).
        split: only this split (``"train"``, ``"val"``, ``"test"``); filtered by map before loading.
        on_missing_metadata: ``"raise"`` (default) or ``"skip"``: a scenario without a metadata
            entry is then skipped with a :class:`UserWarning` naming it (the public metadata
            covers, e.g., the obstacle scenarios of the test maps only). Every other error raises.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as root:
        ...     for name in ("GT_risk", "GT_critical_point"):
        ...         os.makedirs(os.path.join(root, "meta", name))
        ...     os.makedirs(os.path.join(root, "data", "interactive"))
        ...     list(iter_riskbench(os.path.join(root, "data"), os.path.join(root, "meta")))
        []
    """
    _check_on_missing(on_missing_metadata)
    scenarios = list_riskbench_scenarios(root, scenario_types=scenario_types, split=split)
    metadata = metadata_dir if isinstance(metadata_dir, RiskBenchMetadata) else RiskBenchMetadata(metadata_dir)
    for scenario in scenarios:
        try:
            clip = load_riskbench_scenario(scenario.path, scenario.scenario_type, metadata, scenario_key=scenario.key)
        except MissingMetadataError as err:
            if on_missing_metadata == "raise":
                raise
            warnings.warn(f"skipping {scenario.path}: {err}", stacklevel=2)
            continue
        yield clip


@dataclass
class RiskBenchConversion:
    """What :func:`convert_riskbench` did: the clip directories written and skipped, and the scenarios skipped."""

    written: list[Path] = field(default_factory=list)
    skipped_existing: list[Path] = field(default_factory=list)
    skipped_missing_metadata: list[Path] = field(default_factory=list)


def _progress(items: list, enabled: bool, desc: str) -> Iterator:
    if not enabled:
        yield from items
        return
    try:
        from tqdm.auto import tqdm
    except ImportError:
        total, step = len(items), max(1, len(items) // 20)
        for index, item in enumerate(items):
            if index % step == 0:
                print(f"{desc}: {index}/{total}", flush=True)
            yield item
        print(f"{desc}: {total}/{total}", flush=True)
        return
    yield from tqdm(items, desc=desc, unit="scenario")


def convert_riskbench(
    root: str | os.PathLike,
    metadata_dir: str | os.PathLike | RiskBenchMetadata,
    out_dir: str | os.PathLike,
    *,
    scenario_types: Iterable[str] | None = None,
    split: str | None = None,
    on_missing_metadata: str = "raise",
    progress: bool = True,
) -> RiskBenchConversion:
    """Convert a RiskBench copy to clips on disk: ``out_dir/clips/{type}/{scenario_key}``, via ``save_clip``.

    Resumable: a clip directory that already exists is skipped without being read (``save_clip``
    renames a finished clip into place, so an existing directory is complete). Shows a tqdm
    progress bar when tqdm is installed, plain progress lines otherwise.

    Args:
        root: the RiskBench root.
        metadata_dir: the metadata folder (or a :class:`RiskBenchMetadata`).
        out_dir: where ``clips/`` goes.
        scenario_types: types to convert (default: every type folder present).
        split: only this split.
        on_missing_metadata: ``"raise"`` or ``"skip"`` (see :func:`iter_riskbench`).
        progress: show progress.

    Returns:
        A :class:`RiskBenchConversion` listing the clip directories written and skipped.
    """
    _check_on_missing(on_missing_metadata)
    scenarios = list_riskbench_scenarios(root, scenario_types=scenario_types, split=split)
    metadata = metadata_dir if isinstance(metadata_dir, RiskBenchMetadata) else RiskBenchMetadata(metadata_dir)
    clips_dir = Path(out_dir) / "clips"
    summary = RiskBenchConversion()
    for scenario in _progress(scenarios, progress, "riskbench"):
        target = clips_dir / scenario.scenario_type / scenario.key
        if target.exists():
            summary.skipped_existing.append(target)
            continue
        try:
            td, annotation = load_riskbench_scenario(
                scenario.path, scenario.scenario_type, metadata, scenario_key=scenario.key
            )
        except MissingMetadataError as err:
            if on_missing_metadata == "raise":
                raise
            warnings.warn(f"skipping {scenario.path}: {err}", stacklevel=2)
            summary.skipped_missing_metadata.append(scenario.path)
            continue
        summary.written.append(save_clip(target, td, annotation))
    return summary
