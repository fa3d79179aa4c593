"""Collision scenarios: the ego hits an actor.

Recipes make a driver miss an actor, as a distracted human would (the IDM's view skips it). Families:
on highways a *reckless cut-in* (car, truck or motorcycle) and an unseen *braking leader*; on merges a
ramp vehicle that merges into the ego while neither sees the other; at intersections a *crossing*
vehicle that neither sees nor yields to the ego, a *pedestrian* the ego does not see on the crosswalk,
and (held out for ``test_novel``) a *left turn* across the ego; at roundabouts an unseen circulating
vehicle. Annotation: a = b = the impact frame, the first frame at which the two boxes overlap or will
within the step. The clip starts 3–4 s before the impact and ends 0.5–1 s after it, since RiskBench
counts the collision actor as positive throughout.
"""

from __future__ import annotations

from torchrl_riskworld.data.labels import CausalThresholds, EgoTrack, first_contact
from torchrl_riskworld.data.scenarios.causal import Replay, confirm_no_other_cause
from torchrl_riskworld.data.scenarios.interactive import ramp_placement, risk_kind
from torchrl_riskworld.data.scenarios.script import Event, Rejected, Script
from torchrl_riskworld.data.scenarios.traffic import (
    braking_leader,
    circulating_vehicle,
    crossing_vehicle,
    crossing_walker,
    cut_in,
    ego_at_intersection,
    ego_at_roundabout,
    highway_ego_start,
    kerb_walkers,
    left_turner,
    main_lanes,
    populate,
    populate_intersection,
    populate_roundabout,
    shoulder_objects,
)

NUM_FRAMES = 200
#: Manoeuvre families held out of train / val / test: only ``test_novel`` scenes draw them.
HELD_OUT = frozenset({"left_turn_collision"})
#: Intersection families (name -> weight): for train / val / test scenes, and for ``test_novel`` ones.
INTERSECTION_FAMILIES = {"crossing_collision": 0.6, "pedestrian_collision": 0.4}
INTERSECTION_NOVEL = {"left_turn_collision": 0.6, "crossing_collision": 0.4}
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
    lanes, ego_index, ego_lane, ego_s, ego_speed = highway_ego_start(script)
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed + script.uniform(0.0, 2.0))
    trigger = int(rng.integers(30, 70))
    neighbours = [lane for lane in lanes if abs(lane[2] - ego_index) == 1]
    family = script.choose(
        {"reckless_cut_in": 0.5, "unseen_braking_leader": 0.5}
        if neighbours
        else {"unseen_braking_leader": 1.0}
    )
    kind = risk_kind(script)
    if family == "reckless_cut_in":
        relative = script.draw((-10.0, -6.0), (-14.0, -10.0))
        gap = script.uniform(-1.0, 4.0) - relative * trigger / 20  # bumper to bumper [m]
        lane = neighbours[int(rng.integers(0, len(neighbours)))]
        actor, keep_clear = cut_in(
            script, lane, ego_s, ego_speed, relative=relative, gap=gap, trigger=trigger, kind=kind
        )
    else:
        actor = braking_leader(
            script,
            ego_lane,
            ego_s + script.uniform(18.0, 30.0),
            ego_speed,
            target_speed=script.uniform(0.0, 8.0),
            deceleration=script.draw((5.0, 7.0), (7.0, 9.0)),
            trigger=trigger,
            kind=kind,
        )
        keep_clear = []
    _blind(script.ego, actor)
    script.ego.enable_lane_change = False  # a distracted driver does not swerve either
    script.risk.append(actor)
    # Nothing else ahead in the ego's lane: a leader it follows would be a second cause.
    populate(script, ego_lane, ego_s, ego_speed, keep_clear=keep_clear, clear_ahead=None)
    shoulder_objects(script, ego_s)


def merge(script: Script) -> None:
    script.choose({"merge_collision": 1.0})
    lanes = main_lanes(script)
    ego_lane, ego_speed = lanes[-1], script.uniform(20.0, 26.0)
    ramp_speed = ego_speed + script.uniform(-1.0, 1.0)
    ego_s, ramp_lane, ramp_s = ramp_placement(script, ego_speed, ramp_speed, lead=script.uniform(-2.0, 4.0))
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed, lane_change=False)
    actor = script.vehicle(ramp_lane, ramp_s, ramp_speed, target_speed=ramp_speed, kind=risk_kind(script))
    _blind(script.ego, actor)
    _blind(actor, script.ego)
    script.risk.append(actor)
    merge_start = script.layout.param("before") + script.layout.param("converge")
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=merge_start - ego_s + 40.0)
    shoulder_objects(script, ego_s)


def intersection(script: Script) -> None:
    family = script.choose(INTERSECTION_FAMILIES, INTERSECTION_NOVEL)
    arm = 1 if script.rng.random() < 0.5 else 3
    time_to_crossing = script.draw((3.0, 5.0), (2.2, 3.0))
    script.ego, ego_speed = ego_at_intersection(script, time_to_crossing, arm)
    if family == "crossing_collision":  # neither driver sees the other and neither yields
        actor = crossing_vehicle(script, arm, time_to_crossing, offset=script.uniform(-1.5, 1.5))
        _blind(actor, script.ego)
    elif family == "left_turn_collision":
        actor = left_turner(script, time_to_crossing - script.uniform(0.0, 0.6), yields=False)
    else:  # the ego does not see a pedestrian stepping onto the crosswalk
        actor = crossing_walker(script, script.uniform(-0.3, 0.4), ego_speed=ego_speed)
    _blind(script.ego, actor)
    if family != "pedestrian_collision":
        script.road.reckless_pairs.add(frozenset((id(script.ego), id(actor))))
    script.risk.append(actor)
    populate_intersection(script)
    kerb_walkers(script)


def roundabout(script: Script) -> None:
    # The ego enters without seeing a circulating vehicle, which does not see it either.
    script.choose({"roundabout_collision": 1.0})
    time_to_merge = script.uniform(3.0, 5.0)
    script.ego = ego_at_roundabout(script, time_to_merge)
    actor = circulating_vehicle(script, time_to_merge, offset=script.uniform(-1.0, 2.0))
    _blind(script.ego, actor)
    _blind(actor, script.ego)
    script.road.reckless_pairs.add(frozenset((id(script.ego), id(actor))))
    script.risk.append(actor)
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
    """Check that the ego hit the scripted actor first and nothing else shaped its drive; window around the
    impact.

    The ego already misses the risk actor; replayed perceiving nothing at all, it must drive the same
    up to the impact, else another actor changed its behaviour (the labels would be incomplete).
    """
    main = actor_slots[0]
    contact = first_contact(full)
    impact = int(contact[main])
    if impact < 0:
        raise Rejected("no collision with the scripted actor")
    others = [m for m in range(contact.shape[0]) if m != main]
    if others and (contact[others] >= 0).any():
        raise Rejected("the ego touched another actor")
    first = max(0, impact - int(script.rng.integers(*PRE_IMPACT)))
    confirm_no_other_cause(
        factual, replay, thresholds, perceive="nothing", until=impact, risk_may_be_hit=True
    )
    last = min(full.batch_size[0] - 1, impact + int(script.rng.integers(*POST_IMPACT)))
    return Event(script.risk, (impact, impact), impact, (first, last))
