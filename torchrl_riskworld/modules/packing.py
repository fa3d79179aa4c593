"""Packed rows of the valid candidates: one index per forward, shared by the rollout and the heads.

:func:`valid_index` builds the flat index of a candidate mask once per mask; :func:`scatter_rows`
writes packed rows into a zero-padded output that keeps them, and :func:`packed_rows` hands them
to the next stage without a gather. The model's packed path uses these; the dense path does not.

Examples:
    >>> import torch
    >>> mask = torch.tensor([[True, False], [True, True]])
    >>> index = valid_index(mask)
    >>> full = scatter_rows(torch.tensor([[1.0], [2.0], [3.0]]), index, 4, (2, 2, 1))
    >>> full.squeeze(-1).tolist(), packed_rows(full, index, 2).squeeze(-1).tolist()
    ([[1.0, 0.0], [2.0, 3.0]], [1.0, 2.0, 3.0])
"""

from __future__ import annotations

import weakref

import torch
from torch import Tensor

__all__ = ["packed_rows", "scatter_rows", "valid_index"]


def _version(tensor: Tensor) -> int | None:
    try:
        return tensor._version
    except RuntimeError:  # an inference tensor keeps no version
        return None


_last_index: tuple = (None, None, None)  # valid_index's cache: (weakref to the mask, its version, its index)


def valid_index(mask: Tensor) -> Tensor:
    """The packed-row index of a candidate mask: flat positions [R] of its True entries, row-major.

    ``x.reshape(-1, ...).index_select(0, index)`` packs the valid rows of any ``[*mask.shape, ...]``
    tensor, :func:`scatter_rows` scatters them back. The rollout and the heads of one forward read
    the same mask tensor: the index is built at the first call (one host sync) and reused while the
    mask is the same tensor, unchanged in place (its version; an inference tensor, which keeps
    none, gets a new index every call).

    Examples:
        >>> import torch
        >>> valid_index(torch.tensor([[True, False], [False, True]]))
        tensor([0, 3])
    """
    global _last_index
    ref, kept_version, index = _last_index
    version = _version(mask)
    if version is not None and ref is not None and ref() is mask and kept_version == version:
        return index
    index = mask.reshape(-1).nonzero().squeeze(1)
    if version is not None:
        _last_index = (weakref.ref(mask), version, index)
    return index


_last_padding: tuple = (None, None, None)  # _padding_index's cache: (weakref to the index, rows, padding)


def _padding_index(index: Tensor, rows: int) -> Tensor:
    """The positions in [0, rows) that ``index`` leaves out, built once per index (one host sync)."""
    global _last_padding
    ref, kept_rows, padding = _last_padding
    if ref is not None and ref() is index and kept_rows == rows:
        return padding
    left = torch.ones(rows, dtype=torch.bool, device=index.device).index_fill_(0, index, False)
    padding = left.nonzero().squeeze(1)
    _last_padding = (weakref.ref(index), rows, padding)
    return padding


def scatter_rows(packed: Tensor, index: Tensor, rows: int, shape: tuple[int, ...] | None = None) -> Tensor:
    """Packed rows [R, ...] at ``index`` of a zero tensor [rows, ...], reshaped to ``shape`` [*B, N, ...] if
    given.

    With ``shape`` the result keeps ``packed`` and ``index`` until :func:`packed_rows` takes them:
    the heads then decode the rollout's packed rows themselves, with no gather (and, under
    autograd, no scatter in the backward).
    """
    full = packed.new_empty(rows, *packed.shape[1:]).index_fill_(0, _padding_index(index, rows), 0.0)
    full.index_copy_(0, index, packed)  # every entry written once: zeros only where no packed row goes
    if shape is None:
        return full
    full = full.reshape(shape)
    version = _version(full)
    if version is not None:
        full._riskworld_packed = (version, index, packed)
    return full


def packed_rows(full: Tensor, index: Tensor, lead: int) -> Tensor:
    """The rows at ``index`` of ``full`` [*B, N, ...] flattened over its ``lead`` leading dims [*B, N]: [R,
    ...].

    The packed tensor :func:`scatter_rows` built ``full`` from, when ``full`` is its (unchanged)
    result for the same index, taken from it (so that an output kept after the forward holds no
    second copy); a gather otherwise.
    """
    kept = full.__dict__.pop("_riskworld_packed", None)
    if kept is not None and kept[1] is index and kept[0] == _version(full):
        return kept[2]
    return full.reshape(-1, *full.shape[lead:]).index_select(0, index)
