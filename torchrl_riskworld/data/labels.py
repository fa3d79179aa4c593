"""Label rules: causal behaviour windows from counterfactual replays, the object risk target y_t^i
and the temporal risk target R*_{t+k}.

Frames are integers (20 FPS); an event interval is [a, b] with a = b for a point event. A window is
read off the difference between the ego of a scene (factual) and the ego of its replay with the
risk actor hidden (counterfactual, :func:`reaction_window`), never off the present frame's state.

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

from torchrl_riskworld.data.detectors import ego_actor_ttc
from torchrl_riskworld.geometry import distance_to_path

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
    frame, start, end = torch.broadcast_tensors(
        torch.as_tensor(frame), torch.as_tensor(start), torch.as_tensor(end)
    )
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


def first_contact(td: TensorDictBase, dt: float = 0.05) -> Tensor:
    """Per actor slot, the first frame index at which its box overlaps the ego's or will within the step.

    The impact frame of a collision: one frame before highway-env's ``crashed`` flag, which is
    set from the overlap predicted over the step.

    Shapes:
        td: a clip of batch size [T]. Returns [M] int64 frame indices (0-based, -1 for no contact).
    """
    ttc = ego_actor_ttc(
        td, horizon=dt, step=dt, ahead_only=False
    )  # [T, M], 0 or dt where touching within the step
    contact = torch.isfinite(ttc)
    first = contact.to(torch.uint8).argmax(dim=0)
    return torch.where(contact.any(dim=0), first, torch.full_like(first, -1))


def active_runs(active: Tensor, max_gap: int) -> list[tuple[int, int]]:
    """The runs of True frames, in order, runs separated by at most ``max_gap`` False frames merged.

    Shapes:
        active: [T] bool. Returns [(first, last), ...] frame indices, inclusive.

    Examples:
        >>> import torch
        >>> active_runs(torch.tensor([0, 1, 1, 0, 0, 1, 0, 0, 0, 1], dtype=torch.bool), max_gap=2)
        [(1, 5), (9, 9)]
    """
    runs: list[list[int]] = []
    for frame in torch.nonzero(active).flatten().tolist():
        if runs and frame - runs[-1][1] - 1 <= max_gap:
            runs[-1][1] = frame
        else:
            runs.append([frame, frame])
    return [(first, last) for first, last in runs]


# --- causal labels: the factual ego against its counterfactual -------------------------------


@dataclass(frozen=True)
class CausalThresholds:
    """When an actor changes what the ego does (one set for the whole dataset; docs/data.md).

    Attributes:
        material_speed: hiding an actor changes the ego's behaviour *materially* when the two
            egos' speeds differ by more than this at some frame [m/s] ...
        material_path: ... or the factual ego leaves the counterfactual ego's path by more than this [m].
        reaction_acceleration: the ego *reacts* at a frame where its acceleration differs from the
            counterfactual ego's by more than this [m/s²] ...
        reaction_lateral: ... or where it moves away from (or back towards) the counterfactual
            ego's path faster than this [m/s].
        max_gap: reaction frames separated by at most this many frames are one reaction [frames]
            (highway-env's right-of-way rules make a yielding ego brake in pulses about 1.5 s apart).
        dt: frame period [s].
    """

    material_speed: float = 1.5
    material_path: float = 1.0
    reaction_acceleration: float = 0.5
    reaction_lateral: float = 0.3
    max_gap: int = 30
    dt: float = 0.05


DEFAULT_CAUSAL = CausalThresholds()


@dataclass
class EgoTrack:
    """The ego over one run of a scene: positions ``xy`` [T, 2] [m] and ``speed`` [T] [m/s], per frame."""

    xy: Tensor
    speed: Tensor

    def __len__(self) -> int:
        return self.speed.shape[0]


def divergence(factual: EgoTrack, counterfactual: EgoTrack) -> tuple[Tensor, Tensor]:
    """How the factual ego differs from the counterfactual one, frame by frame.

    Returns:
        ``(deficit, deviation)`` over the frames both runs have: the counterfactual ego's speed
        minus the factual ego's [m/s], and the factual ego's distance to the counterfactual
        ego's whole path [m] (timing-free: an ego that only brakes stays on the path).

    Shapes:
        Returns [T], [T] with T the shorter run's length.
    """
    T = min(len(factual), len(counterfactual))
    deficit = counterfactual.speed[:T] - factual.speed[:T]
    deviation = distance_to_path(factual.xy[:T], counterfactual.xy)
    return deficit, deviation


def materially_different(
    factual: EgoTrack,
    counterfactual: EgoTrack,
    thresholds: CausalThresholds = DEFAULT_CAUSAL,
    *,
    until: int | None = None,
) -> bool:
    """Whether the two egos differ materially (speed or path) at some frame (up to frame ``until``)."""
    deficit, deviation = divergence(factual, counterfactual)
    if until is not None:
        deficit, deviation = deficit[: until + 1], deviation[: until + 1]
    if deficit.numel() == 0:
        return False
    return bool(deficit.abs().max() > thresholds.material_speed or deviation.max() > thresholds.material_path)


def reaction_frames(
    factual: EgoTrack, counterfactual: EgoTrack, thresholds: CausalThresholds = DEFAULT_CAUSAL
) -> tuple[Tensor, Tensor]:
    """Frames at which the factual ego holds back or evades compared with the counterfactual one.

    Holding back: it accelerates less than the counterfactual ego by more than
    ``reaction_acceleration`` (it brakes, or stays stopped while the other drives off); evading: it
    moves away from the counterfactual ego's path faster than ``reaction_lateral``. Recovering
    (catching up, steering back) is not reacting.

    Returns:
        ``(reacting [T] bool, acceleration gap [T] [m/s²])``: the gap is the counterfactual ego's
        acceleration minus the factual one's (positive: the ego holds back).
    """
    deficit, deviation = divergence(factual, counterfactual)
    gap = torch.diff(deficit, prepend=deficit[:1]) / thresholds.dt
    lateral = torch.diff(deviation, prepend=deviation[:1]) / thresholds.dt
    reacting = (gap > thresholds.reaction_acceleration) | (lateral > thresholds.reaction_lateral)
    return reacting, gap


def reaction_window(
    factual: EgoTrack,
    counterfactual: EgoTrack,
    thresholds: CausalThresholds = DEFAULT_CAUSAL,
    *,
    onset: int = 0,
) -> tuple[int, int] | None:
    """The ego's reaction [a, b] to what the counterfactual hides: RiskBench's behaviour window.

    The first run of reaction frames (:func:`reaction_frames`, gaps up to ``max_gap`` merged) at
    or after ``onset`` (the scripted manoeuvre's first frame: a leader that the ego follows is
    "reacted to" all along, its braking is the event) over which the speed deficit grows by more
    than half of ``material_speed`` or the path deviation by more than half of ``material_path``;
    shorter blips are not a reaction. It runs from the first frame the ego holds back or evades
    to the last, before it recovers. None when there is none.

    Shapes:
        Returns (a, b) frame indices, inclusive.
    """
    reacting, _ = reaction_frames(factual, counterfactual, thresholds)
    reacting[:onset] = False
    deficit, deviation = divergence(factual, counterfactual)
    for first, last in active_runs(reacting, thresholds.max_gap):
        lo = max(first - 1, 0)
        speed_change = deficit[last] - deficit[lo]
        path_change = deviation[lo : last + 1].max() - deviation[lo]
        if speed_change > thresholds.material_speed / 2 or path_change > thresholds.material_path / 2:
            return first, last
    return None


def anticipation_window(
    reaction: tuple[int, int], *, lead: int, onset: int = 0, first_seen: int = 0
) -> tuple[int, int]:
    """The behaviour window opened ``lead`` frames before the ego's reaction: the anticipation labels.

    [a', b] with a' = max(a - lead, onset, first_seen), never after a: the risk actor counts as
    positive from up to ``lead`` frames before the ego reacts to it, but not before the scripted
    manoeuvre's ``onset`` (there is nothing to anticipate yet) nor before the actor is first
    recorded (``first_seen``). ``lead = 0`` is RiskBench's window, the reaction itself.

    Examples:
        >>> anticipation_window((100, 130), lead=40, onset=75)
        (75, 130)
        >>> anticipation_window((100, 130), lead=40, onset=0, first_seen=20)
        (60, 130)
        >>> anticipation_window((100, 130), lead=0, onset=75)
        (100, 130)
    """
    if lead < 0:
        raise ValueError(f"lead must be >= 0 frames, got {lead}")
    a, b = reaction
    return min(a, max(a - lead, onset, first_seen)), b


def strongest_reaction(
    factual: EgoTrack,
    counterfactual: EgoTrack,
    window: tuple[int, int],
    thresholds: CausalThresholds = DEFAULT_CAUSAL,
    *,
    allowed: Tensor | None = None,
) -> int | None:
    """The frame of ``window`` at which the factual ego's acceleration departs most from the counterfactual's.

    ``allowed`` ([T] bool): only these frames count (e.g. where the risk actor is recorded); None
    when none of the window's frames is allowed.
    """
    _, gap = reaction_frames(factual, counterfactual, thresholds)
    a, b = window
    strength = gap[a : b + 1].abs()
    if allowed is not None:
        mask = allowed[a : b + 1]
        if not bool(mask.any()):
            return None
        strength = strength.masked_fill(~mask, -1.0)
    return a + int(strength.argmax())
