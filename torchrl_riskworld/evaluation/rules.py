"""The TTC rule and the future-aware reference of Table 2: a score per (frame, actor), a threshold chosen on
val.

:class:`TTCRule` is the old present-frame labeller run on perceived states (it reads frame t only);
:class:`FutureReference` reads the *logged future* and exists only to show that the labels are
learnable in principle. Both choose their parameters on the validation split (:meth:`fit`), never on
a test split; ``scores >= threshold`` are their flags. docs/baselines.md describes both.

Examples:
    >>> rule = TTCRule(tau=2.5)
    >>> rule.name, rule.threshold  # flagged when -TTC >= -(τ - step / 2), i.e. TTC < τ on its 0.1 s grid
    ('TTC rule', -2.45)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data import detectors
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.evaluation.clip_scoring import (
    SplitLoader,
    best_threshold,
    by_type,
    fitting_clips,
    method_label,
    scores_of,
    slot_values,
)
from torchrl_riskworld.geometry import box_corners, box_gap, constant_velocity_ttc, distance, to_ego_frame

#: τ candidates of :meth:`TTCRule.fit` [s].
TAU_GRID = tuple(round(1.0 + 0.25 * i, 2) for i in range(21))  # 1.0 … 6.0
#: Look-ahead candidates F of :meth:`FutureReference.fit` [s].
FUTURE_HORIZONS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0)
#: Gap candidates g of :meth:`FutureReference.fit` [m].
GAP_GRID = (0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 7.5, 10.0)
_OBSTACLE = keys.OBJECT_CATEGORIES.index("obstacle")


def _per_slot(value: Tensor, M: int) -> Tensor:
    # [T, *] -> [T, M, *], the ego's value beside every actor slot
    return value.unsqueeze(1).expand(value.shape[0], M, *value.shape[1:])


def _half_diagonal(length: Tensor, width: Tensor) -> Tensor:
    return torch.sqrt(length**2 + width**2) / 2


def _closest_approach(offset: Tensor, velocity: Tensor, horizon: float) -> Tensor:
    # min over s in [0, horizon] of |offset + velocity * s| [m]; offset, velocity: [*, 2].
    speed2 = (velocity * velocity).sum(-1).clamp_min(1e-12)
    s = (-(offset * velocity).sum(-1) / speed2).clamp(0.0, horizon)
    return distance(offset + velocity * s.unsqueeze(-1))


def perceived_ttc(
    clip: TensorDictBase, perception: str = "camera", *, horizon: float = 5.0, step: float = 0.1
) -> Tensor:
    """Constant-velocity box TTC between the ego and each perceived actor, from its perceived state.

    The ego's box moves at its speed along its heading, the actor's at its perceived velocity with
    its recorded heading and size (:func:`~torchrl_riskworld.geometry.constant_velocity_ttc`).
    Actors not perceived, or whose perceived centre is behind the ego's, get +inf.

    Shapes:
        clip: batch size [T] with M actor slots. Returns [T, M] [s].
    """
    mask, xy, velocity = perceived(clip, perception)
    T, M = mask.shape
    heading = clip.get(keys.CLIP_EGO_HEADING).float()
    ego_velocity = detectors.ego_velocity(clip).float()  # [T, 2]
    ego = [
        _per_slot(v, M)
        for v in (
            clip.get(keys.CLIP_EGO_XY).float(),
            heading,
            ego_velocity,
            clip.get(keys.CLIP_EGO_LENGTH).float(),
            clip.get(keys.CLIP_EGO_WIDTH).float(),
        )
    ]
    actor = [
        xy.float(),
        clip.get(keys.CLIP_ACTOR_HEADING).float(),
        velocity.float(),
        clip.get(keys.CLIP_ACTOR_LENGTH).float(),
        clip.get(keys.CLIP_ACTOR_WIDTH).float(),
    ]
    ahead = to_ego_frame(actor[0], ego[0], ego[1])[..., 0] >= 0
    # Exact pre-filter: the boxes keep their headings, so they can meet within the horizon only if
    # their enclosing circles do; only those pairs are stepped through.
    reach = _half_diagonal(*ego[3:]) + _half_diagonal(*actor[3:])
    candidate = (
        mask & ahead & (_closest_approach(actor[0] - ego[0], actor[2] - ego[2], horizon) <= reach + 1e-3)
    )
    ttc = torch.full((T, M), math.inf)
    if candidate.any():
        ttc[candidate] = constant_velocity_ttc(
            *(v[candidate] for v in ego + actor), horizon=horizon, step=step
        )
    return ttc


def box_gaps_within(corners_a: Tensor, corners_b: Tensor, within: float) -> Tensor:
    """:func:`~torchrl_riskworld.geometry.box_gap` where it can be ≤ ``within`` [m], a lower bound of it
    elsewhere.

    The lower bound (centre distance minus both half diagonals) exceeds ``within`` wherever it is used,
    so a comparison ``gap <= g`` with ``g <= within`` is exact; only the near pairs are measured.

    Shapes:
        corners_a, corners_b: [*, 4, 2] [m], broadcastable. Returns [*] [m].
    """
    corners_a, corners_b = torch.broadcast_tensors(corners_a, corners_b)

    def radius(corners: Tensor) -> Tensor:  # half the diagonal, corners 0 and 2 being opposite
        return distance(corners[..., 0, :], corners[..., 2, :]) / 2

    gap = distance(corners_a.mean(-2), corners_b.mean(-2)) - radius(corners_a) - radius(corners_b)
    near = gap <= within
    gap[near] = box_gap(corners_a[near], corners_b[near])
    return gap


def corridor_nearest(
    clip: TensorDictBase, xy: Tensor, candidate: Tensor, *, margin: float, reach: float
) -> Tensor:
    """Per frame, the nearest candidate ahead inside the ego's corridor (the ego's leader, when all are
    candidates).

    Inside the corridor: 0 < x < ``reach`` [m] and |y| < (ego width + actor width) / 2 + ``margin`` [m]
    in the ego frame.

    Shapes:
        xy: [T, M, 2] [m]; candidate: [T, M] bool. Returns [T] int64 slots, -1 where there is none.
    """
    local = to_ego_frame(
        xy.float(),
        clip.get(keys.CLIP_EGO_XY).float().unsqueeze(1),
        clip.get(keys.CLIP_EGO_HEADING).float().unsqueeze(1),
    )  # [T, M, 2]
    half_width = (
        clip.get(keys.CLIP_EGO_WIDTH).float().unsqueeze(1) + clip.get(keys.CLIP_ACTOR_WIDTH).float()
    ) / 2
    inside = (
        candidate
        & (local[..., 0] > 0)
        & (local[..., 0] < reach)
        & (local[..., 1].abs() < half_width + margin)
    )
    if inside.shape[1] == 0:
        return torch.full((inside.shape[0],), -1, dtype=torch.int64)
    nearest = local[..., 0].masked_fill(~inside, math.inf).argmin(dim=1)
    return torch.where(inside.any(dim=1), nearest, torch.full_like(nearest, -1))


def _slot_is(slot: Tensor, M: int) -> Tensor:
    # [T] slots (-1: none) -> [T, M] bool
    return slot.unsqueeze(1) == torch.arange(M)


@dataclass(frozen=True)
class TTCRule:
    """The present-frame TTC rule: what the old labeller did, on perceived states at frame t.

    A perceived actor is flagged at t when its constant-velocity box TTC with the ego
    (:func:`perceived_ttc`) is below ``tau``, or when the ego decelerates harder than ``braking``
    and the actor is its leader (:func:`corridor_nearest` over the perceived actors), or when it is
    the nearest in-lane static obstacle (category ``"obstacle"``) and its TTC has once been below
    ``obstacle_ttc``: that flag is latched until the ego has passed it.

    Args:
        tau: TTC threshold τ [s] (chosen on val by :meth:`fit`).
        perception: ``"camera"`` or ``"oracle"`` (:func:`~torchrl_riskworld.data.perception.perceived`).
        braking: deceleration that makes the leader risky [m/s²].
        corridor_margin: corridor half width beyond the two half widths [m].
        leader_range: farthest leader considered [m] (obstacles: any distance ahead).
        obstacle_ttc: TTC below which the nearest in-lane obstacle is latched [s].
        horizon: how far the TTC looks ahead [s].
        step: time resolution of the TTC [s].
        parameters: what :meth:`fit` chose, stored beside the scores.
    """

    tau: float = 2.5
    perception: str = "camera"
    braking: float = 1.5
    corridor_margin: float = 0.5
    leader_range: float = 40.0
    obstacle_ttc: float = 4.0
    horizon: float = 5.0
    step: float = 0.1
    parameters: dict = field(default_factory=dict, compare=False)

    @property
    def name(self) -> str:
        return method_label("TTC rule", self.perception)

    @property
    def threshold(self) -> float:
        """Flags are ``scores >= threshold``: TTC ≤ τ − step / 2, i.e. TTC < τ on the TTC's time grid."""
        return self.threshold_for(self.tau)

    def threshold_for(self, tau: float) -> float:
        return -round(tau - self.step / 2, 6)

    def scores(self, clip: TensorDictBase, annotation=None) -> Tensor:
        """−TTC [s] of each perceived actor; +inf when flagged whatever τ (braking leader, latched obstacle).

        Shapes:
            Returns [T, M]; −inf where the actor is not perceived or never collides within the horizon.
        """
        mask, xy, _ = perceived(clip, self.perception)
        ttc = perceived_ttc(clip, self.perception, horizon=self.horizon, step=self.step)
        always = self._braking_leader(clip, mask, xy) | self._latched_obstacle(clip, mask, xy, ttc)
        return (-ttc).masked_fill(always & mask, math.inf).masked_fill(~mask, -math.inf)

    def flags(self, clip: TensorDictBase, annotation=None) -> Tensor:
        return self.scores(clip, annotation) >= self.threshold

    def _braking_leader(self, clip: TensorDictBase, mask: Tensor, xy: Tensor) -> Tensor:
        leader = corridor_nearest(clip, xy, mask, margin=self.corridor_margin, reach=self.leader_range)
        braking = clip.get(keys.CLIP_EGO_ACCELERATION).float() < -self.braking  # [T]
        return braking.unsqueeze(1) & _slot_is(leader, mask.shape[1])

    def _latched_obstacle(self, clip: TensorDictBase, mask: Tensor, xy: Tensor, ttc: Tensor) -> Tensor:
        obstacle = mask & (clip.get(keys.CLIP_ACTOR_CATEGORY) == _OBSTACLE)
        nearest = corridor_nearest(clip, xy, obstacle, margin=self.corridor_margin, reach=math.inf)
        trigger = _slot_is(nearest, mask.shape[1]) & (ttc < self.obstacle_ttc)  # [T, M]
        latched = trigger.to(torch.int8).cummax(dim=0).values.bool()  # causal: frames <= t
        local_x = to_ego_frame(
            xy.float(),
            clip.get(keys.CLIP_EGO_XY).float().unsqueeze(1),
            clip.get(keys.CLIP_EGO_HEADING).float().unsqueeze(1),
        )[..., 0]
        reach = (
            clip.get(keys.CLIP_EGO_LENGTH).float().unsqueeze(1) + clip.get(keys.CLIP_ACTOR_LENGTH).float()
        ) / 2
        return latched & mask & (local_x >= -reach)

    @classmethod
    def fit(
        cls,
        clips: SplitLoader,
        metadata,
        *,
        perception: str = "camera",
        val_split: str = "val",
        grid: Sequence[float] = TAU_GRID,
        **kwargs,
    ) -> TTCRule:
        """The rule with the τ of ``grid`` that maximises All-F1 on ``clips(val_split)`` (ties: the smallest
        τ).

        Args:
            clips: ``split -> [(clip, annotation)]``; only ``val_split`` is read.
            metadata: the dataset directory (RiskBench metadata of those clips).
            perception, kwargs: the rule's other fields.
        """
        rule = cls(perception=perception, **kwargs)
        scores = scores_of(rule, fitting_clips(clips(val_split), val_split))
        index, f1 = best_threshold(scores, metadata, [rule.threshold_for(tau) for tau in grid])
        chosen = {"tau": grid[index], "chosen_on": val_split, "val_all_f1": f1, "grid": list(grid)}
        return replace(rule, tau=grid[index], parameters=chosen)


#: How :class:`FutureReference` moves the ego over the look-ahead.
EGO_MOTIONS = ("logged", "constant_velocity")


@dataclass(frozen=True)
class FutureReference:
    """Future-aware reference — it READS THE LOGGED FUTURE, so it is no baseline and no causal method.

    Flags the perceived actor i at t when, over frames t … t + F, its *logged* ground-truth box comes
    within ``gap`` of the ego's box, and it is the perceived actor that comes closest. The ego's box
    follows its logged track (``ego="logged"``) or its constant-velocity extrapolation from t
    (``"constant_velocity"``: where the ego would have gone without reacting). It exists to show that
    the labels are learnable from where the actors go next: it should score high where present-frame
    rules score low.

    Args:
        horizon: look-ahead F [s] (chosen on val by :meth:`fit`, like ``gap`` and ``ego``).
        gap: g [m].
        ego: one of :data:`EGO_MOTIONS`.
        perception: which actors are candidates at t (the listed ones); their futures are ground truth.
        fps: frames per second of the clips.
        parameters: what :meth:`fit` chose, stored beside the scores.
    """

    horizon: float = 2.0
    gap: float = 1.0
    ego: str = "logged"
    perception: str = "camera"
    fps: int = 20
    parameters: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.ego not in EGO_MOTIONS:
            raise ValueError(f"ego must be one of {EGO_MOTIONS}, got {self.ego!r}")

    @property
    def name(self) -> str:
        return method_label("Future-aware reference (reads the logged future)", self.perception)

    @property
    def threshold(self) -> float:
        return -self.gap

    def _steps(self, horizon: float) -> int:
        return round(horizon * self.fps)

    def future_gaps(
        self, clip: TensorDictBase, horizons: Sequence[float], within: float = math.inf
    ) -> dict[float, Tensor]:
        """Per look-ahead F, the smallest box gap between each actor's logged box and the ego's over t … t + F
        [m].

        Gaps are exact up to ``within`` [m] and lower bounds beyond (:func:`box_gaps_within`).

        Shapes:
            Returns ``{F: [T, M]}``; +inf where the actor is absent over the whole look-ahead.
        """
        present = clip.get(keys.CLIP_ACTOR_PRESENT)
        T, M = present.shape
        actors = box_corners(
            clip.get(keys.CLIP_ACTOR_XY).float(),
            clip.get(keys.CLIP_ACTOR_HEADING).float(),
            clip.get(keys.CLIP_ACTOR_LENGTH).float(),
            clip.get(keys.CLIP_ACTOR_WIDTH).float(),
        )
        ego_xy, heading = clip.get(keys.CLIP_EGO_XY).float(), clip.get(keys.CLIP_EGO_HEADING).float()
        length, width = clip.get(keys.CLIP_EGO_LENGTH).float(), clip.get(keys.CLIP_EGO_WIDTH).float()
        W = max(self._steps(h) for h in horizons)
        if self.ego == "logged":  # the gap at frame s serves every anchor t <= s: one gap per frame
            gap = box_gaps_within(
                box_corners(ego_xy, heading, length, width).unsqueeze(1), actors, within
            )  # [T, M]
            padded = torch.cat(
                (gap.masked_fill(~present, math.inf), gap.new_full((W, M), math.inf))
            )  # [T + W, M]
            return {
                h: padded[: T + self._steps(h)].unfold(0, self._steps(h) + 1, 1).amin(-1) for h in horizons
            }
        future = torch.arange(T).unsqueeze(1) + torch.arange(W + 1)  # [T, W + 1] frame t + k
        logged = (future < T).unsqueeze(-1) & present[future.clamp_max(T - 1)]  # [T, W + 1, M]
        seconds = torch.arange(W + 1, dtype=ego_xy.dtype) / self.fps
        velocity = detectors.ego_velocity(clip).float()  # [T, 2]
        moved = ego_xy.unsqueeze(1) + velocity.unsqueeze(1) * seconds.view(1, W + 1, 1)  # [T, W + 1, 2]
        ego = box_corners(
            moved,
            heading.unsqueeze(1).expand(T, W + 1),
            length.unsqueeze(1).expand(T, W + 1),
            width.unsqueeze(1).expand(T, W + 1),
        )  # [T, W + 1, 4, 2]
        gap = box_gaps_within(ego.unsqueeze(2), actors[future.clamp_max(T - 1)], within).masked_fill(
            ~logged, math.inf
        )
        closest = gap.cummin(dim=1).values  # [T, W + 1, M]: the smallest over steps 0 … k
        return {h: closest[:, self._steps(h)] for h in horizons}

    def scores_from_gap(self, clip: TensorDictBase, gap: Tensor) -> Tensor:
        """−gap [m] of the perceived actor with the smallest future gap; −inf for the others.

        Shapes:
            gap: [T, M] from :meth:`future_gaps`. Returns [T, M].
        """
        gap = gap.masked_fill(~perceived(clip, self.perception)[0], math.inf)
        out = torch.full_like(gap, -math.inf)
        if gap.shape[1] == 0:
            return out
        nearest = gap.argmin(dim=1, keepdim=True)  # [T, 1]
        return out.scatter(1, nearest, -gap.gather(1, nearest))

    def scores(self, clip: TensorDictBase, annotation=None) -> Tensor:
        """:meth:`scores_from_gap` at this reference's look-ahead. Shapes: returns [T, M]."""
        return self.scores_from_gap(clip, self.future_gaps(clip, [self.horizon], self.gap)[self.horizon])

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
        horizons: Sequence[float] = FUTURE_HORIZONS,
        gaps: Sequence[float] = GAP_GRID,
        egos: Sequence[str] = EGO_MOTIONS,
        **kwargs,
    ) -> FutureReference:
        """The reference with the (ego, F, g) of the grids that maximises All-F1 on ``clips(val_split)``.

        Ties go to the first ego motion, then the first F, then the first g, in the grids' order.
        """
        val = fitting_clips(clips(val_split), val_split)
        best = None
        for ego in egos:
            rule = cls(ego=ego, perception=perception, **kwargs)
            by_clip = [
                (clip, annotation, rule.future_gaps(clip, horizons, max(gaps))) for clip, annotation in val
            ]
            for horizon in horizons:
                scores = by_type(
                    (
                        annotation,
                        slot_values(clip, rule.scores_from_gap(clip, gap[horizon]).double(), perception),
                    )
                    for clip, annotation, gap in by_clip
                )
                index, f1 = best_threshold(scores, metadata, [-g for g in gaps])
                if best is None or f1 > best[0]:
                    best = (f1, replace(rule, horizon=horizon, gap=gaps[index]))
        f1, rule = best
        chosen = {
            "ego": rule.ego,
            "horizon_s": rule.horizon,
            "gap_m": rule.gap,
            "chosen_on": val_split,
            "val_all_f1": f1,
            "horizons": list(horizons),
            "gaps": list(gaps),
        }
        return replace(rule, parameters=chosen)


__all__ = [
    "EGO_MOTIONS",
    "FUTURE_HORIZONS",
    "FutureReference",
    "GAP_GRID",
    "TAU_GRID",
    "TTCRule",
    "box_gaps_within",
    "corridor_nearest",
    "perceived_ttc",
]
