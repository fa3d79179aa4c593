"""NaN and inf in stored values: the one rule every writer and reader of weights and features applies.

A checkpoint's weights and optimiser state, a backbone's state dict and a feature cache's arrays are
refused when written and when read if they hold a non-finite value, so that a damaged or diverged file
stops with its name and the tensor's instead of flowing on as NaN predictions.

Examples:
    >>> import math
    >>> import torch
    >>> non_finite_tensors({"a": torch.ones(2), "b": {"c": torch.tensor([math.nan])}, "step": 3})
    ['b.c']
    >>> non_finite_count(torch.tensor([1.0, math.inf, math.nan]).numpy())
    2
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["non_finite_count", "non_finite_tensors"]


def non_finite_tensors(state: Any, name: str = "") -> list[str]:
    """Dotted names (``[i]`` for list items) of the floating tensors of a nested state that hold NaN or inf.

    Dicts, lists and tuples are walked; other values (ints, strings, integer tensors) cannot be non-finite.
    """
    if isinstance(state, torch.Tensor):
        return [name] if state.is_floating_point() and not bool(torch.isfinite(state).all()) else []
    if isinstance(state, dict):
        return [
            bad
            for key, value in state.items()
            for bad in non_finite_tensors(value, f"{name}.{key}".lstrip("."))
        ]
    if isinstance(state, list | tuple):
        return [bad for i, value in enumerate(state) for bad in non_finite_tensors(value, f"{name}[{i}]")]
    return []


def non_finite_count(array: np.ndarray) -> int:
    """How many values of an array are NaN or ±inf (0 for a non-float array)."""
    if array.dtype.kind != "f":
        return 0
    return int(array.size - np.count_nonzero(np.isfinite(array)))
