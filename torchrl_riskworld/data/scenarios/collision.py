"""Collision scenarios: the ego hits an actor.

Recipes make a driver miss an actor, as a distracted human would (the IDM's view skips it):
on highways a *reckless cut-in* at a small gap or a *braking leader* the ego does not see; on
merges a ramp vehicle that merges into the ego while neither sees the other; at intersections a
crossing vehicle that neither sees nor yields to the ego (nor the ego to it). Annotation:
a = b = the impact frame, the first frame at which the two boxes overlap or will within the
step (one frame before highway-env's ``crashed`` flag). The clip starts 3–4 s before the impact
and ends 0.5–1 s after it, since RiskBench counts the collision actor as positive throughout.
"""

from __future__ import annotations

import torch

from torchrl_riskworld.data.labels import DetectorThresholds, first_contact, interaction_frames
from torchrl_riskworld.data.scenarios.interactive import ramp_placement
from torchrl_riskworld.data.scenarios.script import Event, Rejected, Script
from torchrl_riskworld.data.scenarios.traffic import (
    braking_leader,
    circulating_vehicle,
    crossing_vehicle,
    cut_in,
    ego_at_intersection,
    ego_at_roundabout,
    main_lanes,
    populate,
    populate_intersection,
    populate_roundabout,
    shoulder_objects,
)

NUM_FRAMES = 200
PRE_IMPACT = (60, 81)  # frames kept before the impact: 3-4 s
POST_IMPACT = (10, 21)  # frames kept after it: 0.5-1 s


def stop_when(sim) -> bool:
    """Stop the simulation once the post-impact second has been recorded."""
    if sim.ego.crashed and getattr(sim, "crash_frame", None) is None:
        sim.crash_frame = sim.frame
    return sim.ego.crashed and sim.frame - sim.crash_frame >= POST_IMPACT[1] + 5


def _blind(vehicle, *others) -> None:
    vehicle.blind_to = frozenset(vehicle.blind_to | set(others))


def highway(script: Script) -> None:
    rng = script.rng
    lanes = main_lanes(script)
    ego_index = int(rng.integers(0, len(lanes)))
    ego_lane, ego_s, ego_speed = lanes[ego_index], 300.0, script.uniform(22.0, 28.0)
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed + script.uniform(0.0, 2.0))
    trigger = int(rng.integers(30, 70))
    neighbours = [lane for lane in lanes if abs(lane[2] - ego_index) == 1]
    if rng.random() < 0.5 and neighbours:  # a reckless cut-in
        relative = script.uniform(-10.0, -6.0)
        gap = script.uniform(4.0, 9.0) - relative * trigger / 20
        lane = neighbours[int(rng.integers(0, len(neighbours)))]
        actor, keep_clear = cut_in(script, lane, ego_s, ego_speed, relative=relative, gap=gap, trigger=trigger)
    else:  # a braking leader
        actor = braking_leader(script, ego_lane, ego_s + script.uniform(18.0, 30.0), ego_speed,
                               target_speed=script.uniform(0.0, 8.0), deceleration=script.uniform(5.0, 7.0),
                               trigger=trigger)  # fmt: skip
        keep_clear = []
    _blind(script.ego, actor)
    script.ego.enable_lane_change = False  # a distracted driver does not swerve either
    script.risk.append(actor)
    populate(script, ego_lane, ego_s, ego_speed, keep_clear=keep_clear, clear_ahead=40.0)
    shoulder_objects(script, ego_s)


def merge(script: Script) -> None:
    lanes = main_lanes(script)
    ego_lane, ego_speed = lanes[-1], script.uniform(20.0, 26.0)
    ramp_speed = ego_speed + script.uniform(-1.0, 1.0)
    ego_s, ramp_lane, ramp_s = ramp_placement(script, ego_speed, ramp_speed, lead=script.uniform(-2.0, 4.0))
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed, lane_change=False)
    actor = script.vehicle(ramp_lane, ramp_s, ramp_speed, target_speed=ramp_speed)
    _blind(script.ego, actor)
    _blind(actor, script.ego)
    script.risk.append(actor)
    merge_start = script.layout.param("before") + script.layout.param("converge")
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=merge_start - ego_s + 40.0)
    shoulder_objects(script, ego_s)


def intersection(script: Script) -> None:
    # Neither driver sees the other and neither yields: they meet where their paths cross.
    arm = 1 if script.rng.random() < 0.5 else 3
    time_to_crossing = script.uniform(3.0, 5.0)
    script.ego, _ = ego_at_intersection(script, time_to_crossing, arm)
    actor = crossing_vehicle(script, arm, time_to_crossing, offset=script.uniform(-1.5, 1.5))
    _blind(script.ego, actor)
    _blind(actor, script.ego)
    script.road.reckless_pairs.add(frozenset((id(script.ego), id(actor))))
    script.risk.append(actor)
    populate_intersection(script)


def roundabout(script: Script) -> None:
    # The ego enters without seeing a circulating vehicle, which does not see it either.
    time_to_merge = script.uniform(3.0, 5.0)
    script.ego = ego_at_roundabout(script, time_to_merge)
    actor = circulating_vehicle(script, time_to_merge, offset=script.uniform(-1.0, 2.0))
    _blind(script.ego, actor)
    _blind(actor, script.ego)
    script.road.reckless_pairs.add(frozenset((id(script.ego), id(actor))))
    script.risk.append(actor)
    populate_roundabout(script)


RECIPES = {"highway": highway, "merge": merge, "intersection": intersection, "roundabout": roundabout}


def annotate(full, script: Script, actor_slots: list[int], ttc: torch.Tensor,
             thresholds: DetectorThresholds) -> Event:  # fmt: skip
    """Check that the ego hit the scripted actor first and no one else interfered; window around the impact."""
    main = actor_slots[0]
    contact = first_contact(full)
    impact = int(contact[main])
    if impact < 0:
        raise Rejected("no collision with the scripted actor")
    others = [m for m in range(contact.shape[0]) if m != main]
    if others and (contact[others] >= 0).any():
        raise Rejected("the ego touched another actor")
    first = max(0, impact - int(script.rng.integers(*PRE_IMPACT)))
    if others and interaction_frames(full, ttc, thresholds)[first : impact + 1, others].any():
        raise Rejected("another actor interacted with the ego before the impact")
    last = min(full.batch_size[0] - 1, impact + int(script.rng.integers(*POST_IMPACT)))
    return Event(script.risk, (impact, impact), impact, (first, last))
