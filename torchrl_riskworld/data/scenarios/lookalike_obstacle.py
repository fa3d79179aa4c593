"""The obstacle look-alike family: a car pulling out of the shoulder that stalls in the ego's lane or stops.

``pulls_out_or_stays`` (highway): a car stands on the right shoulder ahead of the ego, which drives the
rightmost lane. From the shared onset it rolls slowly forward and towards the lane at an angle, its centre
kept more than half a lane plus 1 m off the lane's centre up to t_d, where a driver's IDM does not take it
for an object on its lane (highway-env counts an object on a lane within 1 m outside its edge). Over the
cue's ramp after t_d the car only speeds up or slows down a little, against the spread of the speeds it
rolls at, so its present speed leaves the branch open while its history shows the change; then the branch
commits: the risky car speeds up as if pulling out and stalls with its centre inside the lane, a static
object half in the ego's way (an ``obstacle`` event: the ego brakes for it); the negative one comes to rest
on the shoulder, where the ego passes it unchanged (``non-interactive``). The car is a road object the script
moves (``Script.walker`` with a car's size and category), as the pedestrians of the intersection family are.

The draws are made as every look-alike family's (:mod:`~torchrl_riskworld.data.scenarios.lookalike`):
whatever the branch, in the same order, so the two branches' scenes are the same up to t_d. A look-alike
set's ``obstacle`` clips are this family's risky branch, each with its negative twin among the set's
``non-interactive`` clips (``episode.generate_pair``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from torchrl_riskworld.data.scenarios.lookalike import (
    DEFAULT_PARAMS,
    LANE_MARGIN,
    RISKY,
    SETTLE,
    LookalikeParams,
    decide,
    eased,
    place_with,
    shared_command,
    walked,
)
from torchrl_riskworld.data.scenarios.script import FRAME_PERIOD, Rejected, Script
from torchrl_riskworld.data.scenarios.scripted_motion import Ramp
from torchrl_riskworld.data.scenarios.traffic import LANE_WIDTH, main_lanes, populate

FAMILY = "pulls_out_or_stays"
#: The stalled car's size (length, width) [m].
CAR = (4.5, 1.9)
#: The camera sees the car at least SEEN_BEFORE frames (1 s) before t_d: it is within SEEN_RANGE [m] of
#: the ego then (the camera's range is 50 m; the margin covers its position noise).
SEEN_BEFORE = 20
SEEN_RANGE = 48.0


def highway(script: Script, branch: str | None, params: LookalikeParams = DEFAULT_PARAMS) -> None:
    """The ego in the rightmost lane; a car on the shoulder ahead pulls out and stalls in its lane, or
    stops on the shoulder."""
    lane_index = main_lanes(script)[-1]  # the rightmost lane: highway-env's lateral offsets grow to the right
    # Slower than traffic: it must stop for the car, and it sees the car (the camera's range, 50 m) for a
    # while before t_d.
    ego_speed = script.draw((8.0, 11.0), (7.0, 8.0))
    ego_s = 300.0
    script.ego = script.vehicle(lane_index, ego_s, ego_speed, target_speed=ego_speed, lane_change=False)
    script.family = FAMILY
    decision = decide(script, params, branch)
    angle = np.radians(script.draw((25.0, 35.0), (35.0, 40.0)))  # its heading off the road's
    speed = script.draw((1.2, 3.0), (3.0, 4.8))  # rolling speed before t_d [m/s]
    cue = script.uniform(0.6, 1.0)  # the change of speed over the cue's ramp, up or down [m/s]
    pull = script.uniform(1.0, 2.0)  # the pulling car's further speed-up after the cue [m/s]
    half = LANE_WIDTH / 2
    # How far the angled car's box reaches to either side of its centre, across the lane [m].
    extent = CAR[0] / 2 * np.sin(angle) + CAR[1] / 2 * np.cos(angle)
    stay = half + extent + script.uniform(0.2, 0.5)  # the stopping car's centre offset: its box off the lane
    stall = half - script.uniform(0.6, 1.2)  # where the stalled car's centre stops (inside the lane) [m]
    lead = script.uniform(1.6, 2.2)  # the ego's time to reach the car once it is on the ego's lane [s]
    shared = shared_command(decision, speed)
    # Over the cue's ramp the car speeds up or slows down by `cue` only, less than the spread of the
    # speeds both branches roll at before t_d (1.8 m/s in either range), so the speeds the two branches
    # reach overlap; after it the branch commits: the pulling car speeds up by `pull`, the stopping one
    # comes to rest, each over SETTLE frames.
    settled = decision.cue_end + SETTLE
    pulling = eased(decision, shared, speed + cue).then((settled, speed + cue + pull))
    stopping = eased(decision, shared, speed - cue).then((settled, 0.0))
    command = pulling if decision.branch == RISKY else stopping
    lane = script.road.network.get_lane(lane_index)
    # From the shared draws: where it is at t_d (the stopping car rolls on to `stay` while it slows
    # down), where it starts, where the stalling one stops. At t_d its centre is more than half a lane
    # plus LANE_MARGIN off the lane's centre (its box's reach exceeds the margin), off every driver's lane.
    at_decision = stay + walked(stopping, decision.frame, settled + 1) * np.sin(angle)
    # The frame the pulling car's centre comes within LANE_MARGIN of the lane, where the ego's driver
    # takes it for an object on its lane; the ego is `lead` seconds (along the road) behind it then.
    to_lane = (at_decision - half - LANE_MARGIN) / np.sin(angle)  # along its heading [m]
    on_lane = _frames_to(pulling, decision.frame, to_lane)
    ahead = ego_speed * ((on_lane - decision.frame) * FRAME_PERIOD + lead)  # the ego's travel meanwhile
    gap = ahead - to_lane * np.cos(angle)  # the ego to the car at t_d, along the road [m]
    s_decision = ego_s + ego_speed * decision.frame * FRAME_PERIOD + gap
    lateral = at_decision + walked(shared, 0, decision.frame) * np.sin(angle)
    # The camera sees it SEEN_BEFORE frames before t_d (where both branches are one scene): there is a
    # history to read.
    earlier = walked(shared, decision.frame - SEEN_BEFORE, decision.frame)
    along = gap + ego_speed * SEEN_BEFORE * FRAME_PERIOD - earlier * np.cos(angle)
    if np.hypot(along, at_decision + earlier * np.sin(angle)) > SEEN_RANGE:
        raise Rejected("the car would be beyond the camera's range a second before t_d")
    start = lane.position(s_decision - (lateral - at_decision) / np.tan(angle), lateral)
    end = lane.position(s_decision + (at_decision - stall) / np.tan(angle), stall)
    heading = float(np.arctan2(*(end - start)[::-1]))
    car = script.walker(
        start,
        heading,
        speed=speed,
        distance=float(np.hypot(*(end - start))),
        start=None,
        size=CAR,
        category="car",
    )

    def pace(frame: int) -> None:
        if car.walked < car.stop_at:  # a car at its stall point stands (the walker zeroed its speed)
            car.speed = command(frame)

    for frame in range(decision.onset, settled + 1):
        script.at(frame, lambda frame=frame: pace(frame))
    script.risk.append(car)
    # Nothing else ahead in the ego's lane: a leader it follows would be a second cause.
    populate(
        script, lane_index, ego_s, ego_speed, keep_clear=[(lane_index, ego_s - 10.0, None)], clear_ahead=None
    )


def _frames_to(speed: Ramp, first: int, distance: float) -> int:
    # The first frame by which a walker paced by `speed` from frame `first` has covered `distance` [m].
    frame, covered = first, 0.0
    while covered < distance:
        covered += speed(frame) * FRAME_PERIOD
        frame += 1
    return frame


#: Road family -> the family's recipe ``(script, branch, params)``.
ROAD_RECIPES = {"highway": highway}


def recipe(
    road_family: str = "highway", branch: str | None = None, params: LookalikeParams = DEFAULT_PARAMS
) -> Callable[[Script], None]:
    """The family's scene builder on a road family with its branch given (None: drawn with
    ``params.risky_probability``), for :func:`~torchrl_riskworld.data.scenarios.episode.open_scene`'s
    ``place`` (an ``obstacle`` scene in the risky branch, a ``non-interactive`` one in the negative)."""
    return place_with(ROAD_RECIPES[road_family], branch, params)


#: Road family -> the look-alike benchmark's ``obstacle`` recipe (the risky branch; the negative one is a
#: pair's ``non-interactive`` twin, ``episode.pair_places``).
RECIPES = {road: recipe(road, RISKY) for road in ROAD_RECIPES}
