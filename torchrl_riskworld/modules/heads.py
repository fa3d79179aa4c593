"""Risk-aware decoding: the step head f_step, the pool head f_pool, and the derived quantities.

Minimum distance and time-to-risk are derived from the decoded trajectories, never predicted
separately (paper §"Risk-aware decoding").
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_riskworld.modules.mlp import MLP
from torchrl_riskworld.modules.packing import packed_rows, scatter_rows, valid_index


def time_to_risk(curve_logit: Tensor, *, threshold: float, dt: float) -> Tensor:
    """TTR = Δt · min{k : σ(R̂_{t+k}) ≥ γ_ttr}, k = 1..H; NaN where the curve never crosses.

    Args:
        curve_logit: logits of the temporal risk curve, step k at index k - 1.
        threshold: γ_ttr in (0, 1).
        dt: Δt, duration of one rollout step [s].

    Shapes:
        curve_logit: [*, H]. Returns [*] [s].

    Examples:
        >>> import torch
        >>> logit = torch.tensor([[-5.0, -5.0, 5.0, 5.0], [-5.0, -5.0, -5.0, -5.0]])
        >>> time_to_risk(logit, threshold=0.5, dt=0.05)
        tensor([0.1500,    nan])
    """
    crossed = torch.sigmoid(curve_logit) >= threshold  # [*, H]
    first = crossed.to(torch.uint8).argmax(dim=-1)  # first True (0 when none)
    ttr = (first + 1).to(curve_logit.dtype) * dt
    return torch.where(crossed.any(dim=-1), ttr, torch.full_like(ttr, math.nan))


#: Rows per pass of the step head's MLP on a CPU: a chunk's hidden activations (4096 × 256 floats,
#: 4 MiB) stay in cache from one layer to the next, where one pass over all B·N·H rows streams
#: every layer through memory (0.87× the time of one pass at paper widths, bench_rollout.py).
#: A GPU takes all rows in one pass.
CPU_CHUNK_ROWS = 4096


class StepHead(nn.Module):
    """f_step(h_k) -> (p̂_{t+k} [m], d̂_{t+k} [m], R̂_{t+k} logit), shared over k and objects.

    Positions and distances are predicted in units of ``position_scale`` and scaled back, so that
    the network works at unit magnitude; distances go through a softplus (non-negative).

    Args:
        belief_dim: width of h.
        hidden_dim: width of the MLP.
        position_scale: typical ego-relative distance [m].

    Shapes:
        belief: [*, H, D_h]. Returns xy [*, H, 2], dist [*, H], curve_logit [*, H].
    """

    def __init__(self, *, belief_dim: int, hidden_dim: int, position_scale: float):
        super().__init__()
        self.belief_dim, self.position_scale = belief_dim, position_scale
        self.net = MLP(in_dim=belief_dim, hidden_dim=hidden_dim, out_dim=4)

    def forward(self, belief: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        assert belief.shape[-1] == self.belief_dim, (belief.shape, self.belief_dim)
        rows = belief.reshape(-1, self.belief_dim)  # [*·H, D_h]: the head is row-wise
        if belief.device.type == "cpu" and rows.shape[0] > CPU_CHUNK_ROWS:
            out = torch.cat([self.net(chunk) for chunk in rows.split(CPU_CHUNK_ROWS)])
        else:
            out = self.net(rows)
        out = out.reshape(*belief.shape[:-1], 4)  # [*, H, 4]
        xy = out[..., :2] * self.position_scale
        dist = F.softplus(out[..., 2]) * self.position_scale
        return xy, dist, out[..., 3]


class PoolHead(nn.Module):
    """f_pool(mean_k h_k) -> r_t logit: the object risk score from the whole imagined future.

    Args:
        belief_dim: width of h.
        hidden_dim: width of the MLP.

    Shapes:
        belief: [*, H, D_h]. Returns [*].
    """

    def __init__(self, *, belief_dim: int, hidden_dim: int):
        super().__init__()
        self.belief_dim = belief_dim
        self.net = MLP(in_dim=belief_dim, hidden_dim=hidden_dim, out_dim=1)

    def forward(self, belief: Tensor) -> Tensor:
        assert belief.shape[-1] == self.belief_dim, (belief.shape, self.belief_dim)
        # sum / H is mean's arithmetic; its backward expands the gradient (a view) where mean's divides a full
        # copy.
        return self.net(belief.sum(dim=-2) / belief.shape[-2]).squeeze(-1)


class RiskHeads(nn.Module):
    """All decodes of a rollout: step-wise relations and risk, the risk score, min distance, TTR.

    Padded candidates are not decoded (only valid candidates' rows go through the heads): they
    get a zero logit, zero trajectories and a NaN time-to-risk; read them with ``("objects", "mask")``.
    With :attr:`dense` set (``RiskWorldModel.set_dense``, for ``torch.compile``) every slot is decoded
    and the padded ones are zeroed after: no boolean-mask indexing, no host sync, the same outputs.

    Args:
        step: a :class:`StepHead`.
        pool: a :class:`PoolHead`.
        ttr_threshold: γ_ttr.
        dt: Δt [s].

    Shapes:
        belief: [*B, N, H, D_h]; mask: [*B, N] bool. Returns risk_logit [*B, N], xy [*B, N, H, 2],
        dist [*B, N, H], curve_logit [*B, N, H], min_dist [*B, N], ttr [*B, N].
    """

    def __init__(self, *, step: StepHead, pool: PoolHead, ttr_threshold: float, dt: float):
        super().__init__()
        self.step, self.pool = step, pool
        self.ttr_threshold, self.dt = ttr_threshold, dt
        self.dense = False  # decode every slot (masked) instead of the valid ones: see the class docstring

    def forward(self, belief: Tensor, mask: Tensor) -> tuple[Tensor, ...]:
        *B, N, H, D = belief.shape
        assert mask.shape == (*B, N), (mask.shape, (*B, N))
        valid = mask.reshape(-1)  # [B·N]
        rows = belief.reshape(-1, H, D)  # [B·N, H, D_h]
        index = None if self.dense else valid_index(mask)  # the rollout's packed-row index, reused
        packed = index is not None and index.shape[0] < valid.shape[0]
        if packed:  # decode valid candidates only, as the rollout rolls out only them
            rows = packed_rows(belief, index, len(B) + 1)  # [R, H, D_h]: the rollout's own packed rows

        def unpack(x: Tensor) -> Tensor:  # [R, ...] -> [*B, N, ...], zeros for padding
            if self.dense:  # [B·N, ...]: every slot decoded
                x = x.masked_fill(~valid.view(-1, *(1,) * (x.dim() - 1)), 0.0)
            elif packed:
                x = scatter_rows(x, index, valid.shape[0])
            return x.reshape(*B, N, *x.shape[1:])

        xy, dist, curve_logit = (unpack(x) for x in self.step(rows))
        risk_logit = unpack(self.pool(rows))  # [*B, N]
        min_dist = dist.amin(dim=-1)
        ttr = time_to_risk(curve_logit, threshold=self.ttr_threshold, dt=self.dt)
        ttr = ttr.masked_fill(~mask, math.nan)
        return risk_logit, xy, dist, curve_logit, min_dist, ttr
