"""Look-alike scenes: a risky manoeuvre and its hard negative that start the same way and part at t_d.

Each family is one scene recipe with two *branches*. Up to the decision frame t_d (drawn per scene)
both branches run the same commands from the same draws; from t_d on the risky branch goes on with the
manoeuvre and the negative branch gives it up, each through a cue that grows over 0.5-1.5 s (lateral
speed, deceleration), never in a step (:mod:`~torchrl_riskworld.data.scenarios.scripted_motion`):

- ``cut_in_or_correct`` (highway): a slower neighbour ahead drifts towards the ego's lane; over the cue its
  lateral speed changes a little only (less than the spread of the drifts), up or down, then the branch
  commits: it completes the cut-in, or steers back to its lane centre, or, where it is still on the side of
  its lane centre away from the ego when the cue ends, stops drifting and keeps that offset (the correcting
  twin never comes near enough to the ego's lane for the ego's driver to take it for a leader).
- ``left_turn_or_stop`` (intersection): the oncoming car slows on its approach; it speeds up into a
  left turn across the ego's path without yielding, or brakes harder and stops at its line.
- ``pedestrian_steps_out_or_stops`` (intersection, held out for ``test_novel``): a pedestrian walks
  towards the kerb at the crosswalk before the ego's box; it steps out across the ego's lane, or
  slows down and stops on the kerb.
- ``enters_or_yields`` (roundabout): a car slows on its approach to the entry the ego is about to
  pass on the ring; it speeds up and enters the ring just ahead of the ego without yielding, or brakes
  harder and stops at its yield line.

Every draw of a scene (its timing, speeds, positions, and both branches' cue parameters) is made
whatever the branch, in the same order, and the branch is one more draw (or given), so the two
branches' scenes are identical up to t_d and their pre-t_d distributions equal by construction.
The label still comes from the cause: a risky scene is a generated ``interactive`` clip only if the
replays confirm that its actor made the ego react, a negative one a ``non-interactive`` clip only if
no actor changed the ego (the type modules' ``annotate``). The ego's reaction is looked for from t_d
on (``Script.onset``): before it, nothing tells the branches apart. A generated set draws both branches
from one scene and keeps them only if both pass (``episode.generate_pair``), so its two clips of an index
are the same up to t_d.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from torchrl_riskworld.data.scenarios.interactive import risk_kind
from torchrl_riskworld.data.scenarios.script import FRAME_PERIOD, Decision, Rejected, Script
from torchrl_riskworld.data.scenarios.scripted_motion import LateralManoeuvre, Ramp, scripted_driver_class
from torchrl_riskworld.data.scenarios.traffic import (
    EGO_ARM,
    LANE_WIDTH,
    distance_to_crossing,
    highway_ego_start,
    incoming,
    intersection_geometry,
    kerb_walkers,
    populate,
    populate_intersection,
    populate_roundabout,
    shoulder_objects,
)

RISKY, NEGATIVE = "risky", "negative"
#: The branch a generated clip of each scenario type takes (the types of the look-alike benchmark; its
#: obstacle clips come from :mod:`~torchrl_riskworld.data.scenarios.lookalike_obstacle`).
BRANCH_OF_TYPE = {"interactive": RISKY, "obstacle": RISKY, "non-interactive": NEGATIVE}
#: Highway families (name -> weight), every split (``test_novel`` draws their held-out ranges).
HIGHWAY_FAMILIES = {"cut_in_or_correct": 1.0}
#: Intersection families (name -> weight): for train / val / test scenes, and for ``test_novel`` ones.
INTERSECTION_FAMILIES = {"left_turn_or_stop": 1.0}
INTERSECTION_NOVEL = {"pedestrian_steps_out_or_stops": 0.6, "left_turn_or_stop": 0.4}
#: Roundabout families (name -> weight), every split (``test_novel`` draws their held-out ranges).
ROUNDABOUT_FAMILIES = {"enters_or_yields": 1.0}
#: Families held out of train / val / test: only ``test_novel`` scenes draw them.
HELD_OUT = frozenset({"pedestrian_steps_out_or_stops"})
#: Frames over which a manoeuvre's first command builds up (its onset is gentle too).
BUILD_UP = 10
#: A look-alike clip keeps CLIP_CONTEXT frames (drawn) before t_d and CLIP_LENGTH frames in all, in both
#: branches alike: where t_d sits in the clip tells nothing of the branch.
CLIP_CONTEXT = (40, 60)
CLIP_LENGTH = 160
#: Frames over which a branch commits after its cue (1 s): the cut-in completes or the car steers back, the
#: car on the shoulder pulls out or comes to rest.
SETTLE = 20
#: How far beyond a lane's edge highway-env still counts a vehicle or an object as on the lane [m].
LANE_MARGIN = 1.0
#: How far ahead of a cutting-in neighbour its lane is kept clear [m].
CLEAR_AHEAD = 200.0
#: How much nearer than that a correcting neighbour's reference offset keeps (its steering lags it) [m].
CORRECTION_MARGIN = 0.3


@dataclass(frozen=True)
class LookalikeParams:
    """The decision's timing and the branch's probability; ranges are (train, test_novel) pairs.

    Attributes:
        risky_probability: the risky branch's probability for a scene built without a given branch
            (a generated clip's branch is its type's, :data:`BRANCH_OF_TYPE`).
        onset: first and last frame at which the shared manoeuvre may start.
        decision_delay: seconds from the onset to t_d (train / val / test range, ``test_novel`` range).
        cue_ramp: seconds over which the branch's cue grows after t_d (the same two ranges).
    """

    risky_probability: float = 0.5
    onset: tuple[int, int] = (20, 60)
    decision_delay: tuple[tuple[float, float], tuple[float, float]] = ((0.8, 1.6), (0.5, 0.8))
    cue_ramp: tuple[tuple[float, float], tuple[float, float]] = ((0.5, 1.5), (1.5, 2.0))

    def __post_init__(self) -> None:
        if not 0.0 <= self.risky_probability <= 1.0:
            raise ValueError(f"risky_probability must lie in [0, 1], got {self.risky_probability}")


DEFAULT_PARAMS = LookalikeParams()


def decide(script: Script, params: LookalikeParams, branch: str | None) -> Decision:
    """Draw the onset, t_d, the cue ramp and the branch (drawn even when ``branch`` is given, so that
    every later draw is the same for both branches), then the clip's window (:data:`CLIP_CONTEXT` frames
    before t_d, :data:`CLIP_LENGTH` in all); records t_d as the scene's onset and decision and the window as
    ``script.clip_window``."""
    if branch not in (None, RISKY, NEGATIVE):
        raise ValueError(f"branch must be None, {RISKY!r} or {NEGATIVE!r}, got {branch!r}")
    onset = int(script.rng.integers(params.onset[0], params.onset[1] + 1))
    frame = onset + max(BUILD_UP, round(script.draw(*params.decision_delay) / FRAME_PERIOD))
    ramp = max(1, round(script.draw(*params.cue_ramp) / FRAME_PERIOD))
    drawn = RISKY if script.rng.random() < params.risky_probability else NEGATIVE
    decision = Decision(onset, frame, ramp, branch or drawn)
    script.onset, script.decision = frame, decision
    # The clip's window, from t_d and shared draws (the types' own windows sit around the ego's reaction
    # or at a fixed start, so t_d would sit elsewhere in the two branches' clips); both branches simulate
    # long enough to hold it (Script.run_frames).
    first = max(0, frame - int(script.rng.integers(CLIP_CONTEXT[0], CLIP_CONTEXT[1] + 1)))
    script.clip_window = (first, first + CLIP_LENGTH - 1)
    return decision


def shared_command(decision: Decision, value: float) -> Ramp:
    """The command both branches run: 0 until the onset, built up to ``value`` over :data:`BUILD_UP`
    frames, held until t_d."""
    return Ramp(((decision.onset, 0.0), (decision.onset + BUILD_UP, value), (decision.frame, value)))


#: Where the knots of a cue sit along its ramp (fractions of it): the eased profile is piecewise linear
#: between them.
CUE_KNOTS = tuple(k / 8 for k in range(1, 9))


def minimum_jerk(x: float) -> float:
    """The minimum-jerk transition s(x) = 10x³ − 15x⁴ + 6x⁵ from 0 to 1 over x in [0, 1]: how a driver
    or a walker changes speed (zero rate and zero acceleration of the change at both ends), so the cue
    starts imperceptibly and shows in the state only part-way through its ramp.

    Examples:
        >>> minimum_jerk(0.0), minimum_jerk(0.5), minimum_jerk(1.0)
        (0.0, 0.5, 1.0)
        >>> round(minimum_jerk(0.25), 3)
        0.104
    """
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2)


def eased(decision: Decision, shared: Ramp, target: float) -> Ramp:
    """The shared command up to t_d, then a minimum-jerk change to ``target`` over the cue's ramp."""
    start = shared(decision.frame)
    return shared.then(
        *((decision.frame + x * decision.ramp, start + (target - start) * minimum_jerk(x)) for x in CUE_KNOTS)
    )


def _branch(decision: Decision, shared: Ramp, risky: float, negative: float) -> Ramp:
    # The shared command, then eased over the cue's frames to the branch's value.
    return eased(decision, shared, risky if decision.branch == RISKY else negative)


# --- highway --------------------------------------------------------------------------------


def highway(script: Script, branch: str | None, params: LookalikeParams = DEFAULT_PARAMS) -> None:
    """The ego cruising in its lane; a neighbour ahead drifts towards it and completes the cut-in or
    corrects back."""
    rng = script.rng
    lanes, ego_index, ego_lane, ego_s, ego_speed = highway_ego_start(script)
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed, lane_change=False)
    neighbours = [lane for lane in lanes if abs(lane[2] - ego_index) == 1]
    script.choose(HIGHWAY_FAMILIES)
    decision = decide(script, params, branch)
    lane = neighbours[int(rng.integers(0, len(neighbours)))]
    keep_clear = _cut_in_or_correct(script, decision, lane, ego_lane, ego_s, ego_speed)
    # Nothing else ahead in the ego's lane: a leader it follows would be a second cause.
    populate(script, ego_lane, ego_s, ego_speed, keep_clear=keep_clear, clear_ahead=None)
    shoulder_objects(script, ego_s)


def _cut_in_or_correct(
    script: Script, decision: Decision, lane: tuple, ego_lane: tuple, ego_s: float, ego_speed: float
) -> list:
    toward = float(np.sign(ego_lane[2] - lane[2]))  # highway-env's lateral sign of the ego's lane
    relative = script.draw((-3.5, -1.0), (-5.0, -3.0))  # its speed minus the ego's [m/s]
    headway = script.draw((3.0, 5.0), (2.2, 3.0))  # bumper gap over closing speed when the cue ends [s]
    start = script.uniform(0.2, 0.6)  # how far off its lane centre, away from the ego's lane, it starts [m]
    drift = script.draw((0.05, 0.55), (0.3, 0.6))  # lateral speed before t_d [m/s]
    cue = script.uniform(0.1, 0.25)  # the change of lateral speed over the cue's ramp, up or down [m/s]
    complete = script.uniform(1.2, 2.0)  # lateral speed of the completed cut-in [m/s]
    back = script.uniform(0.4, 0.8)  # lateral speed of the correction [m/s]
    actor = script.vehicle(
        lane,
        ego_s,
        ego_speed + relative,
        lane_change=False,
        kind=risk_kind(script),
        vehicle_class=scripted_driver_class(),
    )
    gap = -relative * (headway + decision.cue_end * FRAME_PERIOD)  # bumper to bumper at frame 0 [m]
    centre_gap = gap + (actor.LENGTH + script.ego.LENGTH) / 2
    actor.position = script.road.network.get_lane(lane).position(ego_s + centre_gap, -toward * start)
    # Over the cue's ramp the lateral speed changes by `cue` only, less than the spread of the drifts both
    # branches share before t_d, so the present lateral speed and offset leave the branch open while the
    # history shows the change; then the branch commits over SETTLE frames: the cut-in to `complete`, the
    # correction back to its lane centre at `back`, or to a standstill across the road (below).
    shared = shared_command(decision, toward * drift)
    settled = decision.cue_end + SETTLE
    cutting = eased(decision, shared, toward * (drift + cue)).then((settled, toward * complete))
    # A correction that begins on its lane's side away from the ego (its reference beyond the centre there
    # at the cue's end) stops drifting and keeps that offset: steering back to the centre would move it
    # towards the ego after the cue.
    slowed = eased(decision, shared, toward * (drift - cue))
    beyond = -start + toward * _travel(slowed, decision.onset, decision.cue_end) <= 0.0
    correcting = slowed.then((settled, 0.0 if beyond else -toward * back))
    # The correcting twin never comes within LANE_MARGIN of the ego's lane, where the ego's driver would
    # take it for a leader (highway-env counts a vehicle on a lane up to 1 m beyond its edge): drawn again
    # where it would (from shared draws, so both branches alike).
    peak = -start + _furthest(correcting, toward, decision.onset, settled + 2 * SETTLE)
    if peak > LANE_WIDTH / 2 - LANE_MARGIN - CORRECTION_MARGIN:
        raise Rejected("the correcting twin would come near enough to the ego's lane to be followed")
    speed = cutting if decision.branch == RISKY else correcting
    # The completed cut-in hands over to lane keeping in the ego's lane once past the lane line; the
    # correction once back on its lane centre after it commits (its reference passes the centre towards the
    # ego before t_d), or when it commits if its reversal has carried it past the centre by then (lane
    # keeping then brings it back to the centre, up to 0.3 m towards the ego); the held one never.
    if decision.branch == RISKY:
        manoeuvre = LateralManoeuvre(lane, speed, 0.6 * LANE_WIDTH * toward, ego_lane, offset=-toward * start)
    elif beyond:  # it holds its offset: never released
        manoeuvre = LateralManoeuvre(lane, speed, None, lane, offset=-toward * start)
    else:
        manoeuvre = LateralManoeuvre(lane, speed, 0.0, lane, offset=-toward * start, release_after=settled)
    actor.scripted_lateral = manoeuvre
    script.risk.append(actor)
    # Its lane is kept clear well ahead of it, so that no leader there slows it (IDM still brakes for a
    # slower car 100 m ahead, and the gap to the ego would close before the cut-in commits).
    return [(lane, ego_s - 10.0, ego_s + centre_gap + CLEAR_AHEAD)]


def _offsets(speed: Ramp, first: int, last: int) -> list[float]:
    # The reference offset paced by `speed` from frame `first`, after each frame up to `last` [m].
    offset, offsets = 0.0, []
    for frame in range(first, last + 1):
        offset += speed(frame) * FRAME_PERIOD
        offsets.append(offset)
    return offsets


def _travel(speed: Ramp, first: int, last: int) -> float:
    # How far a reference offset paced by `speed` from frame `first` moves by frame `last` [m].
    offsets = _offsets(speed, first, last)
    return offsets[-1] if offsets else 0.0


def _furthest(speed: Ramp, sign: float, first: int, last: int) -> float:
    # The furthest a reference offset paced by `speed` from frame `first` gets along `sign` by `last` [m].
    return max([0.0] + [sign * offset for offset in _offsets(speed, first, last)])


# --- intersection ---------------------------------------------------------------------------


def intersection(script: Script, branch: str | None, params: LookalikeParams = DEFAULT_PARAMS) -> None:
    """The ego going straight across; the oncoming car turns left across it or stops at its line, or
    (``test_novel``) a pedestrian steps out in front of it or stops on the kerb."""
    family = script.choose(INTERSECTION_FAMILIES, INTERSECTION_NOVEL)
    decision = decide(script, params, branch)
    if family == "left_turn_or_stop":
        _left_turn_or_stop(script, decision)
    else:
        _pedestrian_steps_out_or_stops(script, decision)
    kerb_walkers(script)


def _left_turn_or_stop(script: Script, decision: Decision) -> None:
    limit = script.layout.param("speed")
    speed = script.uniform(0.8, 1.0) * limit
    brake = script.draw((1.0, 2.0), (1.5, 2.5))  # deceleration before t_d [m/s²]
    go = script.uniform(1.0, 2.0)  # the turner's acceleration into the turn [m/s²]
    stop = script.uniform(2.5, 4.0)  # the stopping car's deceleration at least [m/s²]
    to_box = script.draw((5.0, 10.0), (3.5, 6.0))  # from the box at t_d [m]
    lag = script.draw((1.3, 2.3), (1.1, 1.5))  # the ego reaches the crossing this long after it enters [s]
    # It may stop inside the box up to its middle, on its own straight lane (off the ego's path), as a
    # driver waiting there to turn does.
    _, half = intersection_geometry(script)
    travelled, enters, command = _slows_then_goes_or_stops(
        decision, speed, brake, go, stop, to_point=to_box, room=to_box + half, actor="oncoming car"
    )
    lane = script.road.network.get_lane(incoming(2))
    s = lane.length - to_box - travelled
    if s < 0.0:
        raise Rejected("the arm is too short for this timing")
    # The ego slows for the intersection too: both are within the recording radius before t_d.
    ego_speed = script.uniform(0.55, 0.75) * limit
    ego_s = distance_to_crossing(script, EGO_ARM) - ego_speed * (enters * FRAME_PERIOD + lag)
    if ego_s < 0.0:
        raise Rejected("the arm is too short for this timing")
    script.ego = script.vehicle(
        incoming(EGO_ARM), ego_s, ego_speed, target_speed=ego_speed, lane_change=False
    )
    script.ego.plan_route_to("o2")
    actor = script.vehicle(
        incoming(2), s, speed, target_speed=speed, lane_change=False, vehicle_class=scripted_driver_class()
    )
    actor.scripted_acceleration = command
    # It neither sees nor yields to the ego (in both branches: that is never observable), so the turn
    # is an unprotected one; its route is chosen at t_d, on its approach: left across the ego's path, or
    # straight on (where the stopping car comes to rest).
    actor.blind_to = frozenset(actor.blind_to | {script.ego})
    script.road.reckless_pairs.add(frozenset((id(script.ego), id(actor))))
    destination = "o3" if decision.branch == RISKY else "o0"
    script.at(decision.frame, lambda: actor.plan_route_to(destination))
    script.risk.append(actor)
    populate_intersection(script)
    # The traffic may put a right-turner on the actor's approach: a leader there would set the actor's
    # speed instead of its commands. It is taken off the road (its draws are kept, so every later draw
    # is unchanged).
    script.road.vehicles = [v for v in script.road.vehicles if v is actor or v.lane_index != incoming(2)]


def _pedestrian_steps_out_or_stops(script: Script, decision: Decision) -> None:
    width, _ = intersection_geometry(script)
    lane = script.road.network.get_lane(incoming(EGO_ARM))
    at = lane.length - 3.0  # the crosswalk, 3 m before the box
    speed = script.uniform(1.2, 1.8)  # walking speed before t_d [m/s]
    brisk = speed * script.uniform(1.05, 1.25)  # stepping out [m/s]
    kerb = width / 2 + script.uniform(1.6, 2.2)  # where the stopping pedestrian stands (lateral) [m]
    lead = script.draw((0.5, 2.0), (2.0, 3.0))  # it is mid-lane this long before the ego reaches it [s]
    shared = shared_command(decision, speed)
    command = _branch(decision, shared, brisk, 0.0)
    # From the shared draws: where it is at t_d (the stop ramps its speed down to 0 on the kerb), where
    # it starts, and when the one stepping out is mid-lane.
    at_decision = kerb + speed * decision.ramp * FRAME_PERIOD / 2
    start_lateral = at_decision + walked(shared, 0, decision.frame)
    stepping = eased(decision, shared, brisk)
    mid_lane = decision.frame + 1
    while walked(stepping, decision.frame, mid_lane) < at_decision:
        mid_lane += 1
    end_lateral = -(1.5 * width + 2.0)
    # The ego slows for the intersection: the pedestrian is within the recording radius before t_d.
    ego_speed = script.uniform(0.55, 0.75) * script.layout.param("speed")
    ego_s = at - ego_speed * (mid_lane * FRAME_PERIOD + lead)
    if ego_s < 0.0:
        raise Rejected("the arm is too short for this timing")
    script.ego = script.vehicle(
        incoming(EGO_ARM), ego_s, ego_speed, target_speed=ego_speed, lane_change=False
    )
    script.ego.plan_route_to("o2")
    start = lane.position(at, start_lateral)
    heading = float(np.arctan2(*(lane.position(at, end_lateral) - start)[::-1]))
    walker = script.walker(
        start, heading, speed=speed, distance=start_lateral - end_lateral, start=None, size=(0.6, 0.6)
    )

    def pace(frame: int) -> None:
        walker.speed = command(frame)

    for frame in range(decision.onset, decision.frame + decision.ramp + 1):
        script.at(frame, lambda frame=frame: pace(frame))
    script.risk.append(walker)
    populate_intersection(script)


def _slows_then_goes_or_stops(
    decision: Decision,
    speed: float,
    brake: float,
    go: float,
    stop: float,
    *,
    to_point: float,
    room: float,
    actor: str,
) -> tuple[float, int, Ramp]:
    """A car approaching a point at ``speed``, braking at ``brake`` up to t_d, then accelerating at ``go``
    through the point (risky) or stopping within ``room`` metres at ``stop`` or more (negative).

    Both branches are placed from the going branch's timing (shared draws). Returns the distance it
    travels before t_d [m], the frame at which the going branch reaches the point (``to_point`` metres on
    from t_d) and the branch's acceleration command.
    """
    shared = shared_command(decision, -brake)
    travelled, at_decision = _drive(shared, speed, 0, decision.frame)
    if at_decision < 2.0:
        raise Rejected(f"the {actor} would stop before its decision")
    going = eased(decision, shared, go)
    reaches = decision.frame + _frames_to_cover(going, at_decision, decision.frame, to_point)
    stop = _stopping_deceleration(decision, shared, at_decision, room, stop)
    return travelled, reaches, _branch(decision, shared, go, -stop)


def _stopping_deceleration(
    decision: Decision, shared: Ramp, speed: float, room: float, least: float, most: float = 8.0
) -> float:
    # The deceleration [m/s²], at least `least`, with which the stopping branch, ramping to it after t_d,
    # comes to rest within `room` metres of where it decides.
    deceleration = least
    while deceleration <= most:
        stopping = eased(decision, shared, -deceleration)
        travelled, _ = _drive(stopping, speed, decision.frame, decision.frame + 400)
        if travelled <= room:
            return deceleration
        deceleration += 0.5
    raise Rejected("the actor could not stop short of the ego's path")


def _drive(command: Ramp, speed: float, first: int, last: int) -> tuple[float, float]:
    # Distance [m] and speed [m/s] after simulating frames first+1..last under `command` (Euler, as
    # highway-env steps: position first, then speed; never reversing).
    travelled = 0.0
    for frame in range(first + 1, last + 1):
        travelled += speed * FRAME_PERIOD
        speed = max(0.0, speed + command(frame) * FRAME_PERIOD)
    return travelled, speed


def walked(speed: Ramp, first: int, last: int) -> float:
    """The distance [m] a walker paced by ``speed`` covers from frame ``first`` to ``last`` (exclusive; it
    walks at the speed set on the frame before: the script moves walkers before it runs the frame's
    triggers)."""
    return sum(speed(frame) for frame in range(first, last)) * FRAME_PERIOD


def _frames_to_cover(command: Ramp, speed: float, first: int, distance: float, limit: int = 400) -> int:
    travelled, frames = 0.0, 0
    while travelled < distance:
        frames += 1
        if frames > limit or speed <= 0.0:
            raise Rejected("the actor would not reach the ego's path")
        travelled += speed * FRAME_PERIOD
        speed = max(0.0, speed + command(first + frames) * FRAME_PERIOD)
    return frames


# --- roundabout -----------------------------------------------------------------------------

#: The lanes (in driving order) from the south entry to the east entry's merge point on the ring, which
#: the ego drives, and the east entry's, which the entering car drives; the ring's lanes take the
#: layout's outer lane (:func:`_ring`).
EGO_WAY = (("ser", "ses", 0), ("ses", "se", 0), ("se", "ex", None), ("ex", "ee", None))
ENTRANT_WAY = (("eer", "ees", 0), ("ees", "ee", 0))
#: Exits the ego may take (each passes the east entry's merge point first).
EGO_EXITS = ("nxr", "wxr")


def roundabout(script: Script, branch: str | None, params: LookalikeParams = DEFAULT_PARAMS) -> None:
    """The ego about to pass the east entry on the ring; the car approaching that entry enters just
    ahead of it without yielding, or stops at its yield line."""
    script.choose(ROUNDABOUT_FAMILIES)
    decision = decide(script, params, branch)
    _enters_or_yields(script, decision)
    # The traffic's car waiting on the actor's entry, if any, is far back (its first 20 m), behind the
    # actor: it never sets the actor's speed.
    populate_roundabout(script)


def _enters_or_yields(script: Script, decision: Decision) -> None:
    speed = script.uniform(6.0, 8.0)  # approach speed [m/s]
    brake = script.draw((1.0, 2.0), (1.5, 2.5))  # deceleration before t_d [m/s²]
    go = script.uniform(1.0, 2.0)  # the entering car's acceleration onto the ring [m/s²]
    stop = script.uniform(2.5, 4.0)  # the yielding car's deceleration at least [m/s²]
    to_ring = script.draw((13.0, 18.0), (18.0, 22.0))  # from the merge point at t_d [m]
    # The yield line: the stopping car's centre stays this far back from the merge point, 4.5-6.5 m
    # off the ring's centre line, so that the ego's driver never takes it for a leader on the ring.
    hold = script.uniform(5.0, 7.0)
    lag = script.draw((1.3, 2.3), (1.1, 1.5))  # the ego reaches the merge point this long after it [s]
    ego_speed = script.uniform(8.0, 10.0)
    ego_exit = EGO_EXITS[int(script.rng.integers(0, len(EGO_EXITS)))]
    actor_exit = ("nxr", "wxr", "sxr")[int(script.rng.integers(0, 3))]
    travelled, enters, command = _slows_then_goes_or_stops(
        decision, speed, brake, go, stop, to_point=to_ring, room=to_ring - hold, actor="entering car"
    )
    ego_lane, ego_s = _back_along(script, EGO_WAY, ego_speed * (enters * FRAME_PERIOD + lag))
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed, lane_change=False)
    script.ego.plan_route_to(ego_exit)
    lane, s = _back_along(script, ENTRANT_WAY, to_ring + travelled)
    actor = script.vehicle(
        lane, s, speed, target_speed=speed, lane_change=False, vehicle_class=scripted_driver_class()
    )
    actor.plan_route_to(actor_exit)
    actor.scripted_acceleration = command
    # It neither sees nor yields to the ego, in both branches (never observable): entering, it cuts
    # in ahead of the ego, which has the right of way.
    actor.blind_to = frozenset(actor.blind_to | {script.ego})
    script.road.reckless_pairs.add(frozenset((id(script.ego), id(actor))))
    script.risk.append(actor)


def _ring(script: Script, lane: tuple) -> tuple:
    # A way's lane index, the ring's taking the layout's outer lane.
    start, end, index = lane
    return (start, end, script.layout.param("lanes") - 1 if index is None else index)


def _back_along(script: Script, way: tuple, distance: float) -> tuple[tuple, float]:
    # (lane index, s) of the point ``distance`` metres back from the end of ``way``.
    network = script.road.network
    for lane in reversed(way):
        lane = _ring(script, lane)
        length = network.get_lane(lane).length
        if distance <= length:
            return lane, length - distance
        distance -= length
    raise Rejected("the approach is too short for this timing")


# --- the recipes per scenario type ----------------------------------------------------------

#: Road family -> look-alike recipe ``(script, branch, params)``.
ROAD_RECIPES = {"highway": highway, "intersection": intersection, "roundabout": roundabout}


def recipe(
    road_family: str, branch: str | None = None, params: LookalikeParams = DEFAULT_PARAMS
) -> Callable[[Script], None]:
    """The look-alike scene builder of a road family with its branch given (None: drawn with
    ``params.risky_probability``), for :func:`~torchrl_riskworld.data.scenarios.episode.open_scene`'s
    ``place``."""
    return place_with(ROAD_RECIPES[road_family], branch, params)


def place_with(
    build: Callable[[Script, str | None, LookalikeParams], None], branch: str | None, params: LookalikeParams
) -> Callable[[Script], None]:
    """``build`` (a family's recipe ``(script, branch, params)``) with its branch and parameters bound: a
    scene builder for ``open_scene``'s ``place``."""

    def place(script: Script) -> None:
        build(script, branch, params)

    return place


#: Scenario type -> road family -> scene builder, the look-alike benchmark's recipes (the branch is the
#: type's).
RECIPES = {
    scenario_type: {road: recipe(road, BRANCH_OF_TYPE[scenario_type]) for road in ROAD_RECIPES}
    for scenario_type in ("interactive", "non-interactive")
}
