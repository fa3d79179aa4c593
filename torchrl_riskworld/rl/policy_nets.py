"""The command actor and the critic that :func:`~torchrl_riskworld.rl.policy.train_imagination_policy` trains.

:class:`ScenePolicyNet` reads the imagination's observations (a masked max over candidates, then the
ego's speed and commands); :func:`make_actor` wraps it as a one-hot ``ProbabilisticActor`` with a
straight-through gradient, :func:`make_value` as the critic. :mod:`~torchrl_riskworld.rl.policy`
re-exports every name.

Examples:
    >>> make_actor(hidden_dim=8).out_keys
    ['logits', 'action']
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import OneHotCategorical, ReparamGradientStrategy

from torchrl_riskworld import keys
from torchrl_riskworld.keys import (
    IMAGINED_COMMANDS,
    IMAGINED_CURVE,
    IMAGINED_DIST,
    IMAGINED_EGO_SPEED,
    IMAGINED_FOOTPRINT,
    IMAGINED_RISK,
    IMAGINED_XY,
)
from torchrl_riskworld.rl.env import ACTIONS

__all__ = [
    "ACTION_SCALE",
    "LENGTH_SCALE",
    "POSITION_SCALE",
    "SPEED_SCALE",
    "WIDTH_SCALE",
    "ScenePolicyNet",
    "StraightThroughOneHot",
    "make_actor",
    "make_value",
]

#: Scales of the policy's inputs: positions and distances [m], speeds [m/s], sizes [m].
POSITION_SCALE, SPEED_SCALE, LENGTH_SCALE, WIDTH_SCALE = 50.0, 30.0, 5.0, 2.0
#: Scale of each ego action field (acceleration [m/s²], yaw rate [rad/s]): the action bounds.
ACTION_SCALE = (6.0, 1.0)


class ScenePolicyNet(nn.Module):
    """Scene features → outputs: a per-candidate MLP, a masked max over candidates, then an MLP with the
    ego's.

    A candidate's features: position and distance / ``POSITION_SCALE``, step risk, pooled risk,
    length, width (scaled) and cos/sin of its heading; the ego's: speed / ``SPEED_SCALE`` and, for
    the actor, each command's ego action / ``ACTION_SCALE``. A scene without candidates pools to 0.

    Args:
        hidden_dim: D, width of every layer.
        out_features: outputs (C logits for the actor, 1 for the value).
        num_commands: C, number of commands read (0: none, for a value).

    Shapes:
        xy: [*B, N, 2]; dist, curve, risk: [*B, N]; footprint: [*B, N, 3]; mask: [*B, N] bool;
        ego_speed: [*B, 1]; commands: [*B, C, 2] (only when ``num_commands``). Returns [*B, out_features].
    """

    def __init__(self, hidden_dim: int, out_features: int, num_commands: int = 0):
        super().__init__()
        self.num_commands = num_commands
        self.objects = nn.Sequential(
            nn.Linear(9, hidden_dim), nn.ELU(), nn.Linear(hidden_dim, hidden_dim), nn.ELU()
        )
        self.head = nn.Sequential(
            nn.Linear(hidden_dim + 1 + 2 * num_commands, hidden_dim),
            nn.ELU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ELU(),
            nn.Linear(hidden_dim, out_features),
        )

    def forward(
        self,
        xy: Tensor,
        dist: Tensor,
        curve: Tensor,
        risk: Tensor,
        footprint: Tensor,
        mask: Tensor,
        ego_speed: Tensor,
        commands: Tensor | None = None,
    ) -> Tensor:
        *B, N, _ = xy.shape
        assert dist.shape == curve.shape == risk.shape == mask.shape == (*B, N), (
            dist.shape,
            mask.shape,
            (*B, N),
        )
        assert footprint.shape == (*B, N, 3) and ego_speed.shape == (*B, 1), (
            footprint.shape,
            ego_speed.shape,
        )
        features = torch.cat(
            (
                xy / POSITION_SCALE,
                (dist / POSITION_SCALE).unsqueeze(-1),
                curve.unsqueeze(-1),
                risk.unsqueeze(-1),
                footprint[..., :1] / LENGTH_SCALE,
                footprint[..., 1:2] / WIDTH_SCALE,
                footprint[..., 2:].cos(),
                footprint[..., 2:].sin(),
            ),
            dim=-1,
        )  # [*B, N, 9]
        embedded = self.objects(features).masked_fill(~mask.unsqueeze(-1), float("-inf"))  # [*B, N, D]
        pooled = embedded.amax(dim=-2) if N else embedded.new_zeros(*B, embedded.shape[-1])  # [*B, D]
        pooled = torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))  # no candidate: 0
        ego = [ego_speed / SPEED_SCALE]
        if self.num_commands:
            assert commands is not None and commands.shape == (*B, self.num_commands, 2), (commands, B)
            ego.append((commands / commands.new_tensor(ACTION_SCALE)).flatten(-2))  # [*B, 2C]
        return self.head(torch.cat((pooled, *ego), dim=-1))


class StraightThroughOneHot(OneHotCategorical):
    """TorchRL's ``OneHotCategorical`` whose ``rsample`` (a one-hot plus p − sg(p), the ``PassThrough``
    straight-through estimator) is what a RANDOM draw returns: ``torch.distributions.Categorical``
    declares ``has_rsample = False``, so a probabilistic module would call the gradient-free ``sample``."""

    has_rsample = True


_SCENE_IN = [
    IMAGINED_XY,
    IMAGINED_DIST,
    IMAGINED_CURVE,
    IMAGINED_RISK,
    IMAGINED_FOOTPRINT,
    keys.OBJECT_MASK,
    IMAGINED_EGO_SPEED,
]


def make_actor(hidden_dim: int = 64) -> ProbabilisticActor:
    """The command actor: logits [*B, C] from the scene and the commands, a ``OneHotCategorical`` over them.

    Under ``ExplorationType.RANDOM`` it draws a one-hot with a straight-through gradient; under
    ``DETERMINISTIC`` it takes the most probable command. Writes ``"logits"`` and ``"action"`` [*B, C].
    """
    net = ScenePolicyNet(hidden_dim, len(ACTIONS), num_commands=len(ACTIONS))
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=[*_SCENE_IN, IMAGINED_COMMANDS], out_keys=["logits"]),
        in_keys=["logits"],
        distribution_class=StraightThroughOneHot,
        distribution_kwargs={"grad_method": ReparamGradientStrategy.PassThrough},
    )


def make_value(hidden_dim: int = 64) -> TensorDictModule:
    """The critic: ``"state_value"`` [*B, 1] from the scene (no commands, so that it also scores the
    continuous imagination, e.g. as MPPI's value)."""
    return TensorDictModule(ScenePolicyNet(hidden_dim, 1), in_keys=list(_SCENE_IN), out_keys=["state_value"])
