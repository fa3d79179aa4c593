"""Interactive scenarios: an actor the ego must yield or brake for, without a collision.

Manoeuvre families (:meth:`Script.choose`): on highways a *cut-in* (car, truck or motorcycle) and
a *braking leader*; on merges a vehicle *merging* from the ramp; at intersections a vehicle with the
right of way *crossing*, a *pedestrian* or *cyclist crossing* on the crosswalk, and (held out for
``test_novel``) an *unprotected left turn* across the ego; at roundabouts a circulating vehicle at
the ego's *entry*. Labels come from the cause (:func:`annotate`).
"""

from __future__ import annotations

from torchrl_riskworld import keys
from torchrl_riskworld.data.labels import (
    CausalThresholds,
    EgoTrack,
    first_contact,
    reaction_window,
    strongest_reaction,
)
from torchrl_riskworld.data.scenarios.causal import Replay, confirm_cause, confirm_no_other_cause
from torchrl_riskworld.data.scenarios.script import Event, Rejected, Script
from torchrl_riskworld.data.scenarios.traffic import (
    aborted_cut_in,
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

NUM_FRAMES = 220  # 11 s simulated; the clip keeps up to 8 s of it
PRE_EVENT = (60, 100)  # frames kept before a [frames]
POST_EVENT = (20, 40)  # frames kept after b [frames]
MAX_LENGTH = 160  # [frames]
#: Manoeuvre families held out of train / val / test: only ``test_novel`` scenes draw them.
HELD_OUT = frozenset({"left_turn_across"})
#: Intersection families (name -> weight): for train / val / test scenes, and for ``test_novel`` ones.
INTERSECTION_FAMILIES = {"crossing": 0.4, "pedestrian_crossing": 0.4, "cyclist_crossing": 0.2}
INTERSECTION_NOVEL = {"left_turn_across": 0.6, "crossing": 0.2, "pedestrian_crossing": 0.2}
#: The risk actor's vehicle class on highways (name -> weight).
RISK_KINDS = {"car": 0.6, "truck": 0.2, "motorcycle": 0.2}


def risk_kind(script: Script) -> str:
    """The vehicle class of a scene's risk actor, drawn from :data:`RISK_KINDS`."""
    names = list(RISK_KINDS)
    weights = [RISK_KINDS[name] for name in names]
    return names[int(script.rng.choice(len(names), p=[w / sum(weights) for w in weights]))]


def highway(script: Script) -> None:
    rng = script.rng
    lanes, ego_index, ego_lane, ego_s, ego_speed = highway_ego_start(script)
    # Cruising: the ego keeps its speed and lane until the actor makes it react.
    script.ego = script.vehicle(ego_lane, ego_s, ego_speed, target_speed=ego_speed, lane_change=False)
    trigger = int(rng.integers(40, 90))
    script.onset = trigger
    neighbours = [lane for lane in lanes if abs(lane[2] - ego_index) == 1]
    family = script.choose(
        {"cut_in": 0.55, "braking_leader": 0.45} if neighbours else {"braking_leader": 1.0}
    )
    kind = risk_kind(script)
    if family == "cut_in":
        # A slower vehicle alongside-ahead moves into the ego's lane at a small gap: bumpers 3-5 s apart at
        # the closing speed when it starts (the lane change itself takes about 2 s).
        relative = script.draw((-3.5, -1.0), (-5.5, -3.5))
        gap = (
            -relative * script.draw((3.0, 5.0), (2.2, 3.0)) - relative * trigger / 20
        )  # bumper to bumper [m]
        lane = neighbours[int(rng.integers(0, len(neighbours)))]
        actor, keep_clear = cut_in(
            script, lane, ego_s, ego_speed, relative=relative, gap=gap, trigger=trigger, kind=kind
        )
        clear_ahead = None  # nothing else ahead in the ego's lane
        others = [n for n in neighbours if n != lane]
    else:
        actor = braking_leader(
            script,
            ego_lane,
            ego_s + script.draw((18.0, 28.0), (12.0, 18.0)),
            ego_speed,
            target_speed=script.draw((3.0, 10.0), (0.0, 3.0)),
            deceleration=script.draw((4.0, 6.0), (6.0, 8.0)),
            trigger=trigger,
            kind=kind,
        )
        keep_clear, clear_ahead, others = [], 45.0, neighbours
    script.risk.append(actor)
    if others and rng.random() < 0.3:  # a hard negative beside the event: a cut-in that is aborted
        keep_clear = [*keep_clear, (others[0], ego_s - 10.0, ego_s + 100.0)]
        aborted_cut_in(
            script,
            others[0],
            ego_s,
            ego_speed,
            trigger=int(rng.integers(20, 120)),
            abort_after=int(rng.integers(3, 8)),
        )
    populate(script, ego_lane, ego_s, ego_speed, keep_clear=keep_clear, clear_ahead=clear_ahead)
    shoulder_objects(script, ego_s)


def merge(script: Script) -> None:
    script.choose({"merge": 1.0})
    lanes = main_lanes(script)
    ego_lane = lanes[-1]  # the lane the ramp merges into
    ego_speed = script.draw((20.0, 26.0), (26.0, 30.0))
    ramp_speed = ego_speed - script.draw((2.0, 5.0), (5.0, 7.0))  # slower: the ego has to brake for it
    ego_s, ramp_lane, ramp_s = ramp_placement(
        script, ego_speed, ramp_speed, lead=script.draw((5.0, 13.0), (2.0, 5.0))
    )
    # The ego yields by braking in its lane: a lane change would make the traffic beside it part of the
    # conflict.
    script.ego = script.vehicle(
        ego_lane, ego_s, ego_speed, target_speed=ego_speed + script.uniform(0.0, 2.0), lane_change=False
    )
    actor = script.vehicle(
        ramp_lane, ramp_s, ramp_speed, target_speed=ramp_speed + 2.0, kind=risk_kind(script)
    )
    script.risk.append(actor)
    merge_start = script.layout.param("before") + script.layout.param("converge")
    populate(script, ego_lane, ego_s, ego_speed, clear_ahead=merge_start - ego_s + 40.0)
    shoulder_objects(script, ego_s)


def ramp_placement(
    script: Script, ego_speed: float, ramp_speed: float, lead: float
) -> tuple[float, tuple, float]:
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
    family = script.choose(INTERSECTION_FAMILIES, INTERSECTION_NOVEL)
    time_to_crossing = script.draw((3.0, 5.0), (2.2, 3.0))
    arm = 1 if script.rng.random() < 0.5 else 3
    # The ego turns or goes straight where its path meets no other vehicle's: before a crosswalk.
    walker = family in ("pedestrian_crossing", "cyclist_crossing")
    exit_arm = int(script.rng.choice([1, 2, 3])) if walker else 2
    script.ego, ego_speed = ego_at_intersection(script, time_to_crossing, arm, exit_arm=exit_arm)
    if family == "crossing":  # a vehicle with the right of way crosses the ego's path as it arrives
        script.risk.append(crossing_vehicle(script, arm, time_to_crossing, offset=script.uniform(-4.0, 4.0)))
    elif family == "left_turn_across":  # the oncoming vehicle turns left across the ego without yielding
        # It enters the box 1.5-2.5 s before the ego reaches it: the ego sees it turn across its lane and
        # brakes.
        script.risk.append(left_turner(script, time_to_crossing - script.uniform(1.5, 2.5), yields=False))
    else:  # someone on the crosswalk just before the box: the ego stops for them
        category = "pedestrian" if family == "pedestrian_crossing" else "bicycle"
        script.risk.append(
            crossing_walker(
                script, script.draw((0.5, 2.0), (2.0, 3.0)), ego_speed=ego_speed, category=category
            )
        )
    populate_intersection(script)
    kerb_walkers(script)


def roundabout(script: Script) -> None:
    # A vehicle circulating on the ring reaches the ego's entry as the ego arrives: the ego yields.
    script.choose({"roundabout_entry": 1.0})
    time_to_merge = script.draw((3.0, 5.0), (2.2, 3.0))
    script.ego = ego_at_roundabout(script, time_to_merge)
    script.risk.append(circulating_vehicle(script, time_to_merge, offset=script.uniform(-3.0, 5.0)))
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
    """Confirm the scripted actor as the cause; [a, b] is the ego's reaction to it (its counterfactual).

    The critical frame is the frame of the strongest reaction (largest acceleration gap to the
    counterfactual ego). Rejects the scene on a collision, when hiding the actor changes nothing
    material, when the ego never reacts after the manoeuvre's onset, when its strongest reaction falls
    after a look-alike clip's end (its window is drawn from t_d), or when another actor changed the ego's
    behaviour within the clip.
    """
    if (first_contact(full) >= 0).any():
        raise Rejected("a collision happened")
    counterfactual = confirm_cause(factual, replay, thresholds)
    window = reaction_window(factual, counterfactual, thresholds, onset=script.onset)
    if window is None:
        raise Rejected("the ego never reacted to the scripted actor")
    # The critical frame is one where the risk actor is recorded (RiskBench anchors PIC at its frames).
    recorded = full.get(keys.CLIP_ACTOR_PRESENT)[:, actor_slots[0]]
    critical = strongest_reaction(factual, counterfactual, window, thresholds, allowed=recorded)
    if critical is None:
        raise Rejected("the risk actor is not recorded during the ego's reaction")
    clip = script.clip_window or clip_window(full.batch_size[0], *window, script.rng)
    if script.clip_window is not None and critical > clip[1]:  # a look-alike window is drawn from t_d
        raise Rejected("the ego's strongest reaction falls after the clip's end")
    confirm_no_other_cause(factual, replay, thresholds, perceive="risk", until=clip[1])
    return Event(script.risk, window, critical, clip)


def clip_window(num_frames: int, a: int, b: int, rng) -> tuple[int, int]:
    """A window with some context before a and after b, at most MAX_LENGTH frames long.

    The start of the event always lies inside the window; a long interval may be cut at the
    window's end (the annotation is clipped to the window).
    """
    first = max(0, a - int(rng.integers(*PRE_EVENT)))
    last = min(num_frames - 1, b + int(rng.integers(*POST_EVENT)), first + MAX_LENGTH - 1)
    return first, last
