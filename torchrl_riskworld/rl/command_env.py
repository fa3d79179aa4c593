"""The highway env's commands in RiskWorld's imagination: their ego actions, the policy reward, their env.

:func:`command_actions` turns each command of ``rl.env.ACTIONS`` into a constant ego action,
:func:`nearest_command` maps a continuous action back, :class:`PolicyReward` scores an imagined step
(progress minus risk, proximity and contact) and :class:`CommandImaginationEnv` imagines a one-hot command.

Examples:
    >>> import torch
    >>> nearest_command(torch.tensor([[-6.0, 0.0]]), command_actions(torch.tensor([[20.0, 0.0, 0.0]])))
    tensor([1])
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import OneHot, Unbounded

from torchrl_riskworld import keys
from torchrl_riskworld.keys import (
    IMAGINED_COMMANDS,
    IMAGINED_CONTACT,
    IMAGINED_CURVE,
    IMAGINED_DIST,
    IMAGINED_PROGRESS,
    IMAGINED_STEP,
)
from torchrl_riskworld.rl.env import ACTIONS, BRAKE, BRAKE_DECELERATION, FOLLOW, KEEP_LANE
from torchrl_riskworld.rl.model_based import ACTION_HIGH, ACTION_LOW, ObjectImaginationEnv
from torchrl_riskworld.rl.policy_nets import ACTION_SCALE

_SPEED = keys.EGO_STATE_FIELDS.index("speed")
_ACCELERATION = keys.EGO_STATE_FIELDS.index("acceleration")
_YAW_RATE = keys.EGO_STATE_FIELDS.index("yaw_rate")


def command_actions(ego_state: Tensor, brake_deceleration: float = BRAKE_DECELERATION) -> Tensor:
    """The constant ego action imagined for each command of ``rl.env.ACTIONS``, from the ego's state at t.

    ``follow``: the ego's current acceleration and yaw rate held (the IDM's latest decision);
    ``brake``: ``-brake_deceleration``, straight; ``keep_lane``: the current acceleration, straight.
    Clamped to the imagination's action bounds (``ACTION_LOW`` / ``ACTION_HIGH``).

    Args:
        ego_state: ``keys.EGO_STATE_FIELDS`` (speed [m/s], acceleration [m/s²], yaw rate [rad/s]).
        brake_deceleration: the real env's braking deceleration [m/s²], > 0.

    Shapes:
        ego_state: [*B, F_ego]. Returns [*B, C, A] (C = len(ACTIONS) rows in ACTIONS order, A = 2).

    Examples:
        >>> import torch
        >>> command_actions(torch.tensor([20.0, -1.5, 0.05]))
        tensor([[-1.5000,  0.0500],
                [-6.0000,  0.0000],
                [-1.5000,  0.0000]])
    """
    acceleration = ego_state[..., _ACCELERATION]  # [*B]
    zero = torch.zeros_like(acceleration)
    rows = [None] * len(ACTIONS)
    rows[FOLLOW] = torch.stack((acceleration, ego_state[..., _YAW_RATE]), dim=-1)
    rows[BRAKE] = torch.stack((zero - brake_deceleration, zero), dim=-1)
    rows[KEEP_LANE] = torch.stack((acceleration, zero), dim=-1)
    actions = torch.stack(rows, dim=-2)  # [*B, C, 2]
    low, high = actions.new_tensor(ACTION_LOW), actions.new_tensor(ACTION_HIGH)
    return torch.maximum(torch.minimum(actions, high), low)


def nearest_command(action: Tensor, commands: Tensor, scale: tuple[float, float] = ACTION_SCALE) -> Tensor:
    """The command whose imagined action is nearest a continuous ego action (fields divided by ``scale``).

    How a planner's continuous first action reaches the real env, which executes commands only.
    Ties go to the first command in ACTIONS order (``follow`` before ``keep_lane``: they coincide
    when the ego drives straight).

    Shapes:
        action: [*B, A]; commands: [*B, C, A] (:func:`command_actions`). Returns [*B] int64.

    Examples:
        >>> import torch
        >>> commands = command_actions(torch.tensor([20.0, 0.0, 0.0]))  # follow = keep_lane = (0, 0)
        >>> nearest_command(torch.tensor([[-4.0, 0.1], [-1.0, 0.0]]), commands.expand(2, 3, 2))
        tensor([1, 0])
    """
    *B, A = action.shape
    assert commands.shape[:-2] == tuple(B) and commands.shape[-1] == A, (commands.shape, action.shape)
    scale_ = action.new_tensor(scale)
    gap = ((commands - action.unsqueeze(-2)) / scale_).square().sum(-1)  # [*B, C]
    return gap.argmin(dim=-1)


class PolicyReward(nn.Module):
    """Progress minus imagined risk, for learning a policy in the imagination.

    r_k = ``progress_weight`` · progress_k − ``risk_weight`` · max_i σ(R̂^i_{t+k})
    − ``proximity_weight`` · max_i (1 − d̂^i_{t+k} / ``safe_distance``)₊ − ``collision_penalty`` · [any
    contact_k]

    (max over valid candidates, 0 with none). The step risk is the curve whose first crossing of
    γ_ttr is the model's time to risk, so an earlier crossing costs more steps; the proximity term
    reads the decoded distance, which the minimum distance is the minimum of. Both are
    differentiable in the action, the contact indicator is not (the critic learns it). With
    ``terminate_on_contact=False`` a contact costs the penalty at every step it lasts and ends
    nothing, as Dreamer's imagination (whose λ-return ignores dones) expects; truncated once
    k ≥ ``max_steps``.

    Args:
        progress_weight: reward per metre driven [1/m].
        risk_weight: penalty per unit of the step's highest temporal risk.
        proximity_weight: penalty per unit of the closest candidate's intrusion into ``safe_distance``.
        safe_distance: distance [m] below which a decoded candidate costs, > 0.
        collision_penalty: penalty of a step with an imagined contact.
        max_steps: steps after which an imagination is truncated.
        terminate_on_contact: end the imagination on a contact.

    Shapes:
        progress: [*B, 1] [m]; curve, dist: [*B, N]; contact, mask: [*B, N] bool; step: [*B, 1] int64.
        Returns reward [*B, 1] and terminated, truncated, done [*B, 1] bool.

    Examples:
        >>> import torch
        >>> reward = PolicyReward(risk_weight=2.0, proximity_weight=1.0, safe_distance=10.0,
        ...     collision_penalty=5.0,
        ...                       max_steps=3)
        >>> mask = torch.tensor([[True, True, False]])
        >>> r, *done = reward(torch.tensor([[1.0]]), torch.tensor([[0.1, 0.3, 0.9]]), torch.tensor([[8.0,
        ...     20.0, 1.0]]),
        ...                   torch.tensor([[False, True, True]]), mask, torch.tensor([[1]]))
        >>> r  # 1 - 2 * 0.3 - (1 - 8 / 10) - 5 (the padded slot counts for nothing)
        tensor([[-4.8000]])
        >>> [d.item() for d in done]  # terminated, truncated, done
        [False, False, False]
    """

    def __init__(
        self,
        *,
        progress_weight: float = 1.0,
        risk_weight: float = 1.0,
        proximity_weight: float = 1.0,
        safe_distance: float = 5.0,
        collision_penalty: float = 10.0,
        max_steps: int,
        terminate_on_contact: bool = False,
    ):
        super().__init__()
        weights = dict(
            progress_weight=progress_weight,
            risk_weight=risk_weight,
            proximity_weight=proximity_weight,
            collision_penalty=collision_penalty,
        )
        for name, value in weights.items():
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if safe_distance <= 0 or max_steps < 1:
            raise ValueError(
                f"safe_distance must be > 0 and max_steps >= 1, got {safe_distance}, {max_steps}"
            )
        self.progress_weight, self.risk_weight, self.proximity_weight = (
            progress_weight,
            risk_weight,
            proximity_weight,
        )
        self.safe_distance, self.collision_penalty, self.max_steps = (
            safe_distance,
            collision_penalty,
            max_steps,
        )
        self.terminate_on_contact = terminate_on_contact

    def forward(
        self, progress: Tensor, curve: Tensor, dist: Tensor, contact: Tensor, mask: Tensor, step: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        *B, N = curve.shape
        assert progress.shape == (*B, 1) and step.shape == (*B, 1), (progress.shape, step.shape, B)
        assert dist.shape == contact.shape == mask.shape == (*B, N), (
            dist.shape,
            contact.shape,
            mask.shape,
            (*B, N),
        )
        zero = curve.new_zeros(*B, 1)
        risk = curve.masked_fill(~mask, 0.0).amax(dim=-1, keepdim=True) if N else zero  # [*B, 1]
        intrusion = (1.0 - dist / self.safe_distance).clamp_min(0.0).masked_fill(~mask, 0.0)  # [*B, N]
        proximity = intrusion.amax(dim=-1, keepdim=True) if N else zero  # [*B, 1]
        touched = (contact & mask).any(dim=-1, keepdim=True)  # [*B, 1]
        reward = (
            self.progress_weight * progress
            - self.risk_weight * risk
            - self.proximity_weight * proximity
            - self.collision_penalty * touched.to(progress.dtype)
        )
        terminated = touched if self.terminate_on_contact else torch.zeros_like(touched)
        truncated = step >= self.max_steps
        return reward, terminated, truncated, terminated | truncated


_REWARD_IN = [
    IMAGINED_PROGRESS,
    IMAGINED_CURVE,
    IMAGINED_DIST,
    IMAGINED_CONTACT,
    keys.OBJECT_MASK,
    IMAGINED_STEP,
]
_REWARD_OUT = ["reward", "terminated", "truncated", "done"]


def make_policy_reward(**kwargs) -> TensorDictModule:
    """:class:`PolicyReward` (keyword arguments) as a TensorDict module on the imagination's keys.

    Pass it as ``ObjectImaginationEnv(..., reward_module=...)`` so that a planner optimises the
    same reward the policy learns.
    """
    return TensorDictModule(PolicyReward(**kwargs), in_keys=_REWARD_IN, out_keys=_REWARD_OUT)


def _horizon(model: nn.Module) -> int:
    return int(getattr(getattr(getattr(model, "rollout", None), "module", None), "horizon", 1))


class CommandImaginationEnv(ObjectImaginationEnv):
    """The imagination env with the real env's commands as its action (a one-hot over ``rl.env.ACTIONS``).

    A reset also stores ``IMAGINED_COMMANDS`` [*B, C, A], the ego action of each command at t
    (:func:`command_actions` on the window's ego state), and every step imagines the chosen command
    as ``one_hot @ commands``: a float one-hot with a straight-through gradient (TorchRL's
    ``OneHotCategorical`` ``PassThrough``) passes the imagination's gradient to the command's
    probabilities. The command is held for the whole imagination as the real env holds it for a
    frame: ``follow`` imagines the IDM's latest acceleration and yaw rate held, a simplification
    (the real IDM keeps reacting).

    Args:
        model: an action-conditioned RiskWorld model (``ObjectImaginationEnv``).

    Keyword Args:
        brake_deceleration: the real env's braking deceleration [m/s²].
        reward_module: the reward (default: :func:`make_policy_reward` with ``reward_kwargs``).
        reward_kwargs: :class:`PolicyReward` arguments other than ``max_steps``.
        max_steps: imagined steps before truncation (default: the model's horizon H).
        **kwargs: other :class:`~.model_based.ObjectImaginationEnv` arguments (scene, num_objects, batch_size,
        ...).

    Shapes:
        action: [*B, C] float one-hot; observations: ``ObjectImaginationEnv``'s and IMAGINED_COMMANDS [*B, C,
        A].
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        brake_deceleration: float = BRAKE_DECELERATION,
        reward_module: TensorDictModule | None = None,
        reward_kwargs: dict | None = None,
        max_steps: int | None = None,
        **kwargs,
    ):
        if brake_deceleration <= 0:
            raise ValueError(f"brake_deceleration must be > 0, got {brake_deceleration}")
        self.brake_deceleration = brake_deceleration
        max_steps = _horizon(model) if max_steps is None else max_steps
        if reward_module is None:
            reward_module = make_policy_reward(max_steps=max_steps, **(reward_kwargs or {}))
        super().__init__(model, reward_module=reward_module, max_steps=max_steps, **kwargs)

    def _make_specs(self, N, D, A, low, high) -> None:
        super()._make_specs(N, D, A, low, high)
        B = tuple(self.batch_size)
        self.observation_spec[IMAGINED_COMMANDS] = Unbounded((*B, len(ACTIONS), A))
        self.action_spec = OneHot(len(ACTIONS), shape=(*B, len(ACTIONS)), dtype=torch.float32)

    def initial_state(self, window: TensorDictBase) -> TensorDict:
        """``ObjectImaginationEnv.initial_state`` plus the commands' ego actions. Shapes: [*B] → [*B]."""
        state = super().initial_state(window)
        return state.set(
            IMAGINED_COMMANDS, command_actions(window.get(keys.EGO_STATE), self.brake_deceleration)
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        commands = tensordict.get(IMAGINED_COMMANDS)  # [*B, C, A]
        one_hot = tensordict.get("action").to(commands.dtype)  # [*B, C]
        assert one_hot.shape == commands.shape[:-1], (one_hot.shape, commands.shape)
        action = (one_hot.unsqueeze(-1) * commands).sum(dim=-2)  # [*B, A]: the command's ego action
        return super()._step(tensordict.clone(recurse=False).set("action", action))
