"""Non-interactive scenarios: normal driving with the same distractors and no event.

The same traffic, trucks and shoulder objects as the other types, on merges a ramp vehicle
that merges well away from the ego, at intersections cross traffic that comes well after it. Annotation: no risk actor; the clip is accepted only when
the detectors of the other types find nothing (no contact, no interaction frame with any actor:
no box TTC below ``interaction_ttc``, no hard braking for a leader).
"""

from __future__ import annotations

import torch

from torchrl_riskworld.data.labels import DetectorThresholds, first_contact, interaction_frames
from torchrl_riskworld.data.scenarios.script import Event, Rejected, Script
from torchrl_riskworld.data.scenarios.traffic import (
    circulating_vehicle,
    crossing_vehicle,
    ego_at_intersection,
    ego_at_roundabout,
    main_lanes,
    populate,
    populate_intersection,
    populate_roundabout,
    shoulder_objects,
)

NUM_FRAMES = 180
START = 20  # the first second lets the traffic settle [frames]
LENGTH = 160  # [frames]


def highway(script: Script) -> None:
    rng = script.rng
    lanes = main_lanes(script)
    ego_lane = lanes[int(rng.integers(0, len(lanes)))]
    ego_s, ego_speed = 300.0, script.uniform(20.0, 28.0)
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed + script.uniform(0.0, 2.0))
    clear_ahead = script.uniform(35.0, 70.0)
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=clear_ahead, lane_change_probability=0.2)
    if rng.random() < 0.6:  # a leader at a comfortable distance, a little faster
        script.vehicle(ego_lane, ego_s + clear_ahead, ego_speed + script.uniform(0.0, 3.0), lane_change=False)
    shoulder_objects(script, ego_s)


def merge(script: Script) -> None:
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
    # The ego crosses; cross traffic, if any, comes well after it.
    time_to_crossing = script.uniform(3.0, 5.0)
    script.ego, _ = ego_at_intersection(script, time_to_crossing, crossing_arm=1)
    if script.rng.random() < 0.6:
        arm = 1 if script.rng.random() < 0.5 else 3
        try:
            crossing_vehicle(script, arm, time_to_crossing + script.uniform(3.5, 6.0))
        except Rejected:  # it would start beyond the arm: no cross traffic then
            pass
    populate_intersection(script)


def roundabout(script: Script) -> None:
    # The ego enters an empty stretch of ring; circulating traffic, if any, is well past its entry.
    time_to_merge = script.uniform(3.0, 5.0)
    script.ego = ego_at_roundabout(script, time_to_merge)
    if script.rng.random() < 0.6:
        circulating_vehicle(script, time_to_merge, offset=script.uniform(35.0, 60.0))
    populate_roundabout(script)


RECIPES = {"highway": highway, "merge": merge, "intersection": intersection, "roundabout": roundabout}


def annotate(full, script: Script, actor_slots: list[int], ttc: torch.Tensor,
             thresholds: DetectorThresholds) -> Event:  # fmt: skip
    """Accept the clip only if nothing happened in it."""
    first, last = START, min(full.batch_size[0] - 1, START + LENGTH - 1)
    if (first_contact(full) >= 0).any():
        raise Rejected("a collision happened")
    if interaction_frames(full, ttc, thresholds)[first : last + 1].any():
        raise Rejected("an actor interacted with the ego")
    return Event([], None, None, (first, last))
