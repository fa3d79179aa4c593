"""A driving policy learned in RiskWorld's imagination, over the highway env's commands (docs/model_based.md).

:class:`CommandImaginationEnv` imagines each command of ``rl.env.ACTIONS`` as a constant ego action;
:func:`train_imagination_policy` trains an actor-critic (:mod:`.policy_nets`) in it with TorchRL's
``DreamerActorLoss`` / ``DreamerValueLoss`` on a reward of progress minus imagined risk (:class:`PolicyReward`);
:class:`CommandPolicy` and :class:`PlannerCommandPolicy` drive the real env (learned actor; CEM / MPPI).

Examples:
    >>> import torch
    >>> command_actions(torch.tensor([20.0, -1.5, 0.05])).shape  # one (acceleration, yaw rate) per command
    torch.Size([3, 2])
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.data import OneHot, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor
from torchrl.modules.planners import MPCPlannerBase
from torchrl.objectives import DreamerActorLoss, DreamerValueLoss, ValueEstimators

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
from torchrl_riskworld.rl.policy_nets import (  # re-exported: they were defined here
    ACTION_SCALE,
    LENGTH_SCALE,
    POSITION_SCALE,
    SPEED_SCALE,
    WIDTH_SCALE,
    ScenePolicyNet,
    StraightThroughOneHot,
    make_actor,
    make_value,
)

__all__ = [
    "ACTION_SCALE",
    "LENGTH_SCALE",
    "POSITION_SCALE",
    "SPEED_SCALE",
    "WIDTH_SCALE",
    "CommandImaginationEnv",
    "CommandPolicy",
    "ImaginationPolicy",
    "PlannerCommandPolicy",
    "PolicyReward",
    "ScenePolicyNet",
    "StraightThroughOneHot",
    "command_actions",
    "make_actor",
    "make_policy_reward",
    "make_value",
    "nearest_command",
    "train_imagination_policy",
]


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
    − ``proximity_weight`` · max_i (1 − d̂^i_{t+k} / ``safe_distance``)₊ − ``collision_penalty`` · [any contact_k]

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
        weights = dict(progress_weight=progress_weight, risk_weight=risk_weight, proximity_weight=proximity_weight,
                       collision_penalty=collision_penalty)  # fmt: skip
        for name, value in weights.items():
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if safe_distance <= 0 or max_steps < 1:
            raise ValueError(f"safe_distance must be > 0 and max_steps >= 1, got {safe_distance}, {max_steps}")
        self.progress_weight, self.risk_weight, self.proximity_weight = progress_weight, risk_weight, proximity_weight
        self.safe_distance, self.collision_penalty, self.max_steps = safe_distance, collision_penalty, max_steps
        self.terminate_on_contact = terminate_on_contact

    def forward(
        self, progress: Tensor, curve: Tensor, dist: Tensor, contact: Tensor, mask: Tensor, step: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        *B, N = curve.shape
        assert progress.shape == (*B, 1) and step.shape == (*B, 1), (progress.shape, step.shape, B)
        assert dist.shape == contact.shape == mask.shape == (*B, N), (dist.shape, contact.shape, mask.shape, (*B, N))
        zero = curve.new_zeros(*B, 1)
        risk = curve.masked_fill(~mask, 0.0).amax(dim=-1, keepdim=True) if N else zero  # [*B, 1]
        intrusion = (1.0 - dist / self.safe_distance).clamp_min(0.0).masked_fill(~mask, 0.0)  # [*B, N]
        proximity = intrusion.amax(dim=-1, keepdim=True) if N else zero  # [*B, 1]
        touched = (contact & mask).any(dim=-1, keepdim=True)  # [*B, 1]
        reward = (self.progress_weight * progress - self.risk_weight * risk - self.proximity_weight * proximity
                  - self.collision_penalty * touched.to(progress.dtype))  # fmt: skip
        terminated = touched if self.terminate_on_contact else torch.zeros_like(touched)
        truncated = step >= self.max_steps
        return reward, terminated, truncated, terminated | truncated


_REWARD_IN = [IMAGINED_PROGRESS, IMAGINED_CURVE, IMAGINED_DIST, IMAGINED_CONTACT, keys.OBJECT_MASK, IMAGINED_STEP]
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
        **kwargs: other :class:`~.model_based.ObjectImaginationEnv` arguments (scene, num_objects, batch_size, ...).

    Shapes:
        action: [*B, C] float one-hot; observations: ``ObjectImaginationEnv``'s and IMAGINED_COMMANDS [*B, C, A].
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
        return state.set(IMAGINED_COMMANDS, command_actions(window.get(keys.EGO_STATE), self.brake_deceleration))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        commands = tensordict.get(IMAGINED_COMMANDS)  # [*B, C, A]
        one_hot = tensordict.get("action").to(commands.dtype)  # [*B, C]
        assert one_hot.shape == commands.shape[:-1], (one_hot.shape, commands.shape)
        action = (one_hot.unsqueeze(-1) * commands).sum(dim=-2)  # [*B, A]: the command's ego action
        return super()._step(tensordict.clone(recurse=False).set("action", action))


@dataclass
class ImaginationPolicy:
    """What :func:`train_imagination_policy` returns: the actor, the critic, the env and a log per step."""

    actor: ProbabilisticActor
    value: TensorDictModule
    env: CommandImaginationEnv
    history: list[dict] = field(default_factory=list)


def train_imagination_policy(
    model: nn.Module,
    scenes: Callable[[int], TensorDictBase],
    *,
    steps: int,
    batch_size: int = 32,
    hidden_dim: int = 64,
    horizon: int | None = None,
    actor_lr: float = 3e-4,
    value_lr: float = 1e-3,
    gamma: float = 0.95,
    lmbda: float = 0.95,
    grad_clip: float = 10.0,
    reward_kwargs: dict | None = None,
    brake_deceleration: float = BRAKE_DECELERATION,
    seed: int = 0,
    callback: Callable[[int, dict], None] | None = None,
) -> ImaginationPolicy:
    """Train a command actor-critic in the imagination with TorchRL's Dreamer actor and value losses.

    Each step draws ``batch_size`` real windows (``scenes(batch_size)``, model inputs of batch
    [B]), makes them the env's scenes and runs ``DreamerActorLoss`` (imagine ``horizon`` steps under
    the actor, sampled z, λ-returns bootstrapped by the critic, gradient through the imagination)
    then ``DreamerValueLoss`` on the same imagined data. The world model is frozen.

    Args:
        model: an action-conditioned RiskWorld model (trained: the policy learns its imagination).
        scenes: draws B windows of model inputs (e.g. ``ClipDataset.sample``).
        steps: optimisation steps.
        batch_size: B, imagined scenes per step.
        hidden_dim: width of the actor and critic.
        horizon: imagined steps per scene (default: the model's H, what it was trained for).
        actor_lr, value_lr: Adam learning rates.
        gamma, lmbda: discount and λ of the λ-return (TorchRL's TDLambda estimator).
        grad_clip: max gradient norm of either network.
        reward_kwargs: :class:`PolicyReward` arguments (``terminate_on_contact`` must stay False:
            TorchRL's rollout stops every row at the first done).
        brake_deceleration: the real env's braking deceleration [m/s²].
        seed: seeds the networks' initialisation and the imagination's draws.
        callback: called as ``callback(step, log)`` after every step.

    Returns:
        :class:`ImaginationPolicy`; ``history`` holds per step ``loss_actor``, ``loss_value``,
        ``reward`` (mean imagined reward) and the share of each command in the imagination.
    """
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps and batch_size must be >= 1, got {steps}, {batch_size}")
    reward_kwargs = dict(reward_kwargs or {})
    if reward_kwargs.get("terminate_on_contact"):
        raise ValueError("terminate_on_contact must be False for Dreamer's imagination (the rollout stops at a done)")
    horizon = _horizon(model) if horizon is None else horizon
    torch.manual_seed(seed)
    model.eval()
    frozen = {name: p.requires_grad for name, p in model.named_parameters()}
    model.requires_grad_(False)
    scene = scenes(batch_size)
    env = CommandImaginationEnv(
        model,
        scene=scene,
        batch_size=[batch_size],
        max_steps=horizon,
        reward_kwargs=reward_kwargs,
        brake_deceleration=brake_deceleration,
    )
    learner = _DreamerLearner(env, batch_size, hidden_dim, horizon, actor_lr, value_lr, gamma, lmbda, grad_clip)
    history: list[dict] = []
    try:
        for step in range(steps):
            if step:
                env.set_scene(scenes(batch_size))
            log = learner.step()
            history.append(log)
            if callback is not None:
                callback(step, log)
    finally:
        for name, p in model.named_parameters():
            p.requires_grad_(frozen[name])
    return ImaginationPolicy(actor=learner.actor, value=learner.value, env=env, history=history)


class _DreamerLearner:
    """The actor, the critic, TorchRL's Dreamer actor and value losses and their optimisers, over one env."""

    def __init__(
        self,
        env: CommandImaginationEnv,
        batch_size: int,
        hidden_dim: int,
        horizon: int,
        actor_lr: float,
        value_lr: float,
        gamma: float,
        lmbda: float,
        grad_clip: float,
    ):
        self.actor, self.value = make_actor(hidden_dim), make_value(hidden_dim)
        self.actor_loss = DreamerActorLoss(self.actor, self.value, env, imagination_horizon=horizon)
        self.actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=gamma, lmbda=lmbda)
        self.value_loss = DreamerValueLoss(self.value, gamma=gamma)
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=actor_lr)
        self.value_optim = torch.optim.Adam(self.value.parameters(), lr=value_lr)
        self.grad_clip = grad_clip
        # DreamerActorLoss resets its env from the "state" and belief of its input; this env resets from
        # its scenes (set_scene), so both are empty placeholders that carry the batch size.
        self.start = TensorDict(
            {"state": torch.zeros(batch_size, 0), "belief": torch.zeros(batch_size, 0)}, [batch_size]
        )

    def step(self) -> dict:
        """One actor step, then one critic step on the same imagined data; returns the step's log."""
        losses, imagined = self.actor_loss(self.start)
        self.actor_optim.zero_grad()
        losses["loss_actor"].backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), self.grad_clip)
        self.actor_optim.step()
        value_losses, _ = self.value_loss(imagined)
        self.value_optim.zero_grad()
        value_losses["loss_value"].backward()
        nn.utils.clip_grad_norm_(self.value.parameters(), self.grad_clip)
        self.value_optim.step()
        share = imagined.get("action").detach().reshape(-1, len(ACTIONS)).mean(0)  # [C]
        return {
            "loss_actor": float(losses["loss_actor"].detach()),
            "loss_value": float(value_losses["loss_value"].detach()),
            "reward": float(imagined.get(("next", "reward")).mean()),
            **{f"share_{name}": float(share[i]) for i, name in enumerate(ACTIONS)},
        }


class CommandPolicy(nn.Module):
    """The learned actor on the real env: a window at t → the most probable command.

    The window's k = 0 imagination state (``env.initial_state``: observed positions, the heads on
    h_0, the commands' ego actions) is what the actor saw at every imagined step's start.

    Args:
        actor: :func:`make_actor`'s module, trained.
        env: a :class:`CommandImaginationEnv` on the same model (any batch size: only its
            ``initial_state`` is used).

    Shapes:
        window: model inputs of batch [*B]. Returns [*B] int64, indices into ``rl.env.ACTIONS``.
    """

    def __init__(self, actor: ProbabilisticActor, env: CommandImaginationEnv):
        super().__init__()
        self.actor, self.env = actor, env

    @torch.no_grad()
    def forward(self, window: TensorDictBase) -> Tensor:
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            state = self.env.initial_state(window)
            return self.actor(state).get("logits").argmax(dim=-1)


class PlannerCommandPolicy(nn.Module):
    """A TorchRL MPC planner (``CEMPlanner``, ``MPPIPlanner``) on the imagination → a command for the real env.

    The planner optimises continuous ego actions on a continuous ``ObjectImaginationEnv`` from the
    window at t (under ``DETERMINISTIC``: prior means); its first action goes to the real env as
    the :func:`nearest_command` of the window's :func:`command_actions`.

    Args:
        planner: an ``MPCPlannerBase`` whose env is an ``ObjectImaginationEnv`` of batch size [].
        brake_deceleration: the real env's braking deceleration [m/s²].

    Shapes:
        window: model inputs of batch [1]. Returns [1] int64.
    """

    def __init__(self, planner: MPCPlannerBase, brake_deceleration: float = BRAKE_DECELERATION):
        super().__init__()
        if tuple(planner.env.batch_size) != ():
            raise ValueError(f"the planner's env must have batch size [], got {list(planner.env.batch_size)}")
        self.planner, self.brake_deceleration = planner, brake_deceleration

    @torch.no_grad()
    def forward(self, window: TensorDictBase) -> Tensor:
        if window.batch_size != torch.Size([1]):
            raise ValueError(f"PlannerCommandPolicy takes one window (batch [1]), got {list(window.batch_size)}")
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            state = self.planner.env.reset(window[0])
            action = self.planner(state).get("action")  # [A]
        commands = command_actions(window.get(keys.EGO_STATE), self.brake_deceleration)  # [1, C, A]
        return nearest_command(action.unsqueeze(0), commands)
