"""Ego plans scored in one forward of the world model, and a planner that starts from the IDM's action.

:func:`plan_returns` is the imagined return of S ego-action sequences from one window: the action-conditioned
model runs once on all of them (:func:`~torchrl_riskworld.rl.plans.risk_under_plans`) and every imagined
step is scored by :class:`~torchrl_riskworld.rl.command_env.PolicyReward`, the reward the policy learns.
It equals :func:`~torchrl_riskworld.rl.model_based.score_action_sequences` on an
:class:`~torchrl_riskworld.rl.model_based.ObjectImaginationEnv` with the same reward (tested), without the
env's H Python-level steps.

:class:`WarmStartPlanner` searches ego-action sequences by the cross-entropy method or MPPI, starting at
the IDM's latest action held over the horizon (``follow`` of
:func:`~torchrl_riskworld.rl.command_env.command_actions`) instead of TorchRL's planners' mean 0 and
standard deviation 1: a search that starts at the driver's own plan only leaves it when the model sees a
better one. Its first action reaches the real env as the nearest command.

Examples:
    >>> import torch
    >>> from torchrl_riskworld import RiskWorldConfig, make_dummy_batch, make_riskworld
    >>> cfg = RiskWorldConfig.tiny(action_dim=2, use_world_features=False)
    >>> model = make_riskworld(cfg).eval()
    >>> window = make_dummy_batch(cfg, [1])
    >>> reward = PolicyReward(max_steps=cfg.horizon)
    >>> plan_returns(model, window, torch.zeros(3, cfg.horizon, 2), reward).shape
    torch.Size([3])
    >>> WarmStartPlanner(model, reward, candidates=8, top_k=2, iterations=1)(window).shape
    torch.Size([1])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from torchrl_riskworld import keys
from torchrl_riskworld.rl.command_env import PolicyReward, command_actions, nearest_command
from torchrl_riskworld.rl.env import ACTIONS, BRAKE_DECELERATION, FOLLOW
from torchrl_riskworld.rl.imagination_step import (
    ACTION_HIGH,
    ACTION_LOW,
    EGO_LENGTH,
    EGO_WIDTH,
    imagined_contact,
    imagined_progress,
    object_footprint,
)
from torchrl_riskworld.rl.plans import PLAN_CURVE, PLAN_DIST, PLAN_XY, risk_under_plans

_SPEED = keys.EGO_STATE_FIELDS.index("speed")
_ACCELERATION = keys.EGO_ACTION_FIELDS.index("acceleration")
_YAW_RATE = keys.EGO_ACTION_FIELDS.index("yaw_rate")
#: What :class:`WarmStartPlanner` updates its search distribution by.
UPDATES = ("cem", "mppi")


@torch.no_grad()
def plan_returns(
    model: nn.Module,
    window: TensorDictBase,
    actions: Tensor,
    reward: PolicyReward,
    *,
    ego_length: float = EGO_LENGTH,
    ego_width: float = EGO_WIDTH,
) -> Tensor:
    """The imagined return of each ego-action sequence from one window, scored step by step by ``reward``.

    Step k = 1..H of sequence s: the ego drives ``actions[s, k-1]`` (:func:`imagined_progress`, heading
    integrated from the yaw rate), the model decodes each candidate's position, distance and temporal
    risk under the whole sequence (one forward, prior means), :func:`imagined_contact` tests the boxes,
    and ``reward`` scores the step. The return sums the rewards up to and including the first done
    step (a contact with ``terminate_on_contact``, or k ≥ ``reward.max_steps``), as
    :func:`~torchrl_riskworld.rl.model_based.imagined_return` does for an env rollout.

    Args:
        model: an action-conditioned RiskWorld model (``action_dim = 2``).
        window: the model's inputs at t, batch size [] or [1].
        actions: S sequences of H ego actions (acceleration [m/s²], yaw rate [rad/s]).
        reward: the per-step reward.
        ego_length, ego_width: the ego's footprint [m].

    Shapes:
        actions: [S, H, A] with H the model's horizon. Returns [S].
    """
    if window.batch_size not in (torch.Size([]), torch.Size([1])):
        raise ValueError(f"plan_returns takes one window (batch [] or [1]), got {list(window.batch_size)}")
    if actions.dim() != 3:
        raise ValueError(f"actions must be [S, H, A], got {list(actions.shape)}")
    window = window.reshape(1)
    S, H, _ = actions.shape
    answer = risk_under_plans(model, window, actions.unsqueeze(0))[0]  # [S]; the model checks H
    mask = answer.get(keys.OBJECT_MASK)  # [S, N]
    N = mask.shape[-1]
    dt = model.heads.module.dt
    # the ego's speed and heading, step by step, as the imagination env integrates them
    speed = window.get(keys.EGO_STATE)[0, _SPEED].clamp_min(0.0).expand(S)  # [S]
    progress = []
    for k in range(H):
        moved, speed = imagined_progress(speed, actions[:, k, _ACCELERATION], dt)
        progress.append(moved)
    progress = torch.stack(progress, dim=-1)  # [S, H]
    heading = torch.cumsum(actions[..., _YAW_RATE] * dt, dim=-1)  # [S, H], after each step
    footprint = object_footprint(window.get(keys.OBJECT_STATE), window.get(keys.OBJECT_MASK))[0]  # [N, 3]
    xy = answer.get(PLAN_XY).transpose(1, 2)  # [S, H, N, 2]
    steps_mask = mask.unsqueeze(1).expand(S, H, N)
    contact = imagined_contact(
        xy,
        footprint.expand(S, H, N, 3),
        steps_mask,
        heading.unsqueeze(-1),
        ego_length=ego_length,
        ego_width=ego_width,
    )  # [S, H, N]
    step = torch.arange(1, H + 1, device=actions.device).expand(S, H).unsqueeze(-1)  # [S, H, 1]
    rewards, _, _, done = reward(
        progress.unsqueeze(-1),
        answer.get(PLAN_CURVE).transpose(1, 2),
        answer.get(PLAN_DIST).transpose(1, 2).masked_fill(~steps_mask, 0.0),
        contact,
        steps_mask,
        step,
    )  # [S, H, 1] each
    done = done.squeeze(-1).to(torch.int64)
    before = torch.cumsum(done, dim=-1) - done  # dones strictly before step k
    return (rewards.squeeze(-1) * (before == 0)).sum(dim=-1)


class WarmStartPlanner(nn.Module):
    """CEM or MPPI over ego-action sequences from the IDM's action; returns the nearest real-env command.

    Each frame the search distribution starts at the mean μ = the ``follow`` action of
    :func:`~torchrl_riskworld.rl.command_env.command_actions` (the ego's current acceleration and yaw
    rate: the IDM's latest decision) at every step and the standard deviation ``initial_std``. Each of
    ``iterations`` rounds scores, with :func:`plan_returns`, μ itself, every real-env command held over
    the horizon (the plans :class:`~torchrl_riskworld.rl.plans.PlanShield` compares) and draws around μ
    up to ``candidates`` sequences in all, clamped to the action bounds; each draw's noise is held over
    blocks of ``hold_steps`` steps, since noise drawn anew every 50 ms step averages out over a 3 s
    horizon and never brakes for real. Then (μ, σ) is refitted: ``"cem"`` to the ``top_k`` best
    sequences, ``"mppi"`` to all of them weighted by softmax(return / ``temperature``). The plan is
    ``"cem"``'s best-scored sequence over all rounds (the mean of elites that brake at different moments
    brakes at none of them) and ``"mppi"``'s final μ (its weighted mean, as MPPI defines it); its first
    action goes to the real env as its :func:`~torchrl_riskworld.rl.command_env.nearest_command`.
    Draws come from the planner's own generator (:meth:`manual_seed`), so a scene driven twice plans the
    same.

    Args:
        model: an action-conditioned RiskWorld model (``action_dim = 2``).
        reward: the per-step reward, e.g. ``PolicyReward(max_steps=H, ...)``.
        update: ``"cem"`` or ``"mppi"``.
        candidates: sequences scored per round, > the number of commands + 1.
        top_k: elite sequences of ``"cem"``, 2 ≤ top_k ≤ candidates.
        iterations: rounds per frame, ≥ 1.
        initial_std: the first round's standard deviation per action field (acceleration [m/s²], yaw
            rate [rad/s]), > 0.
        hold_steps: steps each drawn noise value is held for, ≥ 1.
        temperature: ``"mppi"``'s softmax temperature (return units), > 0.
        brake_deceleration: the real env's braking deceleration [m/s²].
        seed: seed of the draws.

    Shapes:
        window: model inputs of batch [1]. Returns [1] int64.
    """

    def __init__(
        self,
        model: nn.Module,
        reward: PolicyReward,
        *,
        update: str = "cem",
        candidates: int = 32,
        top_k: int = 4,
        iterations: int = 3,
        initial_std: Sequence[float] = (3.0, 0.05),
        hold_steps: int = 10,
        temperature: float = 1.0,
        brake_deceleration: float = BRAKE_DECELERATION,
        seed: int = 0,
    ):
        super().__init__()
        if update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}, got {update!r}")
        fixed = 1 + len(ACTIONS)  # μ and the commands' own plans
        if candidates <= fixed or iterations < 1 or hold_steps < 1 or not 2 <= top_k <= candidates:
            raise ValueError(
                f"need candidates > {fixed}, iterations >= 1, hold_steps >= 1 and 2 <= top_k <= candidates; "
                f"got {candidates}, {iterations}, {hold_steps}, {top_k}"
            )
        if len(initial_std) != len(keys.EGO_ACTION_FIELDS) or min(initial_std) <= 0 or temperature <= 0:
            raise ValueError(
                f"initial_std needs {len(keys.EGO_ACTION_FIELDS)} values > 0 and temperature > 0; got "
                f"{tuple(initial_std)}, {temperature}"
            )
        if keys.EGO_FUTURE_ACTION not in set(getattr(model, "in_keys", ())):
            raise ValueError(
                "WarmStartPlanner needs an action-conditioned model (RiskWorldConfig(action_dim=2))"
            )
        self.model, self.reward, self.update = model, reward, update
        self.candidates, self.top_k, self.iterations = candidates, top_k, iterations
        self.hold_steps = hold_steps
        self.initial_std, self.temperature = tuple(float(s) for s in initial_std), float(temperature)
        self.brake_deceleration = brake_deceleration
        self.horizon = model.rollout.module.horizon
        self.generator = torch.Generator()
        self.manual_seed(seed)

    def manual_seed(self, seed: int) -> WarmStartPlanner:
        """Restart the draws from ``seed`` (e.g. once per scene)."""
        self.generator.manual_seed(int(seed))
        return self

    @torch.no_grad()
    def plan(self, window: TensorDictBase) -> Tensor:
        """The planned sequence [H, A] from one window (batch [1]): CEM's best, MPPI's final mean."""
        if window.batch_size != torch.Size([1]):
            raise ValueError(f"WarmStartPlanner takes one window (batch [1]), got {list(window.batch_size)}")
        commands = command_actions(window.get(keys.EGO_STATE), self.brake_deceleration)[0]  # [C, A]
        H, (C, A) = self.horizon, commands.shape
        held = commands.unsqueeze(1).expand(C, H, A)  # [C, H, A]: each command over the horizon
        mean = held[FOLLOW].clone()  # [H, A]
        std = mean.new_tensor(self.initial_std).expand_as(mean).clone()
        low, high = mean.new_tensor(ACTION_LOW), mean.new_tensor(ACTION_HIGH)
        draws, blocks = self.candidates - 1 - C, -(-H // self.hold_steps)
        best: tuple[Tensor, Tensor] | None = None  # the highest return scored and its sequence
        for _ in range(self.iterations):
            noise = torch.randn((draws, blocks, A), generator=self.generator, dtype=mean.dtype).to(
                mean.device
            )
            noise = noise.repeat_interleave(self.hold_steps, dim=1)[:, :H]  # [draws, H, A]
            sequences = torch.cat((mean.unsqueeze(0), held, mean + std * noise))  # [S, H, A]: μ first
            sequences = torch.maximum(torch.minimum(sequences, high), low)
            returns = plan_returns(self.model, window, sequences, self.reward)  # [S]
            top = int(returns.argmax())
            if best is None or returns[top] > best[0]:
                best = (returns[top], sequences[top])
            if self.update == "cem":
                elite = sequences[returns.topk(self.top_k).indices]  # [top_k, H, A]
                mean, std = elite.mean(dim=0), elite.std(dim=0)
            else:
                weight = torch.softmax(returns / self.temperature, dim=0)[:, None, None]  # [S, 1, 1]
                mean = (weight * sequences).sum(dim=0)
                std = (weight * (sequences - mean) ** 2).sum(dim=0).sqrt()
        return best[1] if self.update == "cem" else mean

    def forward(self, window: TensorDictBase) -> Tensor:
        first = self.plan(window)[0]  # [A]
        commands = command_actions(window.get(keys.EGO_STATE), self.brake_deceleration)  # [1, C, A]
        return nearest_command(first.unsqueeze(0), commands)
