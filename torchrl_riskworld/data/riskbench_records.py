"""A clip as RiskBench's files: the per-frame ego and actor records and the scenario-level files.

The inverse of the loader's conversion (library frame → CARLA's left-handed frame), the ``ego_data`` /
``actors_data`` records, ``actor_attribute.json``, ``bbox.json``, ``obstacle_info.json`` and
``collision_frame.json`` that :func:`~.export_riskbench.export_clip` writes (``docs/data.md``).

Examples:
    >>> world_to_carla_xy(1.0, 2.0), yaw_rate_to_carla(0.5)
    ((1.0, -2.0), -28.64788975654116)
"""

from __future__ import annotations

import math

from tensordict import TensorDictBase

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation

#: Box height [m] of every exported actor (clips are 2-D; RiskBench records carry a z extent).
HEIGHT = 1.5
_CATEGORY_NAMES = keys.OBJECT_CATEGORIES
_SEMANTIC_TAG = {
    "car": 14,
    "truck": 15,
    "pedestrian": 12,
    "motorcycle": 18,
    "bicycle": 19,
}  # CARLA 0.9.14 tags
_LIST_KEY = {"vehicle": "vehicles_ids", "pedestrian": "pedestrian_ids", "obstacle": "obstacle_ids"}
_CONTROL = {
    "throttle": 0.0,
    "steer": 0.0,
    "brake": 0.0,
    "hand_brake": False,
    "reverse": False,
    "manual_gear_shift": False,
    "gear": 0,
}


# --- the inverse of riskbench.py's conversion ------------------------------------------------------


def world_to_carla_xy(x: float, y: float) -> tuple[float, float]:
    """A position [m] or velocity [m/s] of the library's right-handed frame in CARLA's left-handed one (y
    negated)."""
    return float(x), -float(y)


def heading_to_carla_yaw(heading: float) -> float:
    """A heading [rad, counter-clockwise] as a CARLA yaw [deg, clockwise seen from above], in [-180, 180)."""
    return (-math.degrees(float(heading)) + 180.0) % 360.0 - 180.0


def yaw_rate_to_carla(yaw_rate: float) -> float:
    """A yaw rate [rad/s, counter-clockwise] as CARLA's ``angular_velocity.z`` [deg/s, clockwise]."""
    return -math.degrees(float(yaw_rate))


def carla_box_corners(
    x: float, y: float, heading: float, length: float, width: float
) -> dict[str, list[float]]:
    """CARLA's ``cord_bounding_box`` of a box given in the library's frame: cord_0 → cord_4 along its
    length, cord_0 → cord_2 along its width, odd corners at :data:`HEIGHT` (the loader's vertex order)."""
    cx, cy = world_to_carla_xy(x, y)
    c, s = math.cos(-heading), math.sin(-heading)  # CARLA's yaw sense
    corners = {}
    for i in range(8):
        lx = (length if i & 4 else -length) / 2
        ly = (width if i & 2 else -width) / 2
        corners[f"cord_{i}"] = [cx + c * lx - s * ly, cy + s * lx + c * ly, HEIGHT if i & 1 else 0.0]
    return corners


def _vec(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> dict[str, float]:
    return {"x": x, "y": y, "z": z}


def _rotation(heading: float) -> dict[str, float]:
    return {"pitch": 0.0, "yaw": heading_to_carla_yaw(heading), "roll": 0.0}


# --- records ---------------------------------------------------------------------------------------


def _vehicle_record(xy, heading, velocity, size, ego_xy, *, acceleration=(0.0, 0.0), yaw_rate=0.0) -> dict:
    vx, vy = world_to_carla_xy(*velocity)
    return {
        "location": _vec(*world_to_carla_xy(*xy)),
        "rotation": _rotation(heading),
        "distance": math.dist(xy, ego_xy),
        "acceleration": _vec(*world_to_carla_xy(*acceleration)),
        "velocity": _vec(vx, vy),
        "speed": math.hypot(vx, vy),
        "angular_velocity": _vec(z=yaw_rate_to_carla(yaw_rate)),
        "control": dict(_CONTROL),
        "cord_bounding_box": carla_box_corners(*xy, heading, *size),
        "type": "vehicle",
    }


def _walker_record(xy, heading, velocity, size, ego_xy) -> dict:
    # Walkers have no rotation in RiskBench: the loader reads their heading from control.direction.
    vx, vy = world_to_carla_xy(*velocity)
    direction = _vec(*world_to_carla_xy(math.cos(heading), math.sin(heading)))
    return {
        "location": _vec(*world_to_carla_xy(*xy)),
        "distance": math.dist(xy, ego_xy),
        "acceleration": _vec(),
        "velocity": _vec(vx, vy),
        "angular_velocity": _vec(),
        "control": {"direction": direction, "speed": math.hypot(vx, vy), "jump": False},
        "cord_bounding_box": carla_box_corners(*xy, heading, *size),
        "type": "pedestrian",
    }


def _ego_record(v: dict, t: int) -> dict:
    xy, heading, speed = v["ego_xy"][t], v["ego_heading"][t], v["ego_speed"][t]
    forward = (math.cos(heading), math.sin(heading))
    acc = v["ego_acc"][t]
    record = _vehicle_record(
        xy,
        heading,
        (speed * forward[0], speed * forward[1]),
        (v["ego_length"][t], v["ego_width"][t]),
        xy,
        acceleration=(acc * forward[0], acc * forward[1]),
        yaw_rate=v["ego_yaw_rate"][t],
    )
    record["speed"] = speed  # the clip's, exactly (the velocity is rebuilt from it along the heading)
    return record


def _actor_record(v: dict, t: int, m: int, kind: str) -> dict:
    ego_xy = v["ego_xy"][t]
    if kind == "obstacle":
        return {"distance": math.dist(v["xy"][t][m], ego_xy), "type": "obstacle"}
    args = (
        v["xy"][t][m],
        v["heading"][t][m],
        v["velocity"][t][m],
        (v["length"][t][m], v["width"][t][m]),
        ego_xy,
    )
    return _walker_record(*args) if kind == "pedestrian" else _vehicle_record(*args)


def _frame_files(v: dict, t: int, slots: list[tuple[int, int, str]], ego_id: int) -> tuple[dict, dict]:
    """``(ego_data, actors_data)`` of frame index t; the ego is also a vehicle of actors_data, as in
    RiskBench."""
    ego = _ego_record(v, t)
    actors = {str(ego_id): dict(ego)}
    lists = {"vehicles_ids": [ego_id], "pedestrian_ids": [], "traffic_light_ids": [], "obstacle_ids": []}
    for m, actor_id, kind in slots:
        if v["present"][t][m]:
            actors[str(actor_id)] = _actor_record(v, t, m, kind)
            lists[_LIST_KEY[kind]].append(actor_id)
    ego["compass"] = (ego["rotation"]["yaw"] + 90.0) % 360.0  # degrees, as RiskBench's ego_data
    return ego, {**actors, **lists}


# --- scenario-level files --------------------------------------------------------------------------


def _type_id(category: str) -> str:
    if category == "pedestrian":
        return "walker.pedestrian.riskworld"
    return "static.prop.riskworld" if category == "obstacle" else f"vehicle.riskworld.{category}"


def _attribute(category: str, length: float, width: float, pose: tuple | None = None) -> dict:
    """One ``actor_attribute.json`` entry; ``pose`` = ``(xy, heading)`` of an obstacle, which RiskBench stores
    there."""
    entry = {
        "type_id": _type_id(category),
        "semantic_tags": [_SEMANTIC_TAG[category]] if category in _SEMANTIC_TAG else [],
        "bounding_box": {"extent": _vec(length / 2, width / 2, HEIGHT / 2), "location": _vec(z=HEIGHT / 2)},
    }
    if category == "pedestrian":
        entry["attributes"] = {"role_name": "pedestrian"}
    elif category == "obstacle":
        xy, heading = pose
        entry["attributes"] = {"role_name": "prop"}
        entry["location"], entry["rotation"] = _vec(*world_to_carla_xy(*xy)), _rotation(heading)
        entry["bounding_box"]["rotation"] = _rotation(heading)
        entry["cord_bounding_box"] = carla_box_corners(*xy, heading, length, width)
    else:
        wheels = "2" if category in ("motorcycle", "bicycle") else "4"
        entry["attributes"] = {"base_type": category, "number_of_wheels": wheels, "role_name": "autopilot"}
    return entry


def _actor_attribute(v: dict, slots, first: dict[int, int], ego_id: int, annotation: ClipAnnotation) -> dict:
    """``actor_attribute.json``: every actor's entry (its size at its first frame), ``ego_id``,
    ``interactor_id``."""
    groups: dict = {"vehicle": {}, "pedestrian": {}, "traffic_light": {}, "obstacle": {}}
    ego = groups["vehicle"][str(ego_id)] = _attribute("car", v["ego_length"][0], v["ego_width"][0])
    ego["attributes"]["role_name"] = "hero"
    for m, actor_id, kind in slots:
        t = first[m]
        pose = (v["xy"][t][m], v["heading"][t][m])
        category = _CATEGORY_NAMES[v["category"][t][m]]
        groups[kind][str(actor_id)] = _attribute(category, v["length"][t][m], v["width"][t][m], pose)
    interactor = (
        annotation.risk_actor_ids[0] if annotation.scenario_type in ("interactive", "collision") else -1
    )
    return {**groups, "ego_id": ego_id, "interactor_id": interactor}


def _listed(td: TensorDictBase) -> list[list[bool]]:
    """[T][M]: the actors ``bbox.json`` lists per frame (see :func:`export_clip`)."""
    present = td.get(keys.CLIP_ACTOR_PRESENT)
    if keys.CLIP_ACTOR_DETECTED in td.keys(include_nested=True):
        seen = td.get(keys.CLIP_ACTOR_DETECTED)
    else:
        visible = td.get(keys.CLIP_ACTOR_BOX_VISIBLE)
        seen = visible if bool(visible.any()) else present
    return (seen & present).tolist()


def _pixel(value: float) -> int | float:
    return int(value) if float(value).is_integer() else float(value)


def _bbox(td: TensorDictBase, v: dict, slots) -> dict:
    listed, visible, box = _listed(td), v["box_visible"], td.get(keys.CLIP_ACTOR_BOX).tolist()
    out = {}
    for t, frame in enumerate(v["frame"]):
        out[f"{frame:08d}"] = {
            str(actor_id): [_pixel(x) for x in box[t][m]] if visible[t][m] else [0, 0, 0, 0]
            for m, actor_id, _ in slots
            if listed[t][m]
        }
    return out


def _obstacle_info(v: dict, slots, first: dict[int, int]) -> dict:
    return {
        str(actor_id): {
            "obstacle_type": _type_id("obstacle"),
            "basic_id": -1,
            "location": _vec(*world_to_carla_xy(*v["xy"][first[m]][m])),
            "rotation": _rotation(v["heading"][first[m]][m]),
        }
        for m, actor_id, kind in slots
        if kind == "obstacle"
    }


def _collision_frame(v: dict, slots, first: dict[int, int], annotation: ClipAnnotation) -> dict:
    risk = annotation.risk_actor_ids[0]
    frame = annotation.event_interval[0] if annotation.event_interval else annotation.critical_frame
    m = next(m for m, actor_id, _ in slots if actor_id == risk)
    return {"frame": frame, "id": risk, "type": _type_id(_CATEGORY_NAMES[v["category"][first[m]][m]])}
