"""Non-interactive scenarios: normal driving, with hard negatives on purpose and no risk object.

The same traffic, trucks, motorcycles, parked cars and kerb pedestrians as the other types, plus a
family of look-alikes that are not a cause: on highways a *leader braking mildly*, a cut-in that is
*aborted*, a vehicle *overtaking close* beside the ego, or plain *cruising*; on merges a ramp vehicle
merging well ahead; at intersections an oncoming *left turn that yields* to the ego, a vehicle
*stopped at the line*, cross traffic that comes *late*; at roundabouts circulating traffic well past
the entry. A scene is accepted only when no actor changed the ego's behaviour materially: replayed
perceiving nothing, the ego drives the same (:func:`annotate`).
"""

from __future__ import annotations

from torchrl_riskworld.data.labels import CausalThresholds, EgoTrack, first_contact
from torchrl_riskworld.data.scenarios.causal import Replay, confirm_no_other_cause
from torchrl_riskworld.data.scenarios.script import Event, Rejected, Script
from torchrl_riskworld.data.scenarios.traffic import (
    aborted_cut_in,
    braking_leader,
    circulating_vehicle,
    crossing_vehicle,
    ego_at_intersection,
    ego_at_roundabout,
    kerb_walkers,
    left_turner,
    main_lanes,
    populate,
    populate_intersection,
    populate_roundabout,
    shoulder_objects,
    stopped_at_line,
)

NUM_FRAMES = 180
#: No negative family is held out (``test_novel`` non-interactive scenes differ in their highway speeds).
HELD_OUT = frozenset()
START = 20  # the first second lets the traffic settle [frames]
LENGTH = 160  # [frames]


def highway(script: Script) -> None:
    rng = script.rng
    lanes = main_lanes(script)
    ego_index = int(rng.integers(0, len(lanes)))
    ego_lane, ego_s, ego_speed = lanes[ego_index], 300.0, script.draw((20.0, 28.0), (28.0, 32.0))
    target = ego_speed + script.uniform(0.0, 2.0)
    # The ego keeps its lane: a lane change for slower traffic would make that traffic a cause.
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=target, lane_change=False)
    neighbours = [lane for lane in lanes if abs(lane[2] - ego_index) == 1]
    family = script.choose(
        {"cruise": 0.3, "mild_braking_leader": 0.25, "aborted_cut_in": 0.25, "close_overtake": 0.2}
        if neighbours
        else {"cruise": 0.5, "mild_braking_leader": 0.5}
    )
    # The ego's lane is empty ahead but for a leader of the family's that stays faster than the ego wants to
    # drive.
    leader_s, keep_clear = ego_s + script.uniform(35.0, 70.0), []
    if (
        family == "mild_braking_leader"
    ):  # it slows a little, staying faster than the ego: the ego need not react
        leader_speed = target + script.uniform(2.0, 4.0)
        braking_leader(
            script,
            ego_lane,
            leader_s,
            leader_speed,
            target_speed=target + script.uniform(0.5, 1.5),
            deceleration=script.uniform(1.0, 2.0),
            trigger=int(rng.integers(40, 120)),
        )
    elif family == "aborted_cut_in":
        lane = neighbours[int(rng.integers(0, len(neighbours)))]
        keep_clear = [(lane, ego_s - 10.0, ego_s + 100.0)]
        aborted_cut_in(
            script,
            lane,
            ego_s,
            ego_speed,
            trigger=int(rng.integers(30, 120)),
            abort_after=int(rng.integers(3, 8)),
        )
    elif family == "close_overtake":  # a faster vehicle from behind passes in the next lane
        lane = neighbours[int(rng.integers(0, len(neighbours)))]
        keep_clear = [(lane, ego_s - 40.0, ego_s + 30.0)]
        script.vehicle(
            lane, ego_s - script.uniform(20.0, 35.0), ego_speed + script.uniform(5.0, 9.0), lane_change=False
        )
    elif rng.random() < 0.6:  # cruising behind a leader at a comfortable distance, a little faster
        script.vehicle(ego_lane, leader_s, target + script.uniform(0.5, 3.0), lane_change=False)
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=None, keep_clear=keep_clear)
    shoulder_objects(script, ego_s)


def merge(script: Script) -> None:
    script.choose({"merge_far": 1.0})
    layout = script.layout
    lanes = main_lanes(script)
    ego_lane = lanes[int(script.rng.integers(0, len(lanes)))]
    ego_s, ego_speed = script.uniform(10.0, 40.0), script.uniform(18.0, 25.0)
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed)
    merge_start = layout.param("before") + layout.param("converge")
    ramp_speed = script.uniform(18.0, 24.0)
    time_to_merge = (merge_start - ego_s) / ego_speed
    # Well ahead of the ego: it merges 40-60 m in front.
    ramp_s = layout.param("before") + script.uniform(40.0, 60.0) - ramp_speed * time_to_merge
    if ramp_s >= 5.0:
        script.vehicle(("j", "k", 0), ramp_s, ramp_speed, target_speed=ramp_speed)
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=merge_start - ego_s + 60.0)
    shoulder_objects(script, ego_s)


def intersection(script: Script) -> None:
    family = script.choose(
        {"through": 0.3, "yielding_left_turn": 0.3, "stopped_at_line": 0.2, "late_cross_traffic": 0.2}
    )
    time_to_crossing = script.uniform(3.0, 5.0)
    exit_arm = (
        int(script.rng.choice([1, 2, 3])) if family in ("through", "stopped_at_line") else 2
    )  # it may turn
    script.ego, _ = ego_at_intersection(script, time_to_crossing, crossing_arm=1, exit_arm=exit_arm)
    if family == "yielding_left_turn":  # it arrives with the ego and gives way, as the rules require
        left_turner(script, time_to_crossing + script.uniform(-0.5, 0.5), yields=True)
    elif family == "stopped_at_line":
        stopped_at_line(script)
    elif family == "late_cross_traffic":  # cross traffic comes well after the ego
        arm = 1 if script.rng.random() < 0.5 else 3
        try:
            crossing_vehicle(script, arm, time_to_crossing + script.uniform(3.5, 6.0))
        except Rejected:  # it would start beyond the arm: no cross traffic then
            script.family = "through"
    populate_intersection(script)
    kerb_walkers(script, (1, 4))


def roundabout(script: Script) -> None:
    # The ego enters an empty stretch of ring; circulating traffic, if any, is well past its entry.
    family = script.choose({"ring_far": 0.6, "empty_ring": 0.4})
    time_to_merge = script.uniform(3.0, 5.0)
    script.ego = ego_at_roundabout(script, time_to_merge)
    if family == "ring_far":
        circulating_vehicle(script, time_to_merge, offset=script.uniform(35.0, 60.0))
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
    """Accept the scene only if no actor changed what the ego did: replayed perceiving nothing,
    the ego drives the same (not materially differently) and hits nothing, over the clip."""
    first, last = script.clip_window or (START, min(full.batch_size[0] - 1, START + LENGTH - 1))
    if (first_contact(full) >= 0).any():
        raise Rejected("a collision happened")
    confirm_no_other_cause(factual, replay, thresholds, perceive="nothing", until=last)
    return Event([], None, None, (first, last))
