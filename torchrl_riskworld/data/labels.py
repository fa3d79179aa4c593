"""Label rules: the object risk target y_t^i and the temporal risk target R*_{t+k} (DESIGN §2.7).

Frames are integers (20 FPS); an event interval is [a, b] with a = b for a point event.

Examples:
    >>> import torch
    >>> # event at frame 10, observed at t = 7: the curve rises towards frame 10 and stays at 1 until b
    >>> temporal_risk_curve(torch.tensor(7), torch.tensor(10), torch.tensor(10), horizon=5, decay=1.0)
    tensor([0.1353, 0.3679, 1.0000, 0.0000, 0.0000])
"""

from __future__ import annotations

import torch
from torch import Tensor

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
