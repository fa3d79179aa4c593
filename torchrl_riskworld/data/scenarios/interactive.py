"""Interactive scenarios: an actor the ego must yield or brake for, without a collision.

Recipes: on highways a *cut-in* at a small gap from an adjacent lane or a *braking leader*; on
merges a vehicle *merging* from the ramp just ahead of the ego; at intersections a vehicle with
the right of way *crossing* the ego's path as it arrives. Annotation: [a, b] is the
interaction, the longest stretch in which the actor interacts with the ego
(:func:`~torchrl_riskworld.data.labels.interaction_frames`: a box TTC below ``interaction_ttc``,
or the ego braking for it as its leader); the critical frame is where that TTC is smallest, or
the ego's hardest braking when the TTC never falls below the threshold.
"""

from __future__ import annotations

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.labels import (
    DetectorThresholds,
    first_contact,
    interaction_frames,
    interaction_interval,
)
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

NUM_FRAMES = 220  # 11 s simulated; the clip keeps up to 8 s of it
PRE_EVENT = (60, 100)  # frames kept before a [frames]
POST_EVENT = (20, 40)  # frames kept after b [frames]
MAX_LENGTH = 160  # [frames]


def highway(script: Script) -> None:
    rng = script.rng
    lanes = main_lanes(script)
    ego_index = int(rng.integers(0, len(lanes)))
    ego_lane, ego_s, ego_speed = lanes[ego_index], 300.0, script.uniform(22.0, 28.0)
    # Cruising: the ego keeps its speed and lane until the actor makes it react.
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed, lane_change=False)
    trigger = int(rng.integers(40, 90))
    neighbours = [lane for lane in lanes if abs(lane[2] - ego_index) == 1]
    if rng.random() < 0.6 and neighbours:
        # Cut-in: a slower vehicle alongside-ahead moves into the ego's lane at a small gap.
        relative = script.uniform(-3.5, -1.0)
        # Centre gap at the trigger: bumpers 3-5 s apart at the closing speed (the lane change itself takes
        # about 2 s); the ego closes in until the trigger.
        gap = 5.0 - relative * script.uniform(3.0, 5.0) - relative * trigger / 20
        lane = neighbours[int(rng.integers(0, len(neighbours)))]
        actor, keep_clear = cut_in(script, lane, ego_s, ego_speed, relative=relative, gap=gap, trigger=trigger)
        # Nothing else ahead in the ego's lane: the cut-in vehicle is the only one it reacts to.
        clear_ahead = None
    else:
        # Braking leader: the vehicle ahead brakes hard to a low speed.
        actor = braking_leader(script, ego_lane, ego_s + script.uniform(18.0, 28.0), ego_speed,
                               target_speed=script.uniform(3.0, 10.0), deceleration=script.uniform(4.0, 6.0),
                               trigger=trigger)  # fmt: skip
        # Traffic beyond the leader is hidden from the ego's IDM by the leader itself.
        keep_clear, clear_ahead = [], 45.0
    script.risk.append(actor)
    populate(script, ego_lane, ego_s, ego_speed, keep_clear=keep_clear, clear_ahead=clear_ahead)
    shoulder_objects(script, ego_s)


def merge(script: Script) -> None:
    lanes = main_lanes(script)
    ego_lane = lanes[-1]  # the lane the ramp merges into
    ego_speed = script.uniform(20.0, 26.0)
    ramp_speed = ego_speed - script.uniform(0.0, 2.0)
    # The merging vehicle reaches the merge zone slightly ahead of the ego.
    ego_s, ramp_lane, ramp_s = ramp_placement(script, ego_speed, ramp_speed, lead=script.uniform(8.0, 18.0))
    # The ego yields by braking in its lane: a lane change would make the traffic beside it part of the conflict.
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed + script.uniform(0.0, 2.0),
                                lane_change=False)  # fmt: skip
    actor = script.vehicle(ramp_lane, ramp_s, ramp_speed, target_speed=ramp_speed + 2.0)
    script.risk.append(actor)
    merge_start = script.layout.param("before") + script.layout.param("converge")
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=merge_start - ego_s + 40.0)
    shoulder_objects(script, ego_s)


def ramp_placement(script: Script, ego_speed: float, ramp_speed: float, lead: float) -> tuple[float, tuple, float]:
    """Starts for the ego and a ramp vehicle such that, 3-6 s later, the ego reaches the merge
    zone while the ramp vehicle is ``lead`` metres past its start.

    Returns:
        (ego_s, ramp_lane, ramp_s): the ego's position on the main road, and the ramp lane
        (straight or converging part) with the position on it [m].
    """
    before = script.layout.param("before")
    merge_start = before + script.layout.param("converge")
    time_to_merge = script.uniform(3.0, 6.0)
    ego_s = merge_start - ego_speed * time_to_merge
    ramp_x = merge_start + lead - ramp_speed * time_to_merge
    if ego_s < 5.0 or not 5.0 <= ramp_x <= merge_start - 5.0:
        raise Rejected("this timing does not fit the layout")
    if ramp_x <= before:
        return ego_s, ("j", "k", 0), ramp_x
    return ego_s, ("k", "b", 0), ramp_x - before


def intersection(script: Script) -> None:
    # A vehicle with the right of way crosses the ego's path as it arrives: the ego yields.
    arm = 1 if script.rng.random() < 0.5 else 3
    time_to_crossing = script.uniform(3.0, 5.0)
    script.ego, _ = ego_at_intersection(script, time_to_crossing, arm)
    script.risk.append(crossing_vehicle(script, arm, time_to_crossing, offset=script.uniform(-4.0, 4.0)))
    populate_intersection(script)


def roundabout(script: Script) -> None:
    # A vehicle circulating on the ring reaches the ego's entry as the ego arrives: the ego yields.
    time_to_merge = script.uniform(3.0, 5.0)
    script.ego = ego_at_roundabout(script, time_to_merge)
    script.risk.append(circulating_vehicle(script, time_to_merge, offset=script.uniform(-3.0, 5.0)))
    populate_roundabout(script)


RECIPES = {"highway": highway, "merge": merge, "intersection": intersection, "roundabout": roundabout}


def annotate(full, script: Script, actor_slots: list[int], ttc: torch.Tensor,
             thresholds: DetectorThresholds) -> Event:  # fmt: skip
    """Check that the scripted actor, and only it, interacted with the ego, and choose the clip window."""
    main = actor_slots[0]
    if (first_contact(full) >= 0).any():
        raise Rejected("a collision happened")
    active = interaction_frames(full, ttc, thresholds)
    interval = interaction_interval(active[:, main], thresholds)
    if interval is None:
        raise Rejected("the scripted actor never interacted with the ego")
    others = [m for m in range(ttc.shape[1]) if m != main]
    if others and active[:, others].any():
        raise Rejected("another actor interacted with the ego")
    a, b = interval
    if bool((ttc[a : b + 1, main] < thresholds.interaction_ttc).any()):
        critical = a + int(torch.argmin(ttc[a : b + 1, main]))
    else:
        critical = a + int(torch.argmin(full.get(keys.CLIP_EGO_ACCELERATION)[a : b + 1]))
    return Event(script.risk, interval, critical, clip_window(full.batch_size[0], a, b, script.rng))


def clip_window(num_frames: int, a: int, b: int, rng) -> tuple[int, int]:
    """A window with some context before a and after b, at most MAX_LENGTH frames long.

    The start of the event always lies inside the window; a long interval may be cut at the
    window's end (the annotation is clipped to the window).
    """
    first = max(0, a - int(rng.integers(*PRE_EVENT)))
    last = min(num_frames - 1, b + int(rng.integers(*POST_EVENT)), first + MAX_LENGTH - 1)
    return first, last
