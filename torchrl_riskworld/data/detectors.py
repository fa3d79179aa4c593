"""Present-frame event detectors: box TTC, the ego's leader, "interacting" frames.

These read a clip's ground-truth tracks at one frame. They are **not** how clips are labelled
(labels come from the cause, :mod:`~torchrl_riskworld.data.labels`): the TTC-rule baseline and
the dataset audit use them to measure how much of the labels a present-frame rule reproduces.

Examples:
    >>> DetectorThresholds().interaction_ttc
    2.5
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.geometry import constant_velocity_ttc, to_ego_frame


@dataclass(frozen=True)
class DetectorThresholds:
    """The thresholds of the event detectors (the TTC rule's defaults).

    Attributes:
        interaction_ttc: an actor interacts with the ego while their constant-velocity box TTC is
            below this [s] ...
        braking: ... or while the ego decelerates harder than this [m/s²] with the actor as its
            leader (the nearest actor ahead inside the ego's corridor, within ``leader_range``).
        corridor_margin: the corridor is the ego's half width plus the actor's plus this [m].
        leader_range: farthest leader considered [m].
        obstacle_ttc: the ego reacts to a static obstacle once their TTC is below this [s].
        max_gap: interaction frames separated by at most this many frames are one interval.
        horizon: how far ahead the constant-velocity TTC looks [s].
        step: time resolution of the TTC [s].
    """

    interaction_ttc: float = 2.5
    braking: float = 1.5
    corridor_margin: float = 0.5
    leader_range: float = 40.0
    obstacle_ttc: float = 4.0
    max_gap: int = 5
    horizon: float = 5.0
    step: float = 0.1


DEFAULT_THRESHOLDS = DetectorThresholds()


def ego_velocity(td: TensorDictBase) -> Tensor:
    """The ego's world-frame velocity from its speed and heading. Shapes: returns [T, 2] [m/s]."""
    heading = td.get(keys.CLIP_EGO_HEADING)
    return td.get(keys.CLIP_EGO_SPEED).unsqueeze(-1) * torch.stack(
        (torch.cos(heading), torch.sin(heading)), -1
    )


def ego_actor_ttc(
    td: TensorDictBase, *, horizon: float = 5.0, step: float = 0.1, ahead_only: bool = True
) -> Tensor:
    """Constant-velocity box TTC between the ego and every actor slot, per frame; +inf where absent.

    With ``ahead_only`` (the default) actors whose centre is behind the ego's centre get +inf:
    a vehicle closing in from behind is not something the ego reacts to, and RiskBench does not
    annotate it.

    Shapes:
        td: a clip of batch size [T] with M actor slots. Returns [T, M] [s].
    """
    T, M = td.get(keys.CLIP_ACTOR_PRESENT).shape
    ttc = constant_velocity_ttc(
        td.get(keys.CLIP_EGO_XY).unsqueeze(1).expand(T, M, 2),
        td.get(keys.CLIP_EGO_HEADING).unsqueeze(1).expand(T, M),
        ego_velocity(td).unsqueeze(1).expand(T, M, 2),
        td.get(keys.CLIP_EGO_LENGTH).unsqueeze(1).expand(T, M),
        td.get(keys.CLIP_EGO_WIDTH).unsqueeze(1).expand(T, M),
        td.get(keys.CLIP_ACTOR_XY),
        td.get(keys.CLIP_ACTOR_HEADING),
        td.get(keys.CLIP_ACTOR_VELOCITY),
        td.get(keys.CLIP_ACTOR_LENGTH),
        td.get(keys.CLIP_ACTOR_WIDTH),
        horizon=horizon,
        step=step,
    )
    ignore = ~td.get(keys.CLIP_ACTOR_PRESENT)
    if ahead_only:
        local = to_ego_frame(
            td.get(keys.CLIP_ACTOR_XY),
            td.get(keys.CLIP_EGO_XY).unsqueeze(1),
            td.get(keys.CLIP_EGO_HEADING).unsqueeze(1),
        )  # [T, M, 2]
        ignore = ignore | (local[..., 0] < 0)
    return ttc.masked_fill(ignore, torch.inf)


def leader_slot(td: TensorDictBase, thresholds: DetectorThresholds = DEFAULT_THRESHOLDS) -> Tensor:
    """Per frame, the ego's leader: the nearest present actor ahead inside its corridor.

    Shapes:
        td: a clip of batch size [T]. Returns [T] int64 actor slots, -1 where there is none.
    """
    local = to_ego_frame(
        td.get(keys.CLIP_ACTOR_XY),
        td.get(keys.CLIP_EGO_XY).unsqueeze(1),
        td.get(keys.CLIP_EGO_HEADING).unsqueeze(1),
    )  # [T, M, 2]
    half_width = (td.get(keys.CLIP_EGO_WIDTH).unsqueeze(1) + td.get(keys.CLIP_ACTOR_WIDTH)) / 2
    ahead = (local[..., 0] > 0) & (local[..., 0] < thresholds.leader_range)
    inside = local[..., 1].abs() < half_width + thresholds.corridor_margin
    candidate = ahead & inside & td.get(keys.CLIP_ACTOR_PRESENT)
    longitudinal = local[..., 0].masked_fill(~candidate, torch.inf)
    nearest = (
        longitudinal.argmin(dim=1)
        if candidate.shape[1]
        else torch.zeros(candidate.shape[0], dtype=torch.long)
    )
    return torch.where(candidate.any(dim=1), nearest, torch.full_like(nearest, -1))


def interaction_frames(
    td: TensorDictBase, ttc: Tensor, thresholds: DetectorThresholds = DEFAULT_THRESHOLDS
) -> Tensor:
    """Per frame and actor, whether the actor interacts with the ego: a box TTC below
    ``interaction_ttc``, or the ego braking harder than ``braking`` with the actor as its leader.

    Shapes:
        td: a clip of batch size [T]; ttc: [T, M] from :func:`ego_actor_ttc`. Returns [T, M] bool.
    """
    T, M = ttc.shape
    leader = leader_slot(td, thresholds)  # [T]
    braking = td.get(keys.CLIP_EGO_ACCELERATION) < -thresholds.braking  # [T]
    slots = torch.arange(M)
    braking_for = braking.unsqueeze(1) & (leader.unsqueeze(1) == slots)  # [T, M]
    return (ttc < thresholds.interaction_ttc) | braking_for
