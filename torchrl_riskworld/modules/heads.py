"""Risk-aware decoding: the step head f_step, the pool head f_pool, and the derived quantities.

Minimum distance and time-to-risk are derived from the decoded trajectories, never predicted
separately (paper §"Risk-aware decoding"). Positions are decoded either from h_k alone
(``"absolute"``, the paper's equation) or as a correction of the kinematic prior of the object's
current state (``"kinematic"``: a zero correction is exactly constant velocity; docs/world_model.md).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_riskworld import keys
from torchrl_riskworld.geometry import relative_kinematic_track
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

#: Ways the step head decodes positions (``RiskWorldConfig.position_decoding``).
POSITION_DECODINGS = ("absolute", "kinematic")

_X, _Y, _VX, _VY = (keys.OBJECT_STATE_FIELDS.index(name) for name in ("x", "y", "vx", "vy"))
_SPEED = keys.EGO_STATE_FIELDS.index("speed")


def kinematic_prior(
    state: Tensor, ego_state: Tensor, *, horizon: int, dt: float, ego_action: Tensor | None = None
) -> Tensor:
    """The constant-velocity track of every candidate from its current state: the kinematic decoding's prior.

    Reads x, y, vx, vy of ``("objects", "state")`` (actor minus ego in the ego frame at t) and the
    ego's speed; with the ego's future actions the ego drives them while the actor keeps its own
    velocity (:func:`~torchrl_riskworld.geometry.relative_kinematic_track`).

    Shapes:
        state: [*B, N, F_obj]; ego_state: [*B, F_ego]; ego_action: [*B, H, A]. Returns [*B, N, H, 2] [m].

    Examples:
        >>> import torch
        >>> state = torch.zeros(1, 1, len(keys.OBJECT_STATE_FIELDS))
        >>> state[..., :4] = torch.tensor([20.0, 3.5, -10.0, 0.0])  # 20 m ahead, closing at 10 m/s
        >>> prior = kinematic_prior(state, torch.tensor([[15.0, 0.0, 0.0]]), horizon=20, dt=0.05)
        >>> prior.shape, prior[0, 0, -1].tolist()  # after 1 s
        (torch.Size([1, 1, 20, 2]), [10.0, 3.5])
    """
    xy, velocity = state[..., [_X, _Y]], state[..., [_VX, _VY]]  # [*B, N, 2]
    return relative_kinematic_track(
        xy, velocity, ego_state[..., _SPEED], dt, horizon=horizon, ego_action=ego_action
    )


class StepHead(nn.Module):
    """f_step(h_k) -> (p̂_{t+k} [m], d̂_{t+k} [m], R̂_{t+k} logit), shared over k and objects.

    ``decoding="absolute"`` (the paper's equation): positions and distances are predicted in units of
    ``position_scale`` and scaled back, distances through a softplus (non-negative).
    ``decoding="kinematic"``: the head predicts a correction of the kinematic prior (the object's
    constant-velocity track from its current state, :func:`kinematic_prior`): a mean-velocity
    correction u_k = s·Δu(h_k) [m/s] over the τ_k = k·Δt seconds since t and a distance correction
    w_k = s·Δw(h_k) [m/s], so that p̂_k = prior_k + τ_k·u_k and d̂_k = max(‖p̂_k‖ + τ_k·w_k, 0). A correction
    grows with the time it has had to act, so the first steps stay on the observed motion. The
    correction outputs start at zero: an untrained head decodes exactly constant velocity, and the
    network learns the corrections only dynamics can give.

    Args:
        belief_dim: width of h.
        hidden_dim: width of the MLP.
        position_scale: typical ego-relative distance [m] (absolute decoding).
        decoding: ``"absolute"`` or ``"kinematic"``.
        residual_scale: s, the unit of the corrections [m/s] (kinematic decoding).

    Shapes:
        belief: [*, H, D_h]; prior: [*, H, 2] and elapsed: τ [*, H] (broadcast) [s], kinematic decoding only.
        Returns xy [*, H, 2], dist [*, H], curve_logit [*, H].

    Examples:
        >>> import torch
        >>> head = StepHead(belief_dim=6, hidden_dim=8, position_scale=50.0, decoding="kinematic",
        ...                 residual_scale=5.0)
        >>> prior = torch.tensor([[[3.0, 4.0], [6.0, 8.0]]])  # [1, H=2, 2]
        >>> xy, dist, _ = head(torch.randn(1, 2, 6), prior, torch.tensor([0.05, 0.1]))
        >>> xy.tolist(), dist.tolist()  # untrained: the prior itself
        ([[[3.0, 4.0], [6.0, 8.0]]], [[5.0, 10.0]])
    """

    def __init__(
        self,
        *,
        belief_dim: int,
        hidden_dim: int,
        position_scale: float,
        decoding: str = "absolute",
        residual_scale: float = 5.0,
    ):
        super().__init__()
        if decoding not in POSITION_DECODINGS:
            raise ValueError(f"decoding must be one of {POSITION_DECODINGS}, got {decoding!r}")
        self.belief_dim, self.position_scale = belief_dim, position_scale
        self.decoding, self.residual_scale = decoding, residual_scale
        self.net = MLP(in_dim=belief_dim, hidden_dim=hidden_dim, out_dim=4)
        if decoding == "kinematic":  # a zero correction at first: the head starts as constant velocity
            last = self.net.net[-1]
            with torch.no_grad():
                last.weight[:3].zero_()
                last.bias[:3].zero_()

    def forward(
        self, belief: Tensor, prior: Tensor | None = None, elapsed: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        assert belief.shape[-1] == self.belief_dim, (belief.shape, self.belief_dim)
        kinematic = self.decoding == "kinematic"
        if kinematic != (prior is not None) or kinematic != (elapsed is not None):
            raise ValueError(
                f"the {self.decoding} step head takes {'a' if kinematic else 'no'} prior and elapsed time"
            )
        if kinematic:
            assert prior.shape == (*belief.shape[:-1], 2), (prior.shape, belief.shape)
        rows = belief.reshape(-1, self.belief_dim)  # [*·H, D_h]: the head is row-wise
        if belief.device.type == "cpu" and rows.shape[0] > CPU_CHUNK_ROWS:
            out = torch.cat([self.net(chunk) for chunk in rows.split(CPU_CHUNK_ROWS)])
        else:
            out = self.net(rows)
        out = out.reshape(*belief.shape[:-1], 4)  # [*, H, 4]
        if kinematic:
            corrections = out[..., :3] * (self.residual_scale * elapsed.unsqueeze(-1))  # [*, H, 3] [m]
            xy = prior + corrections[..., :2]
            dist = (torch.linalg.vector_norm(xy, dim=-1) + corrections[..., 2]).clamp_min(0.0)
            return xy, dist, out[..., 3]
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

    A kinematic step head (``step.decoding == "kinematic"``) also reads the current object and ego
    states (and, for an action-conditioned model, the ego's future actions) to build its prior
    (:func:`kinematic_prior`).

    Args:
        step: a :class:`StepHead`.
        pool: a :class:`PoolHead`.
        ttr_threshold: γ_ttr.
        dt: Δt [s].

    Shapes:
        belief: [*B, N, H, D_h]; mask: [*B, N] bool; state: [*B, N, F_obj], ego_state: [*B, F_ego] and
        ego_action: [*B, H, A] (kinematic decoding only). Returns risk_logit [*B, N], xy [*B, N, H, 2],
        dist [*B, N, H], curve_logit [*B, N, H], min_dist [*B, N], ttr [*B, N].
    """

    def __init__(self, *, step: StepHead, pool: PoolHead, ttr_threshold: float, dt: float):
        super().__init__()
        self.step, self.pool = step, pool
        self.ttr_threshold, self.dt = ttr_threshold, dt
        self.dense = False  # decode every slot (masked) instead of the valid ones: see the class docstring

    @property
    def kinematic(self) -> bool:
        """Whether positions are residuals on the kinematic prior (the heads then read the states)."""
        return self.step.decoding == "kinematic"

    def forward(
        self,
        belief: Tensor,
        mask: Tensor,
        state: Tensor | None = None,
        ego_state: Tensor | None = None,
        ego_action: Tensor | None = None,
    ) -> tuple[Tensor, ...]:
        *B, N, H, D = belief.shape
        assert mask.shape == (*B, N), (mask.shape, (*B, N))
        prior = None
        if self.kinematic:
            if state is None or ego_state is None:
                raise ValueError("kinematic decoding reads the object and ego states: pass them")
            assert state.shape[:-1] == (*B, N) and ego_state.shape[:-1] == tuple(B), (
                state.shape,
                ego_state.shape,
                (*B, N),
            )
            state = state.masked_fill(~mask.unsqueeze(-1), 0.0)  # padding may hold anything
            prior = kinematic_prior(state, ego_state, horizon=H, dt=self.dt, ego_action=ego_action)
            prior = prior.reshape(-1, H, 2)  # [B·N, H, 2]
        valid = mask.reshape(-1)  # [B·N]
        rows = belief.reshape(-1, H, D)  # [B·N, H, D_h]
        index = None if self.dense else valid_index(mask)  # the rollout's packed-row index, reused
        packed = index is not None and index.shape[0] < valid.shape[0]
        if packed:  # decode valid candidates only, as the rollout rolls out only them
            rows = packed_rows(belief, index, len(B) + 1)  # [R, H, D_h]: the rollout's own packed rows
            prior = None if prior is None else prior.index_select(0, index)  # [R, H, 2]

        def unpack(x: Tensor) -> Tensor:  # [R, ...] -> [*B, N, ...], zeros for padding
            if self.dense:  # [B·N, ...]: every slot decoded
                x = x.masked_fill(~valid.view(-1, *(1,) * (x.dim() - 1)), 0.0)
            elif packed:
                x = scatter_rows(x, index, valid.shape[0])
            return x.reshape(*B, N, *x.shape[1:])

        elapsed = None
        if prior is not None:  # τ_k = k·Δt of every step [s]
            elapsed = torch.arange(1, H + 1, dtype=belief.dtype, device=belief.device) * self.dt  # [H]
        xy, dist, curve_logit = (unpack(x) for x in self.step(rows, prior, elapsed))
        risk_logit = unpack(self.pool(rows))  # [*B, N]
        min_dist = dist.amin(dim=-1)
        ttr = time_to_risk(curve_logit, threshold=self.ttr_threshold, dt=self.dt)
        ttr = ttr.masked_fill(~mask, math.nan)
        return risk_logit, xy, dist, curve_logit, min_dist, ttr
