"""Distractors: the surrounding traffic, parked objects and walkers that make a distance rule insufficient.

Every clip, whatever its type, gets traffic in the adjacent lanes at one of three densities
(some of it changing lanes), trucks and motorcycles among it, static objects and parked cars on the
shoulder, and at intersections pedestrians on the kerb. Whether any of them changed the ego's
behaviour is decided by the counterfactual checks, not assumed: a scene where one did is rejected.
"""

from __future__ import annotations

import numpy as np

from torchrl_riskworld.data.scenarios.roads import ACCESS_LENGTH
from torchrl_riskworld.data.scenarios.script import Rejected, Script

LANE_WIDTH = 4.0  # [m], highway-env's default


def main_lanes(script: Script) -> list[tuple]:
    """The lane indices of the road the ego starts on (first road segment), left to right."""
    layout = script.layout
    lanes = layout.param("lanes")
    road = ("0", "1") if layout.family == "highway" else ("a", "b")
    return [(*road, index) for index in range(lanes)]


#: How far ahead of the ego :func:`populate` places traffic [m].
POPULATED_AHEAD = 160.0
#: Traffic densities: spacing between consecutive vehicles of a lane [m], drawn per vehicle.
DENSITIES = {"low": (45.0, 80.0), "mid": (25.0, 60.0), "high": (16.0, 35.0)}
#: Share of distractors that change lanes (MOBIL) unless a recipe asks otherwise.
LANE_CHANGE_PROBABILITY = 0.25


def highway_ego_start(script: Script) -> tuple[list[tuple], int, tuple, float, float]:
    """Where a highway scene's ego starts: ``(lanes, ego_index, ego_lane, ego_s, ego_speed)``.

    The lane is drawn among :func:`main_lanes`, s = 300 m, the speed from 22-28 m/s (28-32 m/s for the
    held-out ranges, ``Script.draw``); the draws are made in this order, so every caller's scene stays the
    one it was.
    """
    lanes = main_lanes(script)
    ego_index = int(script.rng.integers(0, len(lanes)))
    ego_speed = script.draw((22.0, 28.0), (28.0, 32.0))
    return lanes, ego_index, lanes[ego_index], 300.0, ego_speed


def draw_density(script: Script) -> str:
    """This scene's traffic density (a key of :data:`DENSITIES`), drawn once and kept on the script."""
    if not getattr(script, "density", None):
        script.density = ("low", "mid", "high")[int(script.rng.integers(0, 3))]
    return script.density


def _distractor_kind(rng) -> str:
    draw = rng.random()
    return "truck" if draw < 0.15 else "motorcycle" if draw < 0.22 else "car"


def populate(
    script: Script,
    ego_lane: tuple,
    ego_s: float,
    ego_speed: float,
    *,
    keep_clear: list[tuple[tuple, float, float | None]] = (),
    clear_ahead: float | None = 60.0,
    lane_change_probability: float = LANE_CHANGE_PROBABILITY,
) -> None:
    """Fill the main lanes around the ego with IDM traffic at the scene's density (:func:`draw_density`).

    Args:
        script: the script being built.
        ego_lane, ego_s, ego_speed: where the ego starts [m], and its speed [m/s].
        keep_clear: (lane, s_min, s_max) stretches kept empty for the recipe's own actors
            (``s_max`` None: to the end of the populated stretch).
        clear_ahead: the ego's lane is kept empty this far ahead of it [m]; None: all of it
            ahead. (IDM's gap term slows the ego for a leader up to ~150 m ahead, so a recipe
            whose only actor must be the risk actor clears the whole lane.)
        lane_change_probability: share of distractors allowed to change lanes (MOBIL).
    """
    rng = script.rng
    spacing = DENSITIES[draw_density(script)]
    clear = [(ego_lane, ego_s - 35.0, None if clear_ahead is None else ego_s + clear_ahead), *keep_clear]
    for lane in main_lanes(script):
        s = ego_s - 80.0 + rng.uniform(0.0, 15.0)
        while s < ego_s + POPULATED_AHEAD:
            blocked = any(
                lane == c_lane and lo - 12.0 <= s and (hi is None or s <= hi + 12.0)
                for c_lane, lo, hi in clear
            )
            if not blocked:
                kind = _distractor_kind(rng)
                same_lane = lane == ego_lane
                # Vehicles behind the ego in its own lane stay slower, so that no one drives into it.
                base = (
                    ego_speed - rng.uniform(2.0, 5.0)
                    if same_lane and s < ego_s
                    else ego_speed + rng.uniform(-6.0, 2.0)
                )
                speed = max(12.0, base - (3.0 if kind == "truck" else 0.0))
                # Lane changers drive two lanes away or beyond the ego's sight: one that cuts in ahead of
                # the ego (or overtakes it and does) is a second cause, and the scene would be rejected.
                may_change = abs(lane[2] - ego_lane[2]) > 1 or s > ego_s + 100.0
                script.vehicle(
                    lane,
                    s,
                    speed,
                    kind=kind,
                    target_speed=speed,
                    lane_change=may_change and bool(rng.random() < lane_change_probability),
                )
            s += rng.uniform(*spacing)


def cut_in(
    script: Script,
    lane: tuple,
    ego_s: float,
    ego_speed: float,
    *,
    relative: float,
    gap: float,
    trigger: int,
    kind: str = "car",
):
    """A vehicle of class ``kind`` ahead of the ego's start in ``lane``, bumpers ``gap`` metres apart,
    at ``relative`` m/s to the ego, that moves into the ego's lane at frame ``trigger``.

    Returns:
        (actor, keep_clear): the vehicle and the stretch of its lane to keep free of traffic.
    """
    actor = script.vehicle(lane, ego_s, ego_speed + relative, lane_change=False, kind=kind)
    centre_gap = gap + (actor.LENGTH + script.ego.LENGTH) / 2
    actor.position = script.road.network.get_lane(lane).position(ego_s + centre_gap, 0.0)

    def change_lane():
        actor.target_lane_index = script.ego.lane_index

    script.at(trigger, change_lane)
    # Its lane is kept clear well ahead of it: slowing for a leader there, it would be alongside the ego
    # when it moves over.
    return actor, [(lane, ego_s - 10.0, ego_s + centre_gap + 70.0)]


def braking_leader(
    script: Script,
    lane: tuple,
    s: float,
    speed: float,
    *,
    target_speed: float,
    deceleration: float,
    trigger: int,
    kind: str = "car",
):
    """A vehicle of class ``kind`` at ``s`` in ``lane`` that brakes at ``deceleration`` [m/s²] to
    ``target_speed`` at frame ``trigger``."""
    actor = script.vehicle(lane, s, speed, lane_change=False, kind=kind)

    def brake():
        actor.target_speed = target_speed
        actor.COMFORT_ACC_MIN = -deceleration
        actor.ACC_MAX = max(actor.ACC_MAX, deceleration)  # IDM's command is clipped to ±ACC_MAX

    script.at(trigger, brake)
    return actor


def shoulder_objects(script: Script, ego_s: float, count: tuple[int, int] = (0, 3)) -> None:
    """Parked objects and cars on the shoulders, beside the road: near the ego's path but never on it."""
    rng = script.rng
    lanes = main_lanes(script)
    for _ in range(int(rng.integers(count[0], count[1] + 1))):
        left = rng.random() < 0.5
        lane = lanes[0] if left else lanes[-1]
        parked_car = rng.random() < 0.4
        margin = rng.uniform(2.2, 3.5) if parked_car else rng.uniform(1.5, 3.0)
        lateral = (LANE_WIDTH / 2 + margin) * (-1.0 if left else 1.0)
        s = ego_s + rng.uniform(-20.0, 140.0)
        if parked_car:
            parked = script.obstacle(lane, s, lateral, size=4.5)
            parked.WIDTH, parked.riskworld_category = 1.9, "car"
            parked.diagonal = float(np.hypot(parked.LENGTH, parked.WIDTH))
        else:
            script.obstacle(lane, s, lateral, size=rng.uniform(1.0, 2.5))


def aborted_cut_in(
    script: Script, lane: tuple, ego_s: float, ego_speed: float, *, trigger: int, abort_after: int
):
    """A vehicle alongside-ahead in ``lane`` that starts moving into the ego's lane at ``trigger`` and,
    ``abort_after`` frames later, goes back: a near miss that diverges (a hard negative)."""
    # Never slower than the ego and well ahead of it; it turns back before it is on the ego's lane (IDM
    # would then brake hard for it: a cause, not a look-alike).
    actor = script.vehicle(
        lane, ego_s + script.uniform(30.0, 50.0), ego_speed + script.uniform(0.5, 2.5), lane_change=False
    )

    def start() -> None:
        actor.target_lane_index = script.ego.lane_index

    def abort() -> None:
        actor.target_lane_index = lane

    script.at(trigger, start)
    script.at(trigger + abort_after, abort)
    return actor


# --- intersections -------------------------------------------------------------------------

EGO_ARM = 0  # the ego always approaches on arm 0; arms 1 and 3 cross its path and have priority


def intersection_geometry(script: Script) -> tuple[float, float]:
    """(lane width w, half size of the box c) of the script's intersection layout [m]."""
    width = script.layout.param("width")
    return width, script.layout.param("radius") + width / 2


def incoming(arm: int) -> tuple:
    return (f"o{arm}", f"ir{arm}", 0)


def distance_to_crossing(script: Script, arm: int) -> float:
    """From the start of arm ``arm``'s incoming lane to where a straight path from it crosses the
    ego's straight path (arm 0 to arm 2) [m]."""
    width, half = intersection_geometry(script)
    # Arm 1 crosses at the ego's far side of the box centre line, arm 3 at its near side.
    return {
        0: ACCESS_LENGTH + half - width / 2,
        1: ACCESS_LENGTH + half + width / 2,
        3: ACCESS_LENGTH + half - width / 2,
    }[arm]


def ego_at_intersection(script: Script, time_to_crossing: float, crossing_arm: int, exit_arm: int = 2):
    """Place the ego on arm 0 so that it reaches the crossing with ``crossing_arm``'s path in the given
    time."""
    limit = script.layout.param("speed")
    speed = script.uniform(0.8, 1.0) * limit
    width, _ = intersection_geometry(script)
    to_crossing = distance_to_crossing(script, 0) + (width if crossing_arm == 3 else 0.0)
    s = to_crossing - speed * time_to_crossing
    if s < 0.0:
        raise Rejected("the arm is too short for this timing")
    ego = script.vehicle(incoming(EGO_ARM), s, speed, target_speed=limit, lane_change=False)
    ego.plan_route_to(f"o{exit_arm}")
    return ego, speed


def crossing_vehicle(script: Script, arm: int, time_to_crossing: float, offset: float = 0.0):
    """A vehicle on arm 1 or 3 going straight across, at the ego's path after ``time_to_crossing`` [s]
    (``offset`` metres further along)."""
    limit = script.layout.param("speed")
    speed = script.uniform(0.8, 1.0) * limit
    s = distance_to_crossing(script, arm) - speed * time_to_crossing + offset
    if s < 0.0:
        raise Rejected("the arm is too short for this timing")
    vehicle = script.vehicle(incoming(arm), s, speed, target_speed=limit, lane_change=False)
    vehicle.plan_route_to(f"o{(arm + 2) % 4}")
    return vehicle


def crossing_walker(script: Script, lead: float, *, ego_speed: float, category: str = "pedestrian"):
    """A pedestrian (or cyclist) that crosses the ego's arm on a crosswalk 3 m before the box.

    It waits on the kerb and starts so as to reach the middle of the ego's lane ``lead`` [s]
    before the ego, driving on at ``ego_speed`` [m/s], would reach the crosswalk; it walks across
    both lanes of the arm. Sets the script's manoeuvre onset to its start.
    """
    width, _ = intersection_geometry(script)
    lane = script.road.network.get_lane(incoming(EGO_ARM))
    at = lane.length - 3.0
    speed = script.uniform(1.2, 1.8) if category == "pedestrian" else script.uniform(4.0, 6.0)
    start_lateral, end_lateral = width / 2 + 2.0, -(1.5 * width + 2.0)
    start = lane.position(at, start_lateral)
    heading = float(np.arctan2(*(lane.position(at, end_lateral) - start)[::-1]))
    ego_arrives = (at - lane.local_coordinates(script.ego.position)[0]) / ego_speed  # [s]
    frame = max(1, int(round((ego_arrives - lead - start_lateral / speed) * 20)))
    size = (0.6, 0.6) if category == "pedestrian" else (1.8, 0.7)
    walker = script.walker(
        start,
        heading,
        speed=speed,
        distance=start_lateral - end_lateral,
        start=frame,
        category=category,
        size=size,
    )
    script.onset = frame
    return walker


def kerb_walkers(script: Script, count: tuple[int, int] = (0, 3)) -> None:
    """Pedestrians walking along the kerb of the arms, beside the lanes but never on them (hard negatives)."""
    rng = script.rng
    width, _ = intersection_geometry(script)
    for _ in range(int(rng.integers(count[0], count[1] + 1))):
        arm = int(rng.integers(0, 4))
        lane = script.road.network.get_lane(incoming(arm))
        s = rng.uniform(20.0, lane.length - 8.0)
        forward = rng.random() < 0.5
        lateral = width / 2 + rng.uniform(1.8, 3.0)
        position = lane.position(s, lateral)
        heading = lane.heading_at(s) + (0.0 if forward else np.pi)
        script.walker(
            position,
            float(heading),
            speed=rng.uniform(1.0, 1.6),
            distance=rng.uniform(5.0, 15.0),
            start=int(rng.integers(1, 40)),
        )


def left_turner(script: Script, time_to_turn: float, *, yields: bool):
    """An oncoming vehicle on arm 2 that turns left across the ego's straight path (to arm 3).

    It reaches the box ``time_to_turn`` [s] after the scene starts. ``yields``: it gives way to
    the ego as the rules require (a hard negative); otherwise it neither sees nor yields to the
    ego (an unprotected left turn across the ego: the ego must react).
    """
    limit = script.layout.param("speed")
    speed = script.uniform(0.7, 0.9) * limit
    lane = script.road.network.get_lane(incoming(2))
    s = lane.length - speed * time_to_turn
    if s < 0.0:
        raise Rejected("the arm is too short for this timing")
    vehicle = script.vehicle(incoming(2), s, speed, target_speed=limit, lane_change=False)
    vehicle.plan_route_to("o3")
    if not yields:
        vehicle.blind_to = frozenset(vehicle.blind_to | {script.ego})
        script.road.reckless_pairs.add(frozenset((id(script.ego), id(vehicle))))
    return vehicle


def stopped_at_line(script: Script) -> None:
    """A vehicle waiting at the line of arm 1 or 3 (it has the right of way but stays stopped)."""
    arm = 1 if script.rng.random() < 0.5 else 3
    lane = script.road.network.get_lane(incoming(arm))
    vehicle = script.vehicle(
        incoming(arm), lane.length - script.uniform(1.0, 3.0), 0.0, target_speed=0.0, lane_change=False
    )
    vehicle.plan_route_to(f"o{(arm + 2) % 4}")


def populate_intersection(script: Script) -> None:
    """Traffic that shares the intersection without crossing the ego's path, and parked objects.

    Vehicles leave along the exits of arms 1, 2 and 3, one from arm 2 may turn right (away from
    the ego's path), and objects stand on the corners just off the road, metres from passing cars.
    """
    obstacle_class = _obstacle_class()
    rng = script.rng
    limit = script.layout.param("speed")
    width, half = intersection_geometry(script)
    for arm in (1, 2, 3):
        for _ in range(int(rng.integers(0, 3))):
            speed = rng.uniform(0.7, 1.0) * limit
            script.vehicle(
                (f"il{arm}", f"o{arm}", 0),
                rng.uniform(5.0, 80.0),
                speed,
                target_speed=limit,
                lane_change=False,
            ).plan_route_to(f"o{arm}")
    if rng.random() < 0.5:
        speed = rng.uniform(0.6, 0.9) * limit
        script.vehicle(
            incoming(2), rng.uniform(40.0, 90.0), speed, target_speed=limit, lane_change=False
        ).plan_route_to("o1")
    for _ in range(int(rng.integers(1, 4))):
        corner = int(rng.integers(0, 4))
        angle = np.radians(90 * corner)
        local = np.array([half + rng.uniform(-0.5, 1.5), half + rng.uniform(-0.5, 1.5)])
        position = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]) @ local
        obstacle = obstacle_class(script.road, position, heading=float(rng.uniform(0, np.pi)))
        obstacle.LENGTH = obstacle.WIDTH = float(rng.uniform(0.8, 1.6))
        obstacle.diagonal = float(np.hypot(obstacle.LENGTH, obstacle.WIDTH))
        script.road.objects.append(obstacle)


def _obstacle_class():
    from highway_env.vehicle.objects import Obstacle

    return Obstacle


# --- roundabouts ---------------------------------------------------------------------------

RING = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")  # highway-env's ring nodes, in driving order
ENTRY = ("ser", "ses", 0)  # the ego enters from the south
EXITS = {"east": "exr", "north": "nxr", "west": "wxr"}


def ego_at_roundabout(script: Script, time_to_merge: float, exit_node: str | None = None):
    """Place the ego on the south entry so that it reaches the ring after ``time_to_merge`` [s]."""
    network = script.road.network
    speed = script.uniform(8.0, 11.0)
    approach = network.get_lane(ENTRY).length
    to_ring = approach + network.get_lane(("ses", "se", 0)).length
    s = to_ring - speed * time_to_merge
    if s < 0.0:
        raise Rejected("the entry is too short for this timing")
    lane, s = (ENTRY, s) if s < approach else (("ses", "se", 0), s - approach)  # straight or curving part
    ego = script.vehicle(lane, s, speed, target_speed=speed, lane_change=False)
    ego.plan_route_to(exit_node or EXITS[("east", "north", "west")[int(script.rng.integers(0, 3))]])
    return ego


def circulating_vehicle(script: Script, time_to_merge: float, offset: float = 0.0):
    """A vehicle on the ring's outer lane that reaches the south entry's merge point after ``time_to_merge``
    [s] (``offset`` metres further along), then leaves by a random exit."""
    network = script.road.network
    lanes = script.layout.param("lanes")
    speed = script.uniform(8.0, 11.0)
    behind = speed * time_to_merge - offset  # distance back from the merge point along the ring [m]
    node = len(RING)  # walk the ring backwards from "se"
    while True:
        start, end = RING[(node - 1) % len(RING)], RING[node % len(RING)]
        lane_index = (start, end, lanes - 1)
        length = network.get_lane(lane_index).length
        if behind <= length:
            break
        behind -= length
        node -= 1
    vehicle = script.vehicle(lane_index, length - behind, speed, target_speed=speed, lane_change=False)
    vehicle.plan_route_to(EXITS[("east", "north", "west")[int(script.rng.integers(0, 3))]])
    return vehicle


def populate_roundabout(script: Script) -> None:
    """Traffic leaving by the exits and waiting at the other entries, objects on the central island."""
    rng = script.rng
    for exit_lane in (("exs", "exr", 0), ("nxs", "nxr", 0), ("wxs", "wxr", 0)):
        for _ in range(int(rng.integers(0, 2))):
            speed = rng.uniform(11.0, 14.0)  # faster than the ego: it never brakes for them
            script.vehicle(exit_lane, rng.uniform(20.0, 60.0), speed, target_speed=speed, lane_change=False)
    for entry in (("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0)):
        if rng.random() < 0.4:  # far back: it does not reach the ring within the clip's interaction
            script.vehicle(entry, rng.uniform(0.0, 20.0), rng.uniform(3.0, 6.0), lane_change=False)
    radius = script.layout.param("radius")
    obstacle_class = _obstacle_class()
    for _ in range(int(rng.integers(1, 3))):
        angle = rng.uniform(0.0, 2 * np.pi)
        # On the island, far enough inside that no straight-line extrapolation of a car entering or
        # circulating crosses it (the detectors' TTC assumes constant velocity).
        distance = radius - rng.uniform(6.0, 9.0)
        obstacle = obstacle_class(script.road, np.array([np.cos(angle), np.sin(angle)]) * distance)
        obstacle.LENGTH = obstacle.WIDTH = float(rng.uniform(0.8, 1.6))
        obstacle.diagonal = float(np.hypot(obstacle.LENGTH, obstacle.WIDTH))
        script.road.objects.append(obstacle)
