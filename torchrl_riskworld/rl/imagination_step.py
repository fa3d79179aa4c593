"""One imagined step of the object RSSM and its reward: the world model of ``rl.model_based``'s imagination
env.

:class:`ImaginationStep` advances and decodes every valid candidate's belief under the ego's action,
:class:`ImaginationReward` scores it (progress, risk, contact); :func:`imagined_progress` and
:func:`imagined_contact` are their kinematics and separating-axis test (docs/model_based.md).

Examples:
    >>> import torch
    >>> imagined_progress(torch.tensor([10.0]), torch.tensor([0.0]), 0.1)
    (tensor([1.]), tensor([10.]))
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchrl_riskworld import keys
from torchrl_riskworld.geometry import box_corners, boxes_overlap
from torchrl_riskworld.modules.heads import PoolHead, StepHead
from torchrl_riskworld.modules.rssm import ObjectRSSMRollout

#: Default bounds of the ego action, per ``keys.EGO_ACTION_FIELDS``: acceleration [m/s²], yaw rate [rad/s].
#: ±6 m/s² spans highway-env's IDM (ACC_MAX 6) and the env's brake; ±1 rad/s an intersection turn
#: (about 8 m/s on a 10 m radius).
ACTION_LOW = (-6.0, -1.0)
ACTION_HIGH = (6.0, 1.0)
#: Default ego footprint [m]: highway-env's vehicle (the windows carry no ego size).
EGO_LENGTH, EGO_WIDTH = 5.0, 2.0

_ACCELERATION = keys.EGO_ACTION_FIELDS.index("acceleration")
_YAW_RATE = keys.EGO_ACTION_FIELDS.index("yaw_rate")
_FIELD = {name: i for i, name in enumerate(keys.OBJECT_STATE_FIELDS)}


def object_footprint(state: Tensor, mask: Tensor) -> Tensor:
    """Each candidate's length, width [m] and heading at t [rad], as :func:`imagined_contact` reads them.

    Shapes:
        state: [*B, N, F_obj] (``keys.OBJECT_STATE_FIELDS``); mask: [*B, N]. Returns [*B, N, 3], zeros for
        padding.
    """
    heading = torch.atan2(state[..., _FIELD["sin_heading"]], state[..., _FIELD["cos_heading"]])
    footprint = torch.stack((state[..., _FIELD["length"]], state[..., _FIELD["width"]], heading), dim=-1)
    return footprint.masked_fill(~mask.unsqueeze(-1), 0.0)


def imagined_progress(speed: Tensor, acceleration: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Distance driven in one step at constant acceleration, stopping at zero speed (no reversing).

    Args:
        speed: speed at the start of the step [m/s], >= 0.
        acceleration: longitudinal acceleration during the step [m/s²].
        dt: step duration [s].

    Shapes:
        speed, acceleration: [*] (broadcast). Returns ``(distance [m], speed at the end [m/s])``.

    Examples:
        >>> import torch
        >>> imagined_progress(torch.tensor([20.0, 20.0, 0.2]), torch.tensor([0.0, 2.0, -5.0]), 0.05)
        (tensor([1.0000, 1.0025, 0.0040]), tensor([20.0000, 20.1000,  0.0000]))
    """
    speed, acceleration = torch.broadcast_tensors(speed, acceleration)
    braking = acceleration < 0
    stop = torch.where(braking, speed / (-acceleration).clamp_min(1e-9), torch.full_like(speed, dt))  # [s]
    tau = stop.clamp(max=dt)  # time spent moving during the step [s]
    return speed * tau + 0.5 * acceleration * tau**2, (speed + acceleration * dt).clamp_min(0.0)


def imagined_contact(
    xy: Tensor, footprint: Tensor, mask: Tensor, ego_heading: Tensor, *, ego_length: float, ego_width: float
) -> Tensor:
    """Whether each candidate's decoded box overlaps the ego's (separating-axis test).

    Decoded positions are actor minus ego at t+k in the ego frame at t, so the ego sits at the
    origin with its imagined heading; the actor keeps its size and its heading at t (the model
    decodes no heading). Padding never touches.

    Args:
        xy: decoded relative positions [m].
        footprint: length, width [m] and heading at t [rad] of each candidate (ego frame at t).
        mask: valid candidates.
        ego_heading: the ego's heading at t+k relative to t [rad].
        ego_length, ego_width: the ego's size [m].

    Shapes:
        xy: [*B, N, 2]; footprint: [*B, N, 3]; mask: [*B, N]; ego_heading: [*B, 1]. Returns [*B, N] bool.

    Examples:
        >>> import torch
        >>> xy = torch.tensor([[[4.0, 0.0], [6.0, 0.0], [0.0, 3.0]]])  # [1, 3, 2]
        >>> footprint = torch.tensor([[4.5, 1.9, 0.0]]).expand(1, 3, 3)
        >>> imagined_contact(xy, footprint, torch.ones(1, 3, dtype=torch.bool), torch.zeros(1, 1),
        ...                  ego_length=5.0, ego_width=2.0)
        tensor([[ True, False, False]])
    """
    *B, N, _ = xy.shape
    assert footprint.shape == (*B, N, 3), (footprint.shape, (*B, N, 3))
    assert mask.shape == (*B, N) and ego_heading.shape == (*B, 1), (mask.shape, ego_heading.shape, (*B, N))
    actor = box_corners(xy, footprint[..., 2], footprint[..., 0], footprint[..., 1])  # [*B, N, 4, 2]
    ego = box_corners(
        torch.zeros_like(xy),
        ego_heading.expand(*B, N),
        xy.new_full((*B, N), ego_length),
        xy.new_full((*B, N), ego_width),
    )  # [*B, N, 4, 2]
    return boxes_overlap(actor, ego) & mask


class ImaginationStep(nn.Module):
    """One imagined frame: every valid candidate's h advances under the ego action, then is decoded.

    h_k = ``rollout.step``(h_{k-1}, a) on the valid candidates (packed, as the rollout does), the
    step head decodes (p̂, d̂, R̂) at t+k, the pool head scores the mean of h_1..h_k; the ego's
    speed and heading are integrated from the action (:func:`imagined_progress`, yaw rate · Δt).
    The ego's position moves at the speed and heading the step starts with (highway-env's order,
    as :func:`~torchrl_riskworld.geometry.ego_displacement`); a kinematic step head decodes its
    residual on the actor's constant-velocity position minus that ego position (the model's
    :func:`~torchrl_riskworld.modules.heads.kinematic_prior` under the same actions).
    The modules are shared with the model, not copied.

    Args:
        rollout: the model's action-conditioned :class:`~torchrl_riskworld.modules.rssm.ObjectRSSMRollout`.
        step_head: its :class:`~torchrl_riskworld.modules.heads.StepHead`.
        pool_head: its :class:`~torchrl_riskworld.modules.heads.PoolHead`.
        dt: Δt, duration of one step [s].
        ego_length, ego_width: the ego's size [m], for :func:`imagined_contact`.

    Shapes:
        belief, belief_sum: [*B, N, D_h]; step: [*B, 1] int64; mask: [*B, N] bool; ego_speed,
        ego_heading: [*B, 1]; ego_xy: [*B, 2]; footprint: [*B, N, 3]; actor_motion: [*B, N, 4];
        action: [*B, A]. Returns belief, belief_sum [*B, N, D_h], step, ego_speed, ego_heading,
        progress [*B, 1], ego_xy [*B, 2], xy [*B, N, 2], dist, curve, risk [*B, N] and contact
        [*B, N] bool; padding holds zeros (False).
    """

    def __init__(
        self,
        *,
        rollout: ObjectRSSMRollout,
        step_head: StepHead,
        pool_head: PoolHead,
        dt: float,
        ego_length: float = EGO_LENGTH,
        ego_width: float = EGO_WIDTH,
    ):
        super().__init__()
        if not rollout.action_dim:
            raise ValueError(
                "imagination needs an action-conditioned rollout (RiskWorldConfig.action_dim > 0)"
            )
        self.rollout, self.step_head, self.pool_head = rollout, step_head, pool_head
        self.dt, self.ego_length, self.ego_width = dt, ego_length, ego_width

    def forward(
        self,
        belief: Tensor,
        belief_sum: Tensor,
        step: Tensor,
        mask: Tensor,
        ego_speed: Tensor,
        ego_heading: Tensor,
        ego_xy: Tensor,
        footprint: Tensor,
        actor_motion: Tensor,
        action: Tensor,
    ) -> tuple[Tensor, ...]:
        *B, N, D = belief.shape
        A = self.rollout.action_dim
        assert D == self.rollout.belief_dim and belief_sum.shape == belief.shape, (
            belief.shape,
            belief_sum.shape,
            D,
        )
        assert mask.shape == (*B, N) and step.shape == (*B, 1), (mask.shape, step.shape, (*B, N))
        assert footprint.shape == (*B, N, 3), (footprint.shape, (*B, N, 3))
        assert actor_motion.shape == (*B, N, 4) and ego_xy.shape == (*B, 2), (
            actor_motion.shape,
            ego_xy.shape,
        )
        assert ego_speed.shape == (*B, 1) and ego_heading.shape == (*B, 1), (
            ego_speed.shape,
            ego_heading.shape,
        )
        assert action.shape == (*B, A), (action.shape, (*B, A))
        rows_action = action.unsqueeze(-2).expand(*B, N, A)[
            mask
        ]  # [R, A]: the ego's action, for every candidate
        rows, _ = self.rollout.step(belief[mask], rows_action)  # [R, D_h]
        belief = belief.new_zeros(belief.shape)
        belief[mask] = rows  # [*B, N, D_h]
        belief_sum = belief_sum + belief
        step = step + 1
        # the ego moves at the speed and heading the step starts with, then turns and accelerates
        heading_now = torch.cat((torch.cos(ego_heading), torch.sin(ego_heading)), dim=-1)  # [*B, 2]
        ego_xy = ego_xy + self.dt * ego_speed * heading_now
        prior = elapsed = None
        if self.step_head.decoding == "kinematic":  # the actor at its own velocity, minus the ego
            elapsed = (step.to(belief.dtype) * self.dt).expand(*B, N)  # [*B, N]: τ_k [s]
            moved = elapsed.unsqueeze(-1) * actor_motion[..., 2:]  # [*B, N, 2]
            prior = actor_motion[..., :2] + moved - ego_xy.unsqueeze(-2)  # [*B, N, 2]
        xy, dist, curve_logit = self.step_head(belief, prior, elapsed)  # [*B, N, 2], [*B, N], [*B, N]
        mean = belief_sum / step.unsqueeze(-1).to(belief.dtype)  # [*B, N, D_h], mean of h_1..h_k
        risk_logit = self.pool_head(mean.unsqueeze(-2))  # [*B, N] (a one-step "sequence": its mean is itself)
        keep = mask.unsqueeze(-1)
        xy = xy.masked_fill(~keep, 0.0)
        dist = dist.masked_fill(~mask, 0.0)
        curve = torch.sigmoid(curve_logit).masked_fill(~mask, 0.0)
        risk = torch.sigmoid(risk_logit).masked_fill(~mask, 0.0)
        progress, ego_speed = imagined_progress(
            ego_speed, action[..., _ACCELERATION : _ACCELERATION + 1], self.dt
        )
        ego_heading = ego_heading + action[..., _YAW_RATE : _YAW_RATE + 1] * self.dt
        contact = imagined_contact(
            xy, footprint, mask, ego_heading, ego_length=self.ego_length, ego_width=self.ego_width
        )
        return (
            belief,
            belief_sum,
            step,
            ego_speed,
            ego_heading,
            progress,
            ego_xy,
            xy,
            dist,
            curve,
            risk,
            contact,
        )


class ImaginationReward(nn.Module):
    """The reward and termination of an imagined step: progress, minus risk, minus contact.

    r_k = ``progress_weight`` · progress_k − ``risk_weight`` · max_i σ(R̂^i_{t+k}) −
    ``collision_penalty`` · [any contact]; terminated on a contact, truncated once k ≥ ``max_steps``.

    Args:
        progress_weight: reward per metre driven [1/m].
        risk_weight: λ, penalty per unit of the step's highest temporal risk.
        collision_penalty: penalty of an imagined contact (the episode then ends).
        max_steps: steps after which an imagination is truncated.

    Shapes:
        progress: [*B, 1] [m]; curve: [*B, N]; contact, mask: [*B, N] bool; step: [*B, 1] int64.
        Returns reward [*B, 1] and terminated, truncated, done [*B, 1] bool.

    Examples:
        >>> import torch
        >>> reward = ImaginationReward(progress_weight=1.0, risk_weight=2.0, collision_penalty=10.0,
        ...     max_steps=3)
        >>> mask = torch.tensor([[True, True, False]])
        >>> r, terminated, truncated, done = reward(torch.tensor([[1.0]]), torch.tensor([[0.1, 0.3, 0.9]]),
        ...                                         torch.zeros(1, 3,
        ...     dtype=torch.bool), mask, torch.tensor([[3]]))
        >>> r, terminated, truncated, done  # 1 - 2 * 0.3 (the padded 0.9 does not count); k = 3 truncates
        (tensor([[0.4000]]), tensor([[False]]), tensor([[True]]), tensor([[True]]))
    """

    def __init__(
        self, *, progress_weight: float, risk_weight: float, collision_penalty: float, max_steps: int
    ):
        super().__init__()
        for name, value in (
            ("progress_weight", progress_weight),
            ("risk_weight", risk_weight),
            ("collision_penalty", collision_penalty),
        ):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.progress_weight, self.risk_weight = progress_weight, risk_weight
        self.collision_penalty, self.max_steps = collision_penalty, max_steps

    def forward(
        self, progress: Tensor, curve: Tensor, contact: Tensor, mask: Tensor, step: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        *B, N = curve.shape
        assert progress.shape == (*B, 1) and step.shape == (*B, 1), (progress.shape, step.shape, B)
        assert contact.shape == (*B, N) and mask.shape == (*B, N), (contact.shape, mask.shape, (*B, N))
        risk = (
            curve.masked_fill(~mask, 0.0).amax(dim=-1, keepdim=True) if N else curve.new_zeros(*B, 1)
        )  # [*B, 1]
        terminated = (contact & mask).any(dim=-1, keepdim=True)  # [*B, 1]
        truncated = step >= self.max_steps
        reward = (
            self.progress_weight * progress
            - self.risk_weight * risk
            - self.collision_penalty * terminated.to(progress.dtype)
        )
        return reward, terminated, truncated, terminated | truncated
