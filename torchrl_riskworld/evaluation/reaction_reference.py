"""The reaction reference of Table 2: the causal labeller's rule run on the logged clip — it READS THE LOGGED
FUTURE, so it is no baseline and no causal method.

The labels come from the ego's reaction to the risk actor: the frames where the factual ego holds back
compared with a counterfactual replay without that actor
(:func:`~torchrl_riskworld.data.labels.reaction_window`), opened up to ``lead`` seconds earlier but never
before the manoeuvre that the ego answers (:func:`~torchrl_riskworld.data.labels.anticipation_window`); a
collision's actor is positive over the whole clip. A log holds the factual ego only, so
:class:`ReactionReference` puts in the counterfactual's place the *un-reacted ego*: the logged ego on its own
logged path at a constant speed. It then

1. finds the logged ego's reactions with the labeller's own rule (:func:`logged_reactions`);
2. names the actor each reaction answers: the one whose logged box comes nearest the un-reacted ego's box
   (holding its speed and yaw rate from before the reaction, or keeping that speed along the logged path:
   :data:`UNREACTED_PATHS`) over the reaction's first
   seconds, when that is within a gap (:func:`reacted_to`);
3. opens the window up to a look-ahead L before the reaction, and (``opening="actor_change"``) not before the
   actor's manoeuvre under way at the reaction began (:func:`manoeuvre_onset`: the last change of its
   logged acceleration before the reaction), or (``"closing_change"``) not before the last manoeuvre that
   turned it towards the ego (:func:`closing_onset`), as the labeller's window never opens before the
   scripted manoeuvre (an actor that never changes its acceleration, a parked car or a cone, limits
   nothing);
4. flags, like the labeller's collision rule (:func:`~torchrl_riskworld.data.labels.first_contact`), an actor
   whose logged box touches the ego's at some frame, over the whole clip.

Its parameters are chosen on the validation split (:meth:`ReactionReference.fit`), never on a test split.
docs/baselines.md describes the row.

Examples:
    >>> ReactionReference(lead=1.0).threshold  # the reaction starts at most L (+ half a frame) ahead
    -1.025
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.labels import (
    DEFAULT_CAUSAL,
    CausalThresholds,
    EgoTrack,
    active_runs,
    first_contact,
    reaction_window,
)
from torchrl_riskworld.evaluation.clip_scoring import (
    SplitLoader,
    best_threshold,
    by_type,
    fitting_clips,
    method_label,
    slot_values,
)
from torchrl_riskworld.evaluation.rules import box_gaps_within
from torchrl_riskworld.geometry import box_corners, to_ego_frame

#: Look-ahead candidates L of :meth:`ReactionReference.fit` [s]: how long before a reaction its actor is
#: flagged.
LEAD_GRID = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0)
#: Candidates of how much of the reaction's start the actor is looked for over [s].
ATTRIBUTION_GRID = (1.0, 2.0, 3.0, 5.0)
#: Gap candidates g [m]: the reacted-to actor's logged box comes this near the ego's un-reacted box (8-12 m:
#: an ego that brakes behind a car that entered a roundabout's ring ahead of it keeps 4-6 m, and on a ring
#: of 20-24 m radius the un-reacted ego, holding its speed, comes no nearer that car than 8-9 m).
REACH_GRID = (0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 10.0, 12.0)
#: Candidates of the acceleration change that starts an actor's manoeuvre [m/s²] (:func:`manoeuvre_runs`).
CHANGE_GRID = (0.05, 0.1, 0.2)
#: Where a window may open: up to L before the reaction (``"lead"``), and not before the reacted-to actor's
#: manoeuvre began (``"actor_change"``: its last manoeuvre; ``"closing_change"``: its last one that turned
#: it towards the ego, :func:`closing_onset`).
OPENINGS = ("lead", "actor_change", "closing_change")
#: A frame-to-frame change of acceleration under this [m/s²] is none (where a manoeuvre's start is looked for,
#: :func:`manoeuvre_runs`).
STILL = 1e-3
#: How far off the ego's path [m] an actor must be for a manoeuvre straight at the path to count as closing
#: (:func:`closing_onset`); nearer, only one at the ego does. Half a lane and half a car's width: an actor
#: nearer than that is in the ego's lane already, and turning there is following the road (a car that has
#: entered a roundabout's ring ahead of the ego turns towards the line along the ego's heading as the ring
#: curves; with 1 m that turn, 2–3 s after its entry, opened the window on seed 41's and 42's val).
PATH_MARGIN = 2.5
#: An actor whose logged speed stays under this [m/s] over a reaction's attribution frames stands there (a car
#: waiting at a yield line, a parked car, a cone): :func:`reacted_to` takes it for what the ego answers only
#: where the un-reacted ego's box would run into it over those frames (a driver brakes for a standing car in
#: its path, not for one it passes).
STANDING = 0.1
_ACTOR_BOX = (keys.CLIP_ACTOR_HEADING, keys.CLIP_ACTOR_LENGTH, keys.CLIP_ACTOR_WIDTH)  # beside the centre


@dataclass(frozen=True)
class Reaction:
    """One reaction of the logged ego: frames ``start`` … ``end`` (clip indices, inclusive), answering the
    actor in ``slot`` (-1: none) whose logged box came ``gap`` [m] near the un-reacted ego's."""

    start: int
    end: int
    slot: int
    gap: float


def logged_reactions(
    clip: TensorDictBase, thresholds: CausalThresholds = DEFAULT_CAUSAL
) -> list[tuple[int, int]]:
    """Every reaction of the logged ego, in order: the labeller's rule against the un-reacted ego.

    :func:`~torchrl_riskworld.data.labels.reaction_window` compares the logged ego with an ego on the same
    logged path at a constant speed (only the speed's changes are read, so its value does not matter): a run
    of frames where the ego decelerates harder than ``reaction_acceleration`` over which its speed falls by
    more than half of ``material_speed``. The un-reacted ego keeps the logged path, so steering away from a
    path that the log does not hold is not seen.

    Shapes:
        Returns [(start, end), ...] clip frame indices, inclusive.
    """
    speed = clip.get(keys.CLIP_EGO_SPEED).float()
    factual = EgoTrack(clip.get(keys.CLIP_EGO_XY).float(), speed)
    unreacted = EgoTrack(factual.xy, torch.zeros_like(speed))
    reactions, onset = [], 0
    while onset < len(speed) and (window := reaction_window(factual, unreacted, thresholds, onset=onset)):
        reactions.append(window)
        onset = window[1] + 1
    return reactions


def held_motion(clip: TensorDictBase, base: int, steps: Tensor, *, dt: float = DEFAULT_CAUSAL.dt):
    """The un-reacted ego that holds its frame-``base`` speed and yaw rate (a constant turn; straight on when
    it drove straight): it does not follow a swerve that the reaction makes.

    Shapes:
        steps: [K] clip frame indices. Returns (xy [K, 2] [m], heading [K] [rad]).
    """
    xy = clip.get(keys.CLIP_EGO_XY).float()[base]
    heading = clip.get(keys.CLIP_EGO_HEADING).float()[base]
    speed = clip.get(keys.CLIP_EGO_SPEED).float()[base]
    turn = clip.get(keys.CLIP_EGO_YAW_RATE).float()[base]
    elapsed = (steps - base).float() * dt  # [K]
    headings = heading + turn * elapsed
    if abs(float(turn)) < 1e-4:  # straight on
        travelled = (speed * elapsed).unsqueeze(-1) * torch.stack((heading.cos(), heading.sin()))
    else:  # along the circle of radius speed / turn
        radius = speed / turn
        travelled = radius * torch.stack((headings.sin() - heading.sin(), heading.cos() - headings.cos()), -1)
    return xy + travelled, headings


def logged_path(clip: TensorDictBase, base: int, steps: Tensor, *, dt: float = DEFAULT_CAUSAL.dt):
    """The un-reacted ego that keeps its frame-``base`` speed along the logged ego's path (the road's curve:
    a roundabout's ring, a turn whose curvature changes), straight on beyond the path's logged end.

    Shapes:
        steps: [K] clip frame indices. Returns (xy [K, 2] [m], heading [K] [rad]).
    """
    heading = clip.get(keys.CLIP_EGO_HEADING).float()
    # The logged path, continued 10 km straight on along the last heading.
    onward = torch.stack((heading[-1].cos(), heading[-1].sin()))
    xy = clip.get(keys.CLIP_EGO_XY).float()
    xy, heading = torch.cat((xy, xy[-1:] + 1e4 * onward)), torch.cat((heading, heading[-1:]))
    arc = torch.cat((xy.new_zeros(1), torch.linalg.vector_norm(xy.diff(dim=0), dim=-1).cumsum(0)))  # [T + 1]
    target = arc[base] + clip.get(keys.CLIP_EGO_SPEED).float()[base] * (steps - base).float() * dt  # [K]
    # The segment [i, i + 1] holding each target arc length.
    i = (torch.searchsorted(arc, target, right=True) - 1).clamp(0, len(arc) - 2)
    within = ((target - arc[i]) / (arc[i + 1] - arc[i]).clamp_min(1e-9)).clamp(0.0, 1.0)
    return xy[i] + within.unsqueeze(-1) * (xy[i + 1] - xy[i]), heading[i]


#: The un-reacted ego's two paths, which bracket the road a log does not hold: its motion held, and the
#: logged path at its speed.
UNREACTED_PATHS = (held_motion, logged_path)


def reacted_to(
    clip: TensorDictBase, start: int, frames: int, within: float = math.inf, *, dt: float = DEFAULT_CAUSAL.dt
) -> tuple[int, float]:
    """The actor a reaction starting at frame ``start`` answers, and how near it came [m].

    The un-reacted ego leaves its box of frame ``start - 1`` (the last frame before it reacts) at that frame's
    speed and yaw rate, or that speed along the logged path, whichever comes nearer
    (:data:`UNREACTED_PATHS`); over frames ``start`` … ``start + frames`` the actor
    whose logged box comes nearest it, while ahead of its centre, is the one (an actor alongside or behind is
    not what an ego brakes for); between equally near actors, the one that comes that near first. An actor
    that stands over those frames (:data:`STANDING`) counts only where the un-reacted ego's box touches it:
    the ego passes a car waiting beside its path (at a roundabout's other entry, 4–8 m from the ring) at the
    same distance as it keeps behind a car it brakes for. Gaps are exact up to ``within``
    (:func:`~torchrl_riskworld.evaluation.rules.box_gaps_within`).

    Returns:
        ``(slot, gap)``; ``(-1, inf)`` when no actor is logged ahead then.
    """
    present = clip.get(keys.CLIP_ACTOR_PRESENT)
    T, M = present.shape
    base = max(start - 1, 0)
    steps = torch.arange(start, min(start + frames, T - 1) + 1)
    xy = clip.get(keys.CLIP_ACTOR_XY).float()[steps]  # [K, M, 2]
    actors = box_corners(xy, *(clip.get(key).float()[steps] for key in _ACTOR_BOX))  # [K, M, 4, 2]
    size = [
        clip.get(key).float()[base].expand(len(steps)) for key in (keys.CLIP_EGO_LENGTH, keys.CLIP_EGO_WIDTH)
    ]
    speed = torch.linalg.vector_norm(clip.get(keys.CLIP_ACTOR_VELOCITY).float()[steps], dim=-1)  # [K, M]
    standing = ((speed < STANDING) | ~present[steps]).all(0)  # [M]
    gap = torch.full(present[steps].shape, math.inf)
    for path in UNREACTED_PATHS:  # the nearer of the two
        moved, heading = path(clip, base, steps, dt=dt)  # [K, 2], [K]
        ego = box_corners(moved, heading, *size)  # [K, 4, 2]
        ahead = to_ego_frame(xy, moved.unsqueeze(1), heading.unsqueeze(1))[..., 0] > 0
        gaps = box_gaps_within(ego.unsqueeze(1), actors, within).masked_fill(
            ~(present[steps] & ahead), math.inf
        )
        gap = torch.minimum(gap, gaps)
    gap = gap.masked_fill(standing & (gap > 0.0), math.inf)
    nearest, when = gap.amin(0), gap.argmin(0)  # [M]: each actor's smallest gap, the first step reaching it
    if M == 0 or not torch.isfinite(nearest).any():
        return -1, math.inf
    when = when.masked_fill(nearest > nearest.min(), len(steps))
    slot = int(when.argmin())
    return slot, float(nearest[slot])


def manoeuvre_runs(
    clip: TensorDictBase, slot: int, before: int, *, change: float, lag: int, dt: float = DEFAULT_CAUSAL.dt
) -> tuple[Tensor, list[tuple[int, int]]]:
    """The actor's logged acceleration and its manoeuvres up to frame ``before``.

    The actor manoeuvres at frame s when its logged acceleration (world frame, from its logged velocities)
    differs from that of one of the ``lag`` frames before by more than ``change`` [m/s²]; a run of such frames
    starts up to ``lag - 1`` frames earlier, on the first of them whose acceleration already changed from
    the frame before (by more than :data:`STILL`; both logged): a smooth cue changes by less than
    ``change`` over its first frames, and a step on an otherwise steady acceleration starts its run at the
    step (where the acceleration was changing anyway, on a curve or behind a leader, a run starts ``lag - 1``
    frames early). Runs of such frames at most ``lag`` frames apart are one manoeuvre (a ramp's change can
    dip under ``change`` for as long as the change is measured over: a minimum-jerk cue's, near its largest
    acceleration, for 2–3 frames); runs further apart are not (the shared start of a look-alike scene, 0.3 s
    or more before its decision, is a manoeuvre of its own); runs are merged before their starts move back,
    so two may end up less than ``lag`` frames apart. Frames where the actor is not logged do not count.

    Shapes:
        Returns (acceleration [T, 2] [m/s²], [(first, last), ...] clip frame indices, inclusive, in order).
    """
    velocity = clip.get(keys.CLIP_ACTOR_VELOCITY).float()[:, slot]  # [T, 2]
    present = clip.get(keys.CLIP_ACTOR_PRESENT)[:, slot]
    acceleration = torch.diff(velocity, dim=0, prepend=velocity[:1]) / dt  # [T, 2]
    logged = present & torch.cat((present[:1], present[:-1]))  # the frame and the one before it
    changing = torch.zeros_like(present)
    for k in range(1, min(lag, len(present) - 1) + 1):  # against each of the lag frames before
        delta = torch.linalg.vector_norm(acceleration[k:] - acceleration[:-k], dim=-1)
        changing[k:] |= (delta > change) & logged[k:] & logged[:-k]
    # A change measured against a frame up to `lag` before may have begun on any frame since, so each run's
    # start moves back over the frames that "stepped": whose acceleration, and the frame before's, are both
    # measured (from two logged velocities each; frame 0's is none) and differ by more than STILL.
    stepped = torch.zeros_like(present)
    stepped[2:] = (
        (torch.linalg.vector_norm(torch.diff(acceleration[1:], dim=0), dim=-1) > STILL)
        & logged[2:]
        & logged[1:-1]
    )
    runs = []
    for first, last in active_runs(changing[: before + 1], max_gap=lag):
        start = first
        while start > max(2, first - lag + 1) and stepped[start - 1]:
            start -= 1
        runs.append((start, last))
    return acceleration, runs


def manoeuvre_onset(
    clip: TensorDictBase, slot: int, before: int, *, change: float, lag: int, dt: float = DEFAULT_CAUSAL.dt
) -> int | None:
    """The first frame of the actor's last manoeuvre (:func:`manoeuvre_runs`) that began at or before frame
    ``before``.

    Returns:
        A clip frame index, or None when the actor held its acceleration throughout.
    """
    runs = manoeuvre_runs(clip, slot, before, change=change, lag=lag, dt=dt)[1]
    return runs[-1][0] if runs else None


def closing_onset(
    clip: TensorDictBase,
    slot: int,
    before: int,
    *,
    change: float,
    lag: int,
    toward: float = 0.1,
    dt: float = DEFAULT_CAUSAL.dt,
) -> int | None:
    """The first frame of the actor's last manoeuvre begun at or before frame ``before`` that turned it
    towards the ego or its path.

    A manoeuvre (:func:`manoeuvre_runs`) turns the actor towards the ego when its acceleration change
    against the frame before the manoeuvre, at its largest over the manoeuvre, points by more than ``toward``
    [m/s²] at the ego's logged position of frame ``before``, or, for an actor ahead of the ego and more than
    :data:`PATH_MARGIN` off its path where the manoeuvre begins, straight at that path (the line through the
    ego's position along its heading then: a slower car ahead may be behind where the ego is when it reacts),
    both from the actor's position where the manoeuvre begins: speeding up towards a conflict
    point ahead, drifting towards the ego's lane, pulling out into it ahead of the ego. A manoeuvre that
    slows it or turns it away (yielding, correcting, a car taking its speed on a ring it has entered) does
    not open a window: on a look-alike scene that is the shared start, and the actor's settling after its
    cue, which :func:`manoeuvre_onset` would take for the manoeuvre the ego answers.

    Returns:
        A clip frame index, or None when no manoeuvre turned the actor towards the ego or its path.
    """
    acceleration, runs = manoeuvre_runs(clip, slot, before, change=change, lag=lag, dt=dt)
    present = clip.get(keys.CLIP_ACTOR_PRESENT)[:, slot]
    xy = clip.get(keys.CLIP_ACTOR_XY).float()[:, slot]
    ego_xy = clip.get(keys.CLIP_EGO_XY).float()
    ego_heading = clip.get(keys.CLIP_EGO_HEADING).float()

    def closing(first: int, last: int) -> bool:
        if first < 2 or not present[first - 2 : first].all():  # no logged acceleration before the manoeuvre
            return False
        offset = xy[first] - ego_xy[before]  # from the ego at the reaction to the actor
        directions = [-offset / torch.linalg.vector_norm(offset).clamp_min(1e-6)]
        # The ego's path as it was when the manoeuvre began (a slower actor ahead of the ego then can be
        # behind where the ego is when it reacts).
        along = torch.stack((torch.cos(ego_heading[first]), torch.sin(ego_heading[first])))
        relative = xy[first] - ego_xy[first]  # from the ego then to the actor
        across = relative - (relative @ along) * along  # from the ego's path to the actor
        if float(relative @ along) > 0.0 and float(torch.linalg.vector_norm(across)) > PATH_MARGIN:
            directions.append(-across / torch.linalg.vector_norm(across))
        changes = acceleration[first : last + 1] - acceleration[first - 1]  # [run, 2]
        return max(float((changes @ direction).max()) for direction in directions) > toward

    return next((first for first, last in reversed(runs) if closing(first, last)), None)


@dataclass(frozen=True)
class ReactionReference:
    """Reaction reference — it READS THE LOGGED FUTURE, so it is no baseline and no causal method.

    Flags actor i at frame t when the logged ego reacts to i (:func:`logged_reactions`, :func:`reacted_to`:
    i's logged box comes within ``gap`` of the un-reacted ego's over the reaction's first ``attribution``
    seconds) at some frame in [t, t + L] or is reacting to it at t; with ``opening="actor_change"`` not before
    i's manoeuvre under way at the reaction began (:func:`manoeuvre_onset`), with ``"closing_change"`` not
    before i's last manoeuvre that turned it towards the ego (:func:`closing_onset`), and never before i is
    first logged. An actor whose logged box touches the ego's
    (:func:`~torchrl_riskworld.data.labels.first_contact`) is flagged on every frame. It mirrors how the
    labels are made, with the un-reacted ego in the counterfactual replay's place, to show how far the labels
    are learnable from the logged future.

    Args:
        lead: look-ahead L [s] (chosen on val by :meth:`fit`, like ``gap``, ``attribution``, ``opening`` and
            ``change``).
        gap: g [m].
        attribution: how much of the reaction's start the reacted-to actor is looked for over [s].
        opening: one of :data:`OPENINGS`.
        change: acceleration change that starts an actor's manoeuvre [m/s²] (read by the openings other than
            ``"lead"``).
        change_lag: frames over which that change is measured.
        thresholds: the labeller's reaction thresholds.
        perception: which actors are listed (the perceived ones); their futures are ground truth.
        parameters: what :meth:`fit` chose, stored beside the scores.
    """

    lead: float = 1.0
    gap: float = 2.0
    attribution: float = 2.0
    opening: str = "actor_change"
    change: float = 0.2
    change_lag: int = 3
    thresholds: CausalThresholds = DEFAULT_CAUSAL
    perception: str = "camera"
    parameters: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.opening not in OPENINGS:
            raise ValueError(f"opening must be one of {OPENINGS}, got {self.opening!r}")

    @property
    def name(self) -> str:
        return method_label("Reaction reference (reads the logged future)", self.perception)

    @property
    def threshold(self) -> float:
        return self.threshold_for(self.lead)

    def threshold_for(self, lead: float) -> float:
        """Scores are −(seconds until the reaction); half a frame of slack keeps the grid's L exact."""
        return -round(lead + self.thresholds.dt / 2, 6)

    def reactions(self, clip: TensorDictBase, within: float = math.inf) -> list[Reaction]:
        """The logged ego's reactions, each with the actor it answers (any gap; exact up to ``within``)."""
        frames = round(self.attribution / self.thresholds.dt)
        return [
            Reaction(start, end, *reacted_to(clip, start, frames, within, dt=self.thresholds.dt))
            for start, end in logged_reactions(clip, self.thresholds)
        ]

    def scores_from(self, clip: TensorDictBase, reactions: Sequence[Reaction]) -> Tensor:
        """−(seconds until the reaction) of each reacted-to actor, 0 during the reaction, +inf for a contact.

        A frame from the window's earliest opening (the actor's manoeuvre or first logged frame) to the
        reaction's end gets −(start − t)·dt; every other frame −inf; flags are ``score >= threshold``.

        Shapes:
            Returns [T, M].
        """
        present = clip.get(keys.CLIP_ACTOR_PRESENT)
        T, M = present.shape
        scores = torch.full((T, M), -math.inf, dtype=torch.float64)
        frame = torch.arange(T)
        seen = present.to(torch.int8).cummax(dim=0).values.bool()  # logged at or before t
        for reaction in reactions:
            if reaction.slot < 0 or reaction.gap > self.gap:
                continue
            opens = 0  # an actor without a manoeuvre: only L limits the window
            if self.opening != "lead":
                onset = (manoeuvre_onset if self.opening == "actor_change" else closing_onset)(
                    clip,
                    reaction.slot,
                    reaction.start,
                    change=self.change,
                    lag=self.change_lag,
                    dt=self.thresholds.dt,
                )
                opens = 0 if onset is None else onset
            inside = (frame >= opens) & (frame <= reaction.end) & seen[:, reaction.slot]
            until = -(reaction.start - frame).clamp_min(0).double() * self.thresholds.dt
            column = scores[:, reaction.slot]
            scores[:, reaction.slot] = torch.where(inside, torch.maximum(column, until), column)
        if M:
            scores[:, first_contact(clip) >= 0] = math.inf
        return scores

    def scores(self, clip: TensorDictBase, annotation=None) -> Tensor:
        """:meth:`scores_from` this reference's reactions. Shapes: returns [T, M]."""
        return self.scores_from(clip, self.reactions(clip, self.gap))

    def flags(self, clip: TensorDictBase, annotation=None) -> Tensor:
        return self.scores(clip, annotation) >= self.threshold

    @classmethod
    def fit(
        cls,
        clips: SplitLoader,
        metadata,
        *,
        perception: str = "camera",
        val_split: str = "val",
        leads: Sequence[float] = LEAD_GRID,
        gaps: Sequence[float] = REACH_GRID,
        attributions: Sequence[float] = ATTRIBUTION_GRID,
        openings: Sequence[str] = OPENINGS,
        changes: Sequence[float] = CHANGE_GRID,
        **kwargs,
    ) -> ReactionReference:
        """The reference with the (opening, change, attribution, g, L) of the grids that maximises All-F1 on
        ``clips(val_split)`` (``change`` matters to the openings that read the actor's manoeuvres only).

        Ties go to the first opening, then the first change, the first attribution, the first g and the first
        L, in the grids' order.
        """
        if not (leads and gaps and attributions and openings and changes):
            raise ValueError("every grid of ReactionReference.fit needs at least one value")
        val = fitting_clips(clips(val_split), val_split)
        best = None
        for attribution in attributions:
            found = [
                (clip, annotation, cls(attribution=attribution, **kwargs).reactions(clip, max(gaps)))
                for clip, annotation in val
            ]
            for opening in openings:
                for change in changes if opening != "lead" else changes[:1]:
                    for gap in gaps:
                        rule = cls(
                            opening=opening,
                            attribution=attribution,
                            gap=gap,
                            change=change,
                            perception=perception,
                            **kwargs,
                        )
                        scores = by_type(
                            (annotation, slot_values(clip, rule.scores_from(clip, reactions), perception))
                            for clip, annotation, reactions in found
                        )
                        index, f1 = best_threshold(
                            scores, metadata, [rule.threshold_for(lead) for lead in leads]
                        )
                        key = (
                            f1,
                            -openings.index(opening),
                            -changes.index(change),
                            -attributions.index(attribution),
                            -gaps.index(gap),
                        )
                        if best is None or key > best[0]:
                            best = (key, replace(rule, lead=leads[index]))
        (f1, *_), rule = best
        chosen = {
            "opening": rule.opening,
            "lead_s": rule.lead,
            "gap_m": rule.gap,
            "attribution_s": rule.attribution,
            "change_mps2": None if rule.opening == "lead" else rule.change,
            "chosen_on": val_split,
            "val_all_f1": f1,
            "leads": list(leads),
            "gaps": list(gaps),
            "attributions": list(attributions),
            "changes": list(changes),
        }
        return replace(rule, parameters=chosen)


__all__ = [
    "ATTRIBUTION_GRID",
    "CHANGE_GRID",
    "LEAD_GRID",
    "OPENINGS",
    "PATH_MARGIN",
    "REACH_GRID",
    "Reaction",
    "ReactionReference",
    "logged_reactions",
    "closing_onset",
    "manoeuvre_onset",
    "manoeuvre_runs",
    "UNREACTED_PATHS",
    "held_motion",
    "logged_path",
    "reacted_to",
]
