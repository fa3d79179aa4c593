"""The real RiskBench layout (CARLA 0.9.14, 20 FPS): names, split, coordinates, file reading and metadata.

A copy is ``{root}/{type}/{basic}/variant_scenario/{variant}/`` next to a metadata folder (``GT_risk``,
``GT_critical_point``, ``behavior``); CARLA's left-handed frame becomes the library's right-handed one
(y → -y, yaw → -radians(yaw)). The layout and every conversion: ``docs/riskbench.md``.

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

import math
import os
import re
from pathlib import Path

import numpy as np

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import CorruptClipError
from torchrl_riskworld.data.json_io import INT64_MAX, INT64_MIN, read_json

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

_FRAME_FILE = re.compile(r"([0-9]{1,18})\.json")  # fullmatch: ASCII digits only, a frame fits int64
_DECIMAL = re.compile(r"-?[0-9]+")  # an integer written as a string: ASCII digits only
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
    """CARLA's ``angular_velocity.z`` [deg/s, clockwise seen from above] as a yaw rate [rad/s,
    counter-clockwise]."""
    return -math.radians(float(angular_velocity_z))


def _wrap(angle: float) -> float:
    # Same convention as geometry.wrap_angle: [-π, π).
    return (angle + math.pi) % (2 * math.pi) - math.pi


# --- file reading ------------------------------------------------------------------------------


def _inside_root(path: Path, root: Path) -> Path:
    """``path``, checked to lie inside the folder ``root`` once both are resolved (symbolic links followed).

    The loader reads a RiskBench copy only: a type, scenario or variant folder, a frame or a metadata file
    that is a link out of its root is refused, not followed.

    Raises:
        CorruptClipError: ``path`` resolves outside ``root`` (the message names both and the link's target).
    """
    resolved, top = path.resolve(), root.resolve()
    if resolved != top and top not in resolved.parents:
        raise CorruptClipError(
            f"{path}: a link out of {root} (to {resolved}); the loader reads only what lies inside the copy"
        )
    return path


def _read_json(path: Path, root: Path, what: str = "required by the RiskBench layout"):
    # One RiskBench file, which must lie inside `root` (a scenario or metadata folder), read within the bounds
    # of data.json_io (size, depth, 64-bit integers).
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file ({what})")
    return read_json(_inside_root(path, root), error=CorruptClipError)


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
    # Ids and frames appear both as JSON ints and as decimal strings (ASCII digits) in RiskBench files; either
    # must fit the clip's int64.
    if isinstance(value, bool):
        raise CorruptClipError(f"{where}: {what} must be an integer, got {value!r}")
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    elif isinstance(value, str) and _DECIMAL.fullmatch(value.strip()) and len(value.strip()) <= 20:
        value = int(value)
    if not isinstance(value, int):
        raise CorruptClipError(f"{where}: {what} must be an integer, got {value!r:.60}")
    if not INT64_MIN <= value <= INT64_MAX:
        raise CorruptClipError(f"{where}: {what} {value} is outside the 64-bit range")
    return value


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
    """RiskBench's metadata folder (``GT_risk``, ``GT_critical_point``, ``behavior``), read per type on first
    use.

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
                _read_json(path, self.directory, "RiskBench metadata"), str(path), "the file"
            )
        return self._tables[kind, scenario_type]

    def _entry(self, kind: str, scenario_type: str, key: str):
        table = self.table(kind, scenario_type)
        if key not in table:
            raise MissingMetadataError(f"{self.path(kind, scenario_type)}: no entry for scenario {key!r}")
        return table[key]

    def risk_ids(self, scenario_type: str, key: str) -> list[int]:
        """The ``GT_risk`` ids of a scenario as written (first = the one the metrics use); [] for
        ``[null]``."""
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
        """The inclusive ``behavior[basic][variant]`` window ``[start, end]`` [frames] (interactive,
        obstacle)."""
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
