"""A driving policy learned in RiskWorld's imagination, over the highway env's commands (docs/model_based.md).

:class:`CommandImaginationEnv` imagines each command of ``rl.env.ACTIONS`` as a constant ego action;
:func:`train_imagination_policy` trains an actor-critic (:mod:`.policy_nets`) in it with TorchRL's
``DreamerActorLoss`` / ``DreamerValueLoss`` on a reward of progress minus imagined risk
(:class:`PolicyReward`);
:class:`CommandPolicy` and :class:`PlannerCommandPolicy` drive the real env (learned actor; CEM / MPPI).

Examples:
    >>> import torch
    >>> command_actions(torch.tensor([20.0, -1.5, 0.05])).shape  # one (acceleration, yaw rate) per command
    torch.Size([3, 2])
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor
from torchrl.modules.planners import MPCPlannerBase
from torchrl.objectives import DreamerActorLoss, DreamerValueLoss, ValueEstimators

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import CheckpointError
from torchrl_riskworld.data.safe_io import load_tensors
from torchrl_riskworld.rl.command_env import (  # re-exported: they were defined here
    CommandImaginationEnv,
    PolicyReward,
    _horizon,
    command_actions,
    make_policy_reward,
    nearest_command,
)
from torchrl_riskworld.rl.env import ACTIONS, BRAKE_DECELERATION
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
    "load_imagination_policy",
    "save_imagination_policy",
    "train_imagination_policy",
]


@dataclass
class ImaginationPolicy:
    """What :func:`train_imagination_policy` returns: the actor, the critic, the env and a log per step."""

    actor: ProbabilisticActor
    value: TensorDictModule
    env: CommandImaginationEnv
    history: list[dict] = field(default_factory=list)


def save_imagination_policy(policy: ImaginationPolicy, path: str | os.PathLike, *, settings: dict) -> None:
    """Write the actor, the critic, the training log and ``settings`` (with ``hidden_dim``) to ``path``.

    :func:`load_imagination_policy` reads it back without running code.
    """
    if "hidden_dim" not in settings:
        raise ValueError("settings must name the networks' hidden_dim")
    payload = {
        "actor": policy.actor.state_dict(),
        "value": policy.value.state_dict(),
        "history": policy.history,
        "settings": settings,
    }
    torch.save(payload, path)


def load_imagination_policy(
    path: str | os.PathLike, model: nn.Module, *, num_objects: int
) -> ImaginationPolicy:
    """The actor and critic :func:`save_imagination_policy` wrote, over ``model``'s command imagination.

    Read through ``load_tensors`` (``weights_only``: a pickle is refused).

    Raises:
        FileNotFoundError: no such file. CheckpointError: not such a file, or networks that do not fit.
    """
    saved = load_tensors(path, CheckpointError, what="policy checkpoint")
    if not isinstance(saved, dict) or not {"actor", "value", "settings"} <= set(saved):
        raise CheckpointError(f"{path}: not a saved imagination policy (needs actor, value and settings)")
    try:
        hidden = int(saved["settings"]["hidden_dim"])
        actor, value = make_actor(hidden), make_value(hidden)
        actor.load_state_dict(saved["actor"])
        value.load_state_dict(saved["value"])
    except (KeyError, TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(f"{path}: its actor or critic does not fit ({error})") from error
    env = CommandImaginationEnv(model, num_objects=num_objects, batch_size=[])
    return ImaginationPolicy(actor=actor, value=value, env=env, history=list(saved.get("history", [])))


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
    reward_kwargs = _checked_reward_kwargs(steps, batch_size, reward_kwargs)
    horizon = _horizon(model) if horizon is None else horizon
    torch.manual_seed(seed)
    frozen = _freeze(model)
    scene = scenes(batch_size)
    env = CommandImaginationEnv(
        model,
        scene=scene,
        batch_size=[batch_size],
        max_steps=horizon,
        reward_kwargs=reward_kwargs,
        brake_deceleration=brake_deceleration,
    )
    learner = _DreamerLearner(
        env, batch_size, hidden_dim, horizon, actor_lr, value_lr, gamma, lmbda, grad_clip
    )
    try:
        history = _learn(learner, env, scenes, steps, batch_size, callback)
    finally:
        for name, p in model.named_parameters():
            p.requires_grad_(frozen[name])
    return ImaginationPolicy(actor=learner.actor, value=learner.value, env=env, history=history)


def _checked_reward_kwargs(steps: int, batch_size: int, reward_kwargs: dict | None) -> dict:
    """A copy of ``reward_kwargs``, after checking the training arguments Dreamer's imagination needs."""
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps and batch_size must be >= 1, got {steps}, {batch_size}")
    reward_kwargs = dict(reward_kwargs or {})
    if reward_kwargs.get("terminate_on_contact"):
        raise ValueError(
            "terminate_on_contact must be False for Dreamer's imagination (the rollout stops at a done)"
        )
    return reward_kwargs


def _freeze(model: nn.Module) -> dict[str, bool]:
    """The world model in eval mode without gradients; returns each parameter's former ``requires_grad``."""
    model.eval()
    frozen = {name: p.requires_grad for name, p in model.named_parameters()}
    model.requires_grad_(False)
    return frozen


def _learn(
    learner: _DreamerLearner,
    env: CommandImaginationEnv,
    scenes: Callable[[int], TensorDictBase],
    steps: int,
    batch_size: int,
    callback: Callable[[int, dict], None] | None,
) -> list[dict]:
    """The training loop: fresh scenes after the first step, one learner step each; returns the logs."""
    history: list[dict] = []
    for step in range(steps):
        if step:
            env.set_scene(scenes(batch_size))
        log = learner.step()
        history.append(log)
        if callback is not None:
            callback(step, log)
    return history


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
    """A TorchRL MPC planner (``CEMPlanner``, ``MPPIPlanner``) on the imagination → a command for the real
    env.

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
            raise ValueError(
                f"PlannerCommandPolicy takes one window (batch [1]), got {list(window.batch_size)}"
            )
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            state = self.planner.env.reset(window[0])
            action = self.planner(state).get("action")  # [A]
        commands = command_actions(window.get(keys.EGO_STATE), self.brake_deceleration)  # [1, C, A]
        return nearest_command(action.unsqueeze(0), commands)
