"""Label rules: event detectors on clips, the object risk target y_t^i and the temporal risk target R*_{t+k}.

Frames are integers (20 FPS); an event interval is [a, b] with a = b for a point event. The
detectors read a clip's world-frame tracks (``keys.CLIP_*``) and decide, with the same
thresholds for every scenario type, when an actor interacts with the ego, when it hits it and
when the ego reacts to and passes an obstacle; a non-interactive clip is one in which none of
them fires.

Examples:
    >>> import torch
    >>> # event at frame 10, observed at t = 7: the curve rises towards frame 10 and stays at 1 until b
    >>> temporal_risk_curve(torch.tensor(7), torch.tensor(10), torch.tensor(10), horizon=5, decay=1.0)
    tensor([0.1353, 0.3679, 1.0000, 0.0000, 0.0000])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.geometry import constant_velocity_ttc, to_ego_frame

#: ``SCENARIO_TYPE`` indices whose risk actor is positive over its behaviour window only.
WINDOWED_TYPES = (0, 2)  # interactive, obstacle
#: ``SCENARIO_TYPE`` index whose risk actor is positive over the whole clip.
WHOLE_CLIP_TYPES = (1,)  # collision


def temporal_risk_curve(frame: Tensor, start: Tensor, end: Tensor, *, horizon: int, decay: float) -> Tensor:
    """R*_{t+k} = exp(-(a - (t+k))₊ / T) when a - H ≤ t + k ≤ b, else 0, for k = 1..H.

    This is the curve of the annotated risk object; every other object's curve is zero (the
    caller multiplies by "is the risk actor").

    Args:
        frame: t, the current frame.
        start: a, first frame of the event interval.
        end: b, last frame of the event interval (b ≥ a).
        horizon: H.
        decay: T [frames].

    Shapes:
        frame, start, end: [*] (broadcast). Returns [*, H] float.
    """
    frame, start, end = torch.broadcast_tensors(torch.as_tensor(frame), torch.as_tensor(start), torch.as_tensor(end))
    steps = torch.arange(1, horizon + 1, device=frame.device)
    future = frame.unsqueeze(-1) + steps  # [*, H] t + k
    a, b = start.unsqueeze(-1), end.unsqueeze(-1)
    lead = (a - future).clamp_min(0).to(torch.get_default_dtype())
    inside = (future >= a - horizon) & (future <= b)
    return torch.where(inside, torch.exp(-lead / decay), torch.zeros_like(lead))


def object_risk_target(
    frame: Tensor, is_risk_actor: Tensor, scenario_type: Tensor, window_start: Tensor, window_end: Tensor
) -> Tensor:
    """y_t^i: the annotated risk actor, at a frame inside its scenario type's evaluation window.

    Interactive and obstacle: the behaviour window [start, end]; collision: the whole clip;
    non-interactive: never. The same rule defines training targets and evaluation truth.

    Shapes:
        frame, scenario_type, window_start, window_end: [*B]; is_risk_actor: [*B, N] bool.
        Returns [*B, N] bool.

    Examples:
        >>> import torch
        >>> object_risk_target(torch.tensor([5, 5, 5]), torch.tensor([[True], [True], [True]]),
        ...                    torch.tensor([0, 1, 3]), torch.tensor([8, 8, 8]), torch.tensor([9, 9, 9]))
        tensor([[False],
                [ True],
                [False]])
    """
    windowed = torch.isin(scenario_type, torch.tensor(WINDOWED_TYPES, device=scenario_type.device))
    whole = torch.isin(scenario_type, torch.tensor(WHOLE_CLIP_TYPES, device=scenario_type.device))
    in_window = (frame >= window_start) & (frame <= window_end)
    active = whole | (windowed & in_window)  # [*B]
    return is_risk_actor & active.unsqueeze(-1)


@dataclass(frozen=True)
class DetectorThresholds:
    """The thresholds of the event detectors (one set for the whole dataset).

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
    return td.get(keys.CLIP_EGO_SPEED).unsqueeze(-1) * torch.stack((torch.cos(heading), torch.sin(heading)), -1)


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
            td.get(keys.CLIP_ACTOR_XY), td.get(keys.CLIP_EGO_XY).unsqueeze(1), td.get(keys.CLIP_EGO_HEADING).unsqueeze(1)
        )  # [T, M, 2]
        ignore = ignore | (local[..., 0] < 0)
    return ttc.masked_fill(ignore, torch.inf)


def first_contact(td: TensorDictBase, dt: float = 0.05) -> Tensor:
    """Per actor slot, the first frame index at which its box overlaps the ego's or will within the step.

    The impact frame of a collision: one frame before highway-env's ``crashed`` flag, which is
    set from the overlap predicted over the step.

    Shapes:
        td: a clip of batch size [T]. Returns [M] int64 frame indices (0-based, -1 for no contact).
    """
    ttc = ego_actor_ttc(td, horizon=dt, step=dt, ahead_only=False)  # [T, M], 0 or dt where touching within the step
    contact = torch.isfinite(ttc)
    first = contact.to(torch.uint8).argmax(dim=0)
    return torch.where(contact.any(dim=0), first, torch.full_like(first, -1))


def active_interval(active: Tensor, max_gap: int) -> tuple[int, int] | None:
    """The longest run of True frames, runs separated by at most ``max_gap`` False frames merged.

    Shapes:
        active: [T] bool. Returns (first, last) frame indices, inclusive, or None.

    Examples:
        >>> import torch
        >>> active_interval(torch.tensor([0, 1, 1, 0, 0, 1, 0, 0, 0, 1], dtype=torch.bool), max_gap=2)
        (1, 5)
    """
    frames = torch.nonzero(active).flatten().tolist()
    if not frames:
        return None
    runs: list[list[int]] = [[frames[0], frames[0]]]
    for frame in frames[1:]:
        if frame - runs[-1][1] - 1 <= max_gap:
            runs[-1][1] = frame
        else:
            runs.append([frame, frame])
    first, last = max(runs, key=lambda run: (run[1] - run[0], -run[0]))
    return first, last


def leader_slot(td: TensorDictBase, thresholds: DetectorThresholds = DEFAULT_THRESHOLDS) -> Tensor:
    """Per frame, the ego's leader: the nearest present actor ahead inside its corridor.

    Shapes:
        td: a clip of batch size [T]. Returns [T] int64 actor slots, -1 where there is none.
    """
    local = to_ego_frame(
        td.get(keys.CLIP_ACTOR_XY), td.get(keys.CLIP_EGO_XY).unsqueeze(1), td.get(keys.CLIP_EGO_HEADING).unsqueeze(1)
    )  # [T, M, 2]
    half_width = (td.get(keys.CLIP_EGO_WIDTH).unsqueeze(1) + td.get(keys.CLIP_ACTOR_WIDTH)) / 2
    ahead = (local[..., 0] > 0) & (local[..., 0] < thresholds.leader_range)
    inside = local[..., 1].abs() < half_width + thresholds.corridor_margin
    candidate = ahead & inside & td.get(keys.CLIP_ACTOR_PRESENT)
    longitudinal = local[..., 0].masked_fill(~candidate, torch.inf)
    nearest = longitudinal.argmin(dim=1) if candidate.shape[1] else torch.zeros(candidate.shape[0], dtype=torch.long)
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


def interaction_interval(active: Tensor, thresholds: DetectorThresholds = DEFAULT_THRESHOLDS) -> tuple[int, int] | None:
    """[a, b] (frame indices) of an actor's interaction: its longest run of interaction frames.

    Shapes:
        active: [T] bool for one actor (a column of :func:`interaction_frames`). Returns (a, b) or None.
    """
    return active_interval(active, thresholds.max_gap)


def obstacle_interval(
    td: TensorDictBase, slot: int, ttc: Tensor, thresholds: DetectorThresholds = DEFAULT_THRESHOLDS
) -> tuple[int, int] | None:
    """[a, b] (frame indices) of the ego's reaction to passing a static obstacle.

    a: the first frame with TTC to the obstacle below ``obstacle_ttc``; b: the last frame before
    the ego has passed it (the obstacle entirely behind the ego's rear), or the clip's last frame
    when the ego stops before it.

    Shapes:
        td: a clip of batch size [T]; slot: the obstacle's actor slot; ttc: [T] [s]. Returns (a, b) or None.
    """
    reacting = torch.nonzero(ttc < thresholds.obstacle_ttc).flatten()
    if reacting.numel() == 0:
        return None
    a = int(reacting[0])
    local = to_ego_frame(td.get(keys.CLIP_ACTOR_XY)[:, slot], td.get(keys.CLIP_EGO_XY), td.get(keys.CLIP_EGO_HEADING))
    reach = (td.get(keys.CLIP_EGO_LENGTH) + td.get(keys.CLIP_ACTOR_LENGTH)[:, slot]) / 2
    passed = (local[:, 0] < -reach) & td.get(keys.CLIP_ACTOR_PRESENT)[:, slot]
    passed[:a] = False
    after = torch.nonzero(passed).flatten()
    b = int(after[0]) - 1 if after.numel() else td.batch_size[0] - 1
    return a, max(a, b)
