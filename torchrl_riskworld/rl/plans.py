"""The risk of every object if the ego follows plan a: candidate ego plans and the model's answer to each.

:func:`plan_actions` builds the ego actions of a handful of candidate plans (keep speed, brake, change lane
left or right) over the model's horizon; :func:`risk_under_plans` runs an action-conditioned RiskWorld
model (``RiskWorldConfig(action_dim=2)``) once per plan on the same window and returns each object's risk
score, decoded trajectory, minimum distance and time-to-risk under each plan; :class:`PlanShield` drives
the real env's commands with it (docs/model_based.md, "Planner-conditioned rollouts").

Examples:
    >>> import torch
    >>> plan_actions(torch.tensor([20.0]), horizon=4, dt=0.5, plans=("keep_speed", "brake"))[0, :, 0, 0]
    tensor([ 0., -6.])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import keys
from torchrl_riskworld.rl.command_env import command_actions
from torchrl_riskworld.rl.env import BRAKE_DECELERATION, FOLLOW
from torchrl_riskworld.rl.imagination_step import ACTION_HIGH, ACTION_LOW
from torchrl_riskworld.rl.shield import TRIGGERS

#: The candidate plans :func:`plan_actions` knows, in their default order.
PLANS = ("keep_speed", "brake", "change_left", "change_right")
#: Lateral offset of a lane change [m] (highway-env's lane width).
LANE_CHANGE_OFFSET = 4.0
#: Duration of a lane change [s].
LANE_CHANGE_TIME = 3.0

_YAW_RATE = keys.EGO_ACTION_FIELDS.index("yaw_rate")
_ACCELERATION = keys.EGO_ACTION_FIELDS.index("acceleration")
#: Keys of :func:`risk_under_plans`' output (batch [*B, P]).
PLAN_RISK = ("plan", "risk")  # [*B, P, N] σ(r_t^i) under the plan; 0 for padding
PLAN_XY = ("plan", "xy")  # [*B, P, N, H, 2] [m] decoded actor minus ego, ego frame at t
PLAN_DIST = ("plan", "dist")  # [*B, P, N, H] [m] decoded distance to the ego
PLAN_CURVE = ("plan", "curve")  # [*B, P, N, H] σ(R̂_{t+k}), the temporal risk; 0 for padding
PLAN_MIN_DIST = ("plan", "min_dist")  # [*B, P, N] [m]
PLAN_TTR = ("plan", "ttr")  # [*B, P, N] [s], NaN where the curve never crosses
PLAN_ACTION = ("plan", "action")  # [*B, P, H, A] the plan's ego actions


def plan_actions(
    ego_speed: Tensor,
    *,
    horizon: int,
    dt: float,
    plans: Sequence[str] = PLANS,
    brake_deceleration: float = BRAKE_DECELERATION,
    lane_offset: float = LANE_CHANGE_OFFSET,
    lane_change_time: float = LANE_CHANGE_TIME,
) -> Tensor:
    """The ego actions (acceleration [m/s²], yaw rate [rad/s]) of each plan over H steps, from its speed.

    ``keep_speed``: (0, 0). ``brake``: (-``brake_deceleration``, 0), stopping at zero speed.
    ``change_left`` / ``change_right``: the speed kept and a yaw-rate profile that moves the ego
    sideways by ``lane_offset`` [m] (left is +y) over ``lane_change_time`` [s] and straightens it:
    lateral offset w·(τ/T − sin(2πτ/T) / 2π), i.e. heading ψ(τ) = (w / (v T)) · (1 − cos(2πτ/T)) at
    small angles; each step's yaw rate is its share of that heading change, zero after T. Every
    action is clamped to the imagination's bounds (``ACTION_LOW`` / ``ACTION_HIGH``): a harder brake
    than 6 m/s² is not imagined, and at a very low speed a lane change cannot be driven and moves
    the ego less.

    Args:
        ego_speed: the ego's speed at t [m/s].
        horizon: H, steps of the plan.
        dt: Δt [s].
        plans: names from :data:`PLANS`.
        brake_deceleration: > 0 [m/s²].
        lane_offset: lateral offset of a lane change [m], > 0.
        lane_change_time: duration of a lane change [s], > 0.

    Shapes:
        ego_speed: [*B]. Returns [*B, P, H, 2].

    Examples:
        >>> import torch
        >>> from torchrl_riskworld.geometry import ego_displacement
        >>> actions = plan_actions(torch.tensor(20.0), horizon=80, dt=0.05, plans=("change_left",))
        >>> end = ego_displacement(torch.tensor(20.0), actions[0], 0.05)[-1]  # after 4 s
        >>> round(end[1].item(), 1)  # 4 m to the left
        4.0
    """
    unknown = [name for name in plans if name not in PLANS]
    if unknown:
        raise ValueError(f"unknown plans {unknown}; choose from {PLANS}")
    if not plans:
        raise ValueError("plans is empty")
    if min(brake_deceleration, lane_offset, lane_change_time) <= 0:
        raise ValueError("brake_deceleration, lane_offset and lane_change_time must be > 0")
    tau = torch.arange(horizon, dtype=ego_speed.dtype, device=ego_speed.device) * dt  # [H] step start [s]
    # Each step's yaw rate adds the profile's heading change over the step, so that the heading at every
    # step start is the profile's own (the position moves at the heading a step starts with).
    T, w = lane_change_time, lane_offset
    start, end = tau.clamp(max=T), (tau + dt).clamp(max=T)
    phase_start, phase_end = 2 * math.pi * start / T, 2 * math.pi * end / T  # [H]
    lateral_gain = (w / T) * (torch.cos(phase_start) - torch.cos(phase_end)) / dt  # [H] [m/s²]
    yaw_left = lateral_gain / ego_speed.clamp_min(1e-3).unsqueeze(-1)  # [*B, H] [rad/s]
    zero = torch.zeros_like(yaw_left)
    rows = {
        "keep_speed": (zero, zero),
        "brake": (zero - brake_deceleration, zero),
        "change_left": (zero, yaw_left),
        "change_right": (zero, -yaw_left),
    }
    actions = torch.stack([torch.stack(rows[name], dim=-1) for name in plans], dim=-3)  # [*B, P, H, 2]
    low, high = actions.new_tensor(ACTION_LOW), actions.new_tensor(ACTION_HIGH)
    return torch.maximum(torch.minimum(actions, high), low)


@torch.no_grad()
def risk_under_plans(model: nn.Module, window: TensorDictBase, actions: Tensor) -> TensorDict:
    """Each object's risk, trajectory, minimum distance and time-to-risk if the ego follows each plan.

    The window (model inputs at t, any batch [*B]) is repeated once per plan, the plan's actions
    are set as ``("ego", "future_action")`` and the action-conditioned model runs on all of them in
    one forward, in eval mode under ``DETERMINISTIC`` (the posterior mean at k = 0, prior means
    after); the model's mode is restored after. With kinematic decoding the decoded positions start
    from the plan's own kinematics (the actor keeps its velocity, the ego drives the plan), so even
    before training the answer follows the plan.

    Args:
        model: a RiskWorld model with ``action_dim == 2`` (it reads ``("ego", "future_action")``).
        window: the model's inputs at t, batch size [*B] (targets and bookkeeping are ignored).
        actions: the plans' ego actions, e.g. :func:`plan_actions`.

    Shapes:
        actions: [*B, P, H, A]. Returns a TensorDict of batch size [*B, P] with :data:`PLAN_RISK`,
        :data:`PLAN_MIN_DIST`, :data:`PLAN_TTR` [*B, P, N], :data:`PLAN_XY` [*B, P, N, H, 2],
        :data:`PLAN_DIST`, :data:`PLAN_CURVE` [*B, P, N, H],
        :data:`PLAN_ACTION` [*B, P, H, A] and ``("objects", "mask")`` [*B, P, N].
    """
    if keys.EGO_FUTURE_ACTION not in set(getattr(model, "in_keys", ())):
        raise ValueError(
            "risk_under_plans needs an action-conditioned model (RiskWorldConfig(action_dim=2)); this one "
            "reads no ego action"
        )
    B = tuple(window.batch_size)
    if actions.dim() != len(B) + 3 or tuple(actions.shape[: len(B)]) != B:
        raise ValueError(f"actions must be [*B, P, H, A] with *B = {list(B)}, got {list(actions.shape)}")
    P = actions.shape[len(B)]
    inputs = window.select(*(key for key in model.in_keys if key != keys.EGO_FUTURE_ACTION), strict=False)
    repeated = inputs.unsqueeze(len(B)).expand(*B, P).clone()  # [*B, P]
    repeated.set(keys.EGO_FUTURE_ACTION, actions.to(repeated.device))
    was_training = model.training
    model.eval()
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = model(repeated.reshape(-1)).reshape(*B, P)
    finally:
        model.train(was_training)
    mask = out.get(keys.OBJECT_MASK)
    return TensorDict(
        {
            PLAN_RISK: torch.sigmoid(out.get(keys.RISK_LOGIT)).masked_fill(~mask, 0.0),
            PLAN_XY: out.get(keys.PRED_XY),
            PLAN_DIST: out.get(keys.PRED_DIST),
            PLAN_CURVE: torch.sigmoid(out.get(keys.CURVE_LOGIT)).masked_fill(~mask.unsqueeze(-1), 0.0),
            PLAN_MIN_DIST: out.get(keys.MIN_DIST),
            PLAN_TTR: out.get(keys.TTR),
            PLAN_ACTION: actions,
            keys.OBJECT_MASK: mask,
        },
        batch_size=[*B, P],
    )


class PlanShield(nn.Module):
    """Follow the base driver unless the model foresees an urgent object under it, then the safest command.

    At each frame the real env's commands (``rl.env.ACTIONS``: ``follow`` the IDM, ``brake``,
    ``keep_lane``) are imagined as plans, each held over the horizon (``command_actions``), and scored
    by :func:`risk_under_plans`. Under ``follow`` an object is urgent when its time-to-risk is below
    ``ttr_threshold`` [s] and, with ``trigger="flag"``, its risk is ≥ ``threshold`` (``"curve"``: the
    curve's crossing alone, as :class:`~torchrl_riskworld.rl.shield.RiskShield`); with none the command
    is ``follow``, else the command whose smallest predicted minimum distance over the objects is
    largest (ties: the lower command index, ``follow`` first).

    Args:
        model: an action-conditioned RiskWorld model (``action_dim = 2``).
        threshold: η on σ(r), e.g. the checkpoint's (chosen on val).
        ttr_threshold: urgency [s].
        brake_deceleration: the real env's braking deceleration [m/s²].
        trigger: ``"flag"`` or ``"curve"`` (above).

    Shapes:
        window: model inputs of batch [1]. Returns [1] int64.
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        threshold: float,
        ttr_threshold: float = 1.5,
        brake_deceleration: float = BRAKE_DECELERATION,
        trigger: str = "flag",
    ):
        super().__init__()
        if trigger not in TRIGGERS:
            raise ValueError(f"trigger must be one of {TRIGGERS}, got {trigger!r}")
        self.model, self.threshold, self.ttr_threshold = model, threshold, ttr_threshold
        self.brake_deceleration, self.trigger = brake_deceleration, trigger
        if keys.EGO_FUTURE_ACTION not in set(getattr(model, "in_keys", ())):
            raise ValueError("PlanShield needs an action-conditioned model (RiskWorldConfig(action_dim=2))")
        self.horizon = model.rollout.module.horizon

    @torch.no_grad()
    def forward(self, window: TensorDictBase) -> Tensor:
        if window.batch_size != torch.Size([1]):
            raise ValueError(f"PlanShield takes one window (batch [1]), got {list(window.batch_size)}")
        commands = command_actions(window.get(keys.EGO_STATE), self.brake_deceleration)  # [1, C, A]
        plans = commands.unsqueeze(-2).expand(*commands.shape[:-1], self.horizon, commands.shape[-1])
        answer = risk_under_plans(self.model, window, plans)  # [1, C]
        mask = answer.get(keys.OBJECT_MASK)[:, FOLLOW]  # [1, N]
        ttr = answer.get(PLAN_TTR)[:, FOLLOW].nan_to_num(nan=torch.inf)
        urgent = (ttr < self.ttr_threshold) & mask
        if self.trigger == "flag":
            urgent = urgent & (answer.get(PLAN_RISK)[:, FOLLOW] >= self.threshold)
        if not bool(urgent.any()):
            return torch.full((1,), FOLLOW, dtype=torch.int64)
        clearance = answer.get(PLAN_MIN_DIST).masked_fill(
            ~answer.get(keys.OBJECT_MASK), torch.inf
        )  # [1, C, N]
        return clearance.amin(dim=-1).argmax(dim=-1)  # [1]: the first of the largest
