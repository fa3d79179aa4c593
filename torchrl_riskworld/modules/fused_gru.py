"""nn.GRUCell's update written on its gate tensors, in place: the arithmetic of the RSSM's fast rollout path.

:func:`_gru_update` takes the cell's two affine maps, :func:`_gru_step` folds the input side's r and u
gates into the hidden side's matmul (weights from :func:`_gru_weights`); both give ``nn.GRUCell``'s numbers
to float tolerance (``modules.rssm``'s ``roll`` and the tokenizer use them).

Examples:
    >>> import torch
    >>> cell = torch.nn.GRUCell(3, 4)
    >>> x, h = torch.randn(2, 3), torch.randn(2, 4)
    >>> gates_x, gates_h = torch.nn.functional.linear(x, cell.weight_ih, cell.bias_ih), h @ cell.weight_hh.t()
    >>> torch.allclose(_gru_update(gates_x, gates_h + cell.bias_hh, h), cell(x, h), atol=1e-6)
    True
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def _gru_update(gates_x: Tensor, gates_h: Tensor, h: Tensor, out: Tensor | None = None) -> Tensor:
    """nn.GRUCell's update from its two affine maps: returns h' [R, D_h]; overwrites ``gates_h``.

    gates_x = W_ih x + b_ih, gates_h = W_hh h + b_hh, each [R, 3 D_h] (r, u, n order, as torch's),
    fresh tensors of the caller. The ops are ATen's ``gru_cell`` one for one (hence the same
    numbers as ``nn.GRUCell``, and as light a backward: in place where it is, ``unsafe_chunk`` so
    that autograd tracks no views; merging the r and u sigmoids measured a slower backward), but for
    the tanh without autograd on a CPU (:func:`_tanh_`: within 2e-7). ``out`` (no autograd) receives h'.
    """
    x_r, x_u, x_n = gates_x.unsafe_chunk(3, dim=-1)
    h_r, h_u, h_n = gates_h.unsafe_chunk(3, dim=-1)
    reset = h_r.add_(x_r).sigmoid_()
    update = h_u.add_(x_u).sigmoid_()
    new = _tanh_(x_n.add(h_n.mul_(reset)))
    return torch.add(new, (h - new).mul_(update), out=out)


# From this many elements on, 2 σ(2x) − 1 beats ATen's CPU tanh (4 ops' dispatch against tanh's cost):
# at [16, 256] tanh is faster (16.5 against 18.5 µs), at [64, 256] slower (59 against 45 µs), one thread.
_TANH_BY_SIGMOID_MIN = 8192


def _tanh_(x: Tensor) -> Tensor:
    """tanh of ``x``, in place. Without autograd on a CPU, for tensors of at least 8192 elements, as
    2 σ(2x) − 1: ATen's CPU tanh takes about twice σ's time there (plus two scalings), e.g. 240 → 120 µs
    at [512, 256] on two threads of a 2-core AMD EPYC (benchmarks/RESULTS.md); the values differ by at most
    2e-7. With autograd it is ``tanh_`` (one light backward op instead of four).
    """
    if torch.is_grad_enabled() or x.device.type != "cpu" or x.numel() < _TANH_BY_SIGMOID_MIN:
        return x.tanh_()
    return x.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)


def _gru_weights(cell: nn.GRUCell) -> tuple[Tensor, ...]:
    """A GRU cell's weights for :func:`_gru_step`: (W_hh, b_hh + [b_ir, b_iu, 0], W_i(r,u), W_in, b_in).

    The input-side r and u biases are folded into the hidden side's, whose matmul then accumulates
    the input side's r and u share in place: one bias broadcast and two additions fewer per step.
    """
    D = cell.hidden_size
    b_hh = torch.cat((cell.bias_hh[: 2 * D] + cell.bias_ih[: 2 * D], cell.bias_hh[2 * D :]))
    return cell.weight_hh, b_hh, cell.weight_ih[: 2 * D], cell.weight_ih[2 * D :], cell.bias_ih[2 * D :]


def _gru_step(
    gates_h: Tensor,
    x: Tensor,
    w_ih_ru: Tensor,
    w_ih_n: Tensor,
    b_ih_n: Tensor,
    h: Tensor,
    out: Tensor | None = None,
) -> Tensor:
    """nn.GRUCell's update from ``gates_h`` = W_hh h + b_hh (with :func:`_gru_weights`'s folded bias), x and
    h.

    The input side's r and u gates are accumulated into ``gates_h`` by the matmul itself (overwriting
    it); its n gate is the one separate affine map. Same numbers as :func:`_gru_update` to float
    tolerance (the sums are grouped otherwise). ``out`` (no autograd) receives h'.
    """
    D = h.shape[-1]
    # unsafe_split: autograd tracks no views, so the in-place ops on one part leave the other's saved value
    # valid.
    h_ru, h_n = torch.unsafe_split_with_sizes(gates_h, [2 * D, D], dim=-1)
    dtype = (
        h_ru.dtype
    )  # an in-place addmm_ is not autocast: under autocast it gets the matmul's dtype by hand
    ru = h_ru.addmm_(x.to(dtype), w_ih_ru.to(dtype).t())  # W_h(r,u) h + W_i(r,u) x + both biases
    reset, update = ru.sigmoid_().unsafe_chunk(2, dim=-1)
    new = _tanh_(F.linear(x, w_ih_n, b_ih_n).add_(h_n.mul_(reset)))
    return torch.add(new, (h - new).mul_(update), out=out)
