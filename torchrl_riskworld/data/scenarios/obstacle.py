"""Obstacle scenarios: static objects in the ego's path force a stop or a lane change.

Recipes put a cluster of one to three objects (cones, a barrier, debris) in the ego's lane ahead,
on highways, on the main road of merges, on the approach to an intersection and on a roundabout
entry; the ego's IDM treats them as a stopped leader. On highways and merges half of the scenes
leave the lanes beside the obstacle free and MOBIL changes lane to pass it once the ego is close;
in the others the ego keeps its lane and stops. Every object of the cluster that lies
in the ego's lane is annotated, the one the ego reaches first listed first (RiskBench lists 1-6
ids). Annotation: [a, b] from the first frame the box TTC to it falls below ``obstacle_ttc`` to
the last frame before the ego has passed it (the clip's end if it never does).
"""

from __future__ import annotations

import math

import torch

from torchrl_riskworld.data.labels import (
    DetectorThresholds,
    first_contact,
    interaction_frames,
    obstacle_interval,
)
from torchrl_riskworld.data.scenarios.interactive import clip_window
from torchrl_riskworld.data.scenarios.script import Event, Rejected, Script
from torchrl_riskworld.data.scenarios.traffic import (
    ego_at_intersection,
    ego_at_roundabout,
    main_lanes,
    populate,
    populate_intersection,
    populate_roundabout,
    shoulder_objects,
)

NUM_FRAMES = 240


def _cluster(script: Script, lane, s: float) -> None:
    rng = script.rng
    count = int(rng.integers(1, 4))
    for index in range(count):
        lateral = rng.uniform(-1.0, 1.0) if count > 1 else rng.uniform(-0.5, 0.5)
        script.risk.append(script.obstacle(lane, s + index * rng.uniform(1.5, 4.0), lateral,
                                           size=rng.uniform(1.0, 2.2)))  # fmt: skip


def _escape_lanes(script: Script, lanes, ego_lane, ego_s: float, distance: float) -> list:
    """The stretches :func:`populate` keeps clear so that the ego can pass the obstacle; [] when it must stop.

    Half of the clips free the lanes beside the ego's around the obstacle, one of them (the escape
    lane) wholly, so that the ego neither waits for a follower there nor meets a leader; the ego
    keeps its lane until it is 25-50 m from the obstacle, then MOBIL changes lane and passes it (a
    driver does not swerve 150 m before a cone, and IDM's gap term would make MOBIL do so). In the
    others the ego keeps its lane and stops behind it. Either way the obstacle is the only thing the
    ego reacts to: a lane change that waits for a gap would make the traffic beside it part of the
    conflict.
    """
    ego = script.ego
    ego.enable_lane_change = False
    neighbours = [lane for lane in lanes if abs(lane[2] - ego_lane[2]) == 1]
    if not neighbours or script.rng.random() < 0.5:
        return []
    escape = neighbours[int(script.rng.integers(0, len(neighbours)))]
    own_lane, obstacle_s, decide_at = ego.lane, ego_s + distance, script.uniform(25.0, 50.0)

    def close() -> bool:
        return obstacle_s - own_lane.local_coordinates(ego.position)[0] < decide_at

    def pass_it() -> None:
        ego.enable_lane_change = True

    script.when(close, pass_it)
    # The escape lane is empty behind the ego too: a faster follower there would make MOBIL wait for it.
    return [(lane, -math.inf, None) if lane == escape else (lane, ego_s - 40.0, ego_s + distance + 40.0)
            for lane in neighbours]  # fmt: skip


def highway(script: Script) -> None:
    rng = script.rng
    lanes = main_lanes(script)
    ego_lane = lanes[int(rng.integers(0, len(lanes)))]
    ego_s, ego_speed = 300.0, script.uniform(20.0, 27.0)
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed + script.uniform(0.0, 2.0))
    distance = script.uniform(130.0, 180.0)  # enters the 50 m radius after 3-5 s
    _cluster(script, ego_lane, ego_s + distance)
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=distance + 60.0,
             keep_clear=_escape_lanes(script, lanes, ego_lane, ego_s, distance))  # fmt: skip
    shoulder_objects(script, ego_s)


def merge(script: Script) -> None:
    rng = script.rng
    lanes = main_lanes(script)
    ego_lane = lanes[int(rng.integers(0, len(lanes)))]
    ego_s, ego_speed = script.uniform(10.0, 40.0), script.uniform(18.0, 25.0)
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed)
    distance = script.uniform(110.0, 160.0)
    _cluster(script, ego_lane, ego_s + distance)
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=distance + 60.0,
             keep_clear=_escape_lanes(script, lanes, ego_lane, ego_s, distance))  # fmt: skip
    shoulder_objects(script, ego_s)


def intersection(script: Script) -> None:
    # Debris on the ego's approach: one lane each way, so the ego stops behind it.
    from torchrl_riskworld.data.scenarios.traffic import incoming

    script.ego, speed = ego_at_intersection(script, script.uniform(6.0, 8.0), crossing_arm=1)
    s = script.ego.lane.local_coordinates(script.ego.position)[0]
    _cluster(script, incoming(0), min(s + script.uniform(60.0, 90.0), 98.0))
    populate_intersection(script)


def roundabout(script: Script) -> None:
    # Debris on the entry: the ego stops behind it.
    from torchrl_riskworld.data.scenarios.traffic import ENTRY

    script.ego = ego_at_roundabout(script, script.uniform(7.0, 9.0))
    s = script.ego.lane.local_coordinates(script.ego.position)[0]
    _cluster(script, ENTRY, min(s + script.uniform(50.0, 70.0), script.road.network.get_lane(ENTRY).length - 2.0))
    populate_roundabout(script)


RECIPES = {"highway": highway, "merge": merge, "intersection": intersection, "roundabout": roundabout}


def annotate(full, script: Script, actor_slots: list[int], ttc: torch.Tensor,
             thresholds: DetectorThresholds) -> Event:  # fmt: skip
    """Check that the ego reacted to the obstacle without touching anything; order the obstacle ids."""
    if (first_contact(full) >= 0).any():
        raise Rejected("a collision happened")
    # The obstacle the ego reaches first is the main risk actor.
    reach = [float(ttc[:, slot].min()) for slot in actor_slots]
    order = sorted(range(len(actor_slots)), key=lambda i: reach[i])
    slots = [actor_slots[i] for i in order]
    risk_objects = [script.risk[i] for i in order]
    main = slots[0]
    interval = obstacle_interval(full, main, ttc[:, main], thresholds)
    if interval is None:
        raise Rejected("the ego never approached the obstacle")
    others = [m for m in range(ttc.shape[1]) if m not in slots]
    if others and interaction_frames(full, ttc, thresholds)[:, others].any():
        raise Rejected("another actor interacted with the ego")
    a, b = interval
    critical = a + int(torch.argmin(ttc[a : b + 1, main]))
    return Event(risk_objects, interval, critical, clip_window(full.batch_size[0], a, b, script.rng))
