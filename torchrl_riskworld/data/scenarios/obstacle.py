"""Obstacle scenarios: something static in the ego's path forces a stop or a lane change.

Families: a *cone* cluster of one to three objects in the ego's lane, the same *partly blocking* the
lane from one side, on highways, merges, intersection approaches and roundabout entries (*debris
on the curve* there), and (held out for ``test_novel``) a *stopped vehicle* in the lane. On highways
and merges half of the scenes leave the lanes beside the obstacle free and MOBIL changes lane to
pass it once the ego is close; in the others the ego keeps its lane and stops. Every object of the
cluster is annotated, the one the ego reaches first listed first (RiskBench lists 1-6 ids). Labels
come from the cause; the critical point is the window's end, as in RiskBench (:func:`annotate`).
"""

from __future__ import annotations

import math

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.labels import CausalThresholds, EgoTrack, first_contact, reaction_window
from torchrl_riskworld.data.scenarios.causal import Replay, confirm_cause, confirm_no_other_cause
from torchrl_riskworld.data.scenarios.interactive import clip_window
from torchrl_riskworld.data.scenarios.script import Event, Rejected, Script
from torchrl_riskworld.data.scenarios.traffic import (
    ENTRY,
    ego_at_intersection,
    ego_at_roundabout,
    incoming,
    kerb_walkers,
    main_lanes,
    populate,
    populate_intersection,
    populate_roundabout,
    shoulder_objects,
)

NUM_FRAMES = 240
#: Manoeuvre families held out of train / val / test: only ``test_novel`` scenes draw them.
HELD_OUT = frozenset({"stopped_vehicle"})
#: Highway and merge families (name -> weight): for train / val / test scenes, and for ``test_novel`` ones.
IN_LANE_FAMILIES = {"cones": 0.6, "partly_blocking": 0.4}
IN_LANE_NOVEL = {"stopped_vehicle": 0.6, "cones": 0.4}


def _cluster(script: Script, lane, s: float, *, side: float = 0.0) -> None:
    """One to three objects around ``s`` on ``lane``; ``side`` (±1) pushes them to that edge of the lane."""
    rng = script.rng
    count = int(rng.integers(1, 4))
    for index in range(count):
        lateral = rng.uniform(-1.0, 1.0) if count > 1 else rng.uniform(-0.5, 0.5)
        if side:
            lateral = side * rng.uniform(0.8, 1.5)
        script.risk.append(
            script.obstacle(lane, s + index * rng.uniform(1.5, 4.0), lateral, size=rng.uniform(1.0, 2.2))
        )


def _in_lane(script: Script, lane, s: float) -> None:
    """The scene's family of obstacle at ``s`` on ``lane``: cones, partly blocking cones or a stopped
    vehicle."""
    family = script.choose(IN_LANE_FAMILIES, IN_LANE_NOVEL)
    if family == "stopped_vehicle":
        kind = "truck" if script.rng.random() < 0.3 else "car"
        script.risk.append(script.vehicle(lane, s, 0.0, target_speed=0.0, lane_change=False, kind=kind))
    else:
        _cluster(script, lane, s, side=0.0 if family == "cones" else float(script.rng.choice([-1.0, 1.0])))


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
    return [
        (lane, -math.inf, None) if lane == escape else (lane, ego_s - 40.0, ego_s + distance + 40.0)
        for lane in neighbours
    ]


def highway(script: Script) -> None:
    rng = script.rng
    lanes = main_lanes(script)
    ego_lane = lanes[int(rng.integers(0, len(lanes)))]
    ego_s, ego_speed = 300.0, script.draw((20.0, 27.0), (27.0, 32.0))
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed + script.uniform(0.0, 2.0))
    distance = script.draw((130.0, 180.0), (100.0, 130.0))  # enters the 50 m radius after 3-5 s
    _in_lane(script, ego_lane, ego_s + distance)
    populate(
        script,
        ego_lane,
        ego_s,
        ego_speed,
        clear_ahead=distance + 60.0,
        keep_clear=_escape_lanes(script, lanes, ego_lane, ego_s, distance),
    )
    shoulder_objects(script, ego_s)


def merge(script: Script) -> None:
    rng = script.rng
    lanes = main_lanes(script)
    ego_lane = lanes[int(rng.integers(0, len(lanes)))]
    ego_s, ego_speed = script.uniform(10.0, 40.0), script.draw((18.0, 25.0), (25.0, 29.0))
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed)
    distance = script.draw((110.0, 160.0), (90.0, 110.0))
    _in_lane(script, ego_lane, ego_s + distance)
    populate(
        script,
        ego_lane,
        ego_s,
        ego_speed,
        clear_ahead=distance + 60.0,
        keep_clear=_escape_lanes(script, lanes, ego_lane, ego_s, distance),
    )
    shoulder_objects(script, ego_s)


def intersection(script: Script) -> None:
    # Debris on the ego's approach: one lane each way, so the ego stops behind it.
    script.choose({"debris_approach": 1.0})
    script.ego, speed = ego_at_intersection(script, script.uniform(6.0, 8.0), crossing_arm=1)
    s = script.ego.lane.local_coordinates(script.ego.position)[0]
    _cluster(script, incoming(0), min(s + script.uniform(60.0, 90.0), 98.0))
    populate_intersection(script)
    kerb_walkers(script)


def roundabout(script: Script) -> None:
    # Debris on the entry, on its straight or its curving part: the ego stops behind it.
    script.choose({"debris_curve": 0.5, "debris_approach": 0.5})
    script.ego = ego_at_roundabout(script, script.uniform(7.0, 9.0))
    s = script.ego.lane.local_coordinates(script.ego.position)[0]
    network = script.road.network
    if script.family == "debris_curve" and script.ego.lane_index == ENTRY:
        curve = network.get_lane(("ses", "se", 0))
        _cluster(script, ("ses", "se", 0), script.uniform(0.3, 0.6) * curve.length)
    else:
        script.family = "debris_approach"
        _cluster(
            script,
            script.ego.lane_index,
            min(s + script.uniform(50.0, 70.0), network.get_lane(script.ego.lane_index).length - 2.0),
        )
    populate_roundabout(script)


RECIPES = {"highway": highway, "merge": merge, "intersection": intersection, "roundabout": roundabout}


def annotate(
    full,
    script: Script,
    actor_slots: list[int],
    factual: EgoTrack,
    replay: Replay,
    thresholds: CausalThresholds,
) -> Event:
    """Confirm the obstacle as the cause; [a, b] is the ego's reaction to it, the critical point b.

    The reaction is looked for from the scene's onset (0 for a static obstacle; t_d for a look-alike
    scene, whose clip is the window drawn from t_d, ``script.clip_window``). Rejects the scene on a
    collision, when hiding the obstacle changes nothing material, when the ego never reacts (or reacts only
    after a look-alike clip's end), or when another actor changed the ego's behaviour within the clip.
    """
    if (first_contact(full) >= 0).any():
        raise Rejected("a collision happened")
    order = sorted(range(len(actor_slots)), key=lambda i: _reached_at(full, actor_slots[i]))
    risk_objects = [script.risk[i] for i in order]
    counterfactual = confirm_cause(factual, replay, thresholds)
    window = reaction_window(factual, counterfactual, thresholds, onset=script.onset)
    if window is None:
        raise Rejected("the ego never reacted to the obstacle")
    clip = script.clip_window or clip_window(full.batch_size[0], *window, script.rng)
    if script.clip_window is not None and window[0] > clip[1]:  # a look-alike window is drawn from t_d
        raise Rejected("the ego's reaction falls after the clip's end")
    confirm_no_other_cause(factual, replay, thresholds, perceive="risk", until=clip[1])
    return Event(risk_objects, window, window[1], clip)


def _reached_at(full, slot: int) -> float:
    # How far the object is from where the ego starts, where the object is first recorded [m]: the
    # ego reaches the nearest one first.
    first = int(torch.nonzero(full.get(keys.CLIP_ACTOR_PRESENT)[:, slot])[0])
    return float((full.get(keys.CLIP_ACTOR_XY)[first, slot] - full.get(keys.CLIP_EGO_XY)[0]).norm())
