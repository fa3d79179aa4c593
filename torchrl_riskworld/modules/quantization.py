"""Int8 dynamic quantisation of a RiskWorld model, for CPU inference (the online monitor, say).

:func:`quantize_int8` returns a copy whose ``nn.Linear`` layers (and, by default, ``nn.GRUCell`` cells)
are torch's dynamically quantised ones: int8 weights, activations quantised per call, float outputs.
The fast paths that read a layer's weights themselves (the RSSM rollout's loop, the history GRU's
single input projection) see a quantised layer and call the modules instead, so the copy runs through
``nn.GRUCell``'s and the prior's reference arithmetic, int8 inside. LayerNorm and attention's softmax
stay float. The accuracy change and the latency are measured, not assumed
(``benchmarks/bench_monitor.py``, ``python -m torchrl_riskworld.evaluation --int8``; figures in
benchmarks/RESULTS.md).

Examples:
    >>> import torch
    >>> from torchrl_riskworld.modules.mlp import MLP
    >>> net = quantize_int8(MLP(in_dim=4, hidden_dim=8, out_dim=2))
    >>> type(net.net[0]).__name__, net(torch.zeros(3, 4)).shape
    ('Linear', torch.Size([3, 2]))
    >>> is_quantized(net)
    True
"""

from __future__ import annotations

import copy
import warnings

import torch
from torch import nn

__all__ = ["is_quantized", "plain_float", "quantize_int8"]


def plain_float(*modules: nn.Module) -> bool:
    """Whether no sub-module of ``modules`` is quantised (float weights, which a fast path may read)."""
    return not any(is_quantized(module) for module in modules)


def is_quantized(model: nn.Module) -> bool:
    """Whether any sub-module of ``model`` is one of torch's dynamically quantised layers."""
    return any(type(m).__module__.startswith("torch.ao.nn.quantized") for m in model.modules())


def quantize_int8(model: nn.Module, *, gru: bool = True) -> nn.Module:
    """A copy of ``model`` in eval mode, its linear layers (and GRU cells, with ``gru``) dynamically quantised
    to int8.

    The model itself is left as it is. Dynamic quantisation runs on a CPU only.

    Raises:
        ValueError: a parameter of ``model`` is not on the CPU, or the model has no layer to quantise.
    """
    devices = {p.device.type for p in model.parameters()}
    if devices - {"cpu"}:
        raise ValueError(f"int8 dynamic quantisation runs on a CPU; the model's parameters are on {devices}")
    layers = {nn.Linear, nn.GRUCell} if gru else {nn.Linear}
    if not any(type(m) in layers for m in model.modules()):
        raise ValueError(
            f"{type(model).__name__} has no {sorted(c.__name__ for c in layers)} layer to quantise"
        )
    quantized = copy.deepcopy(model).eval()
    with warnings.catch_warnings():
        # torch.ao.quantization is deprecated in favour of torchao, which this package does not depend on;
        # quantize_dynamic still works, and its warnings would only repeat that on every call.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=UserWarning, message=".*quantiz.*")
        warnings.filterwarnings("ignore", category=FutureWarning)
        torch.ao.quantization.quantize_dynamic(quantized, layers, dtype=torch.qint8, inplace=True)
    return quantized
