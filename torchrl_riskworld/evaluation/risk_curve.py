"""The temporal risk curve's scores (pure torch): horizon-wise Brier score and the persistence baseline.

:mod:`~torchrl_riskworld.evaluation.metrics` re-exports both; ``docs/metrics.md`` ("Brier score") says how
they are used.

Examples:
    >>> import torch
    >>> brier_score(persistence_forecast(torch.tensor([0.5]), 2), torch.tensor([[1.0, 0.0]]))
    tensor([0.2500, 0.2500])
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["brier_score", "persistence_forecast"]


def brier_score(prob: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Horizon-wise Brier score: the mean of (prob − target)² over the masked-in entries of each step.

    Args:
        prob: predicted risk R_{t+k} in [0, 1].
        target: target risk R*_{t+k} in [0, 1] (binary or soft).
        mask: True where the entry counts (e.g. valid object and logged future step); all when None.

    Shapes:
        prob, target, mask: [*, H]. Returns [H] float; NaN at a step with no masked-in entry.

    Examples:
        >>> import torch
        >>> prob = torch.tensor([[0.5, 1.0], [0.0, 0.0]])
        >>> target = torch.tensor([[1.0, 1.0], [0.0, 1.0]])
        >>> brier_score(prob, target, torch.tensor([[True, True], [True, False]]))
        tensor([0.1250, 0.0000])
    """
    if prob.shape != target.shape:
        raise ValueError(f"prob {tuple(prob.shape)} and target {tuple(target.shape)} differ in shape")
    if prob.dim() == 0:
        raise ValueError("prob needs a horizon dimension H (shape [*, H])")
    if mask is None:
        mask = torch.ones_like(prob, dtype=torch.bool)
    elif mask.shape != prob.shape:
        raise ValueError(f"mask {tuple(mask.shape)} and prob {tuple(prob.shape)} differ in shape")
    dtype = prob.dtype if prob.is_floating_point() else torch.get_default_dtype()
    error = (prob.to(dtype) - target.to(dtype)).square()
    mask = mask.to(torch.bool).reshape(-1, prob.shape[-1])  # [M, H]
    error = torch.where(
        mask, error.reshape(-1, prob.shape[-1]), torch.zeros((), dtype=dtype, device=prob.device)
    )
    count = mask.sum(0)  # [H]
    return error.sum(0) / count.to(dtype)  # 0/0 = NaN where no entry counts


def persistence_forecast(current_prob: Tensor, horizon: int) -> Tensor:
    """Persistence baseline of the temporal risk curve: R_{t+k} = r_t for k = 1..H.

    Args:
        current_prob: the current risk r_t.
        horizon: H ≥ 1.

    Shapes:
        current_prob: [*]. Returns [*, H] (a new tensor, not a view).

    Examples:
        >>> import torch
        >>> persistence_forecast(torch.tensor([0.2, 0.9]), 3)
        tensor([[0.2000, 0.2000, 0.2000],
                [0.9000, 0.9000, 0.9000]])
    """
    if horizon < 1:
        raise ValueError(f"horizon must be ≥ 1, got {horizon}")
    return current_prob.unsqueeze(-1).expand(*current_prob.shape, horizon).clone()
