"""The object RSSM under TorchRL's RSSM signatures, and the object rollout on TorchRL's parts.

TorchRL's prior maps ``(state, belief, action) -> (prior_mean, prior_std, state, belief)`` and its
posterior ``(belief, obs_embedding) -> (posterior_mean, posterior_std, state)``; ``RSSMRollout``,
Dreamer's world model and model-based envs compose them as TensorDict modules under the keys of
:func:`torchrl_prior_module` / :func:`torchrl_posterior_module`. :class:`TorchRLStylePrior` and
:class:`TorchRLStylePosterior` give the object RSSM those signatures; :class:`TorchRLPartsRollout`
is :class:`~torchrl_riskworld.modules.rssm.ObjectRSSMRollout`'s interface (and keys) built on
TorchRL's ``RSSMPrior`` / ``RSSMPosterior``. docs/model_based.md shows both in use.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from torchrl_riskworld.modules.mlp import MLP
from torchrl_riskworld.modules.rssm import ObjectRSSMPosterior, ObjectRSSMRollout, follows_exploration


def _noise_like(std: Tensor, noise: Tensor | None, sample: bool) -> Tensor:
    # Given noise, else a draw when sampling (set_exploration_type first, then ``sample``), else zero.
    if noise is not None:
        return noise
    return torch.randn_like(std) if follows_exploration(sample) else torch.zeros_like(std)


class TorchRLStylePrior(nn.Module):
    """The object transition with TorchRL's ``RSSMPrior`` signature.

    ``forward(state, belief, action)`` returns ``(prior_mean, prior_std, state', belief')`` with
    z' = mean + noise · std, (mean, std) = p(z | h[, a]) and h' = GRU(z', h): one step of
    :meth:`ObjectRSSMRollout.step`. The object transition is Markov in h, so ``state`` (the
    previous z) is read for its shape only. As TorchRL's prior, it samples unless ``noise`` is
    given (``noise = 0``: the mean); inside ``set_exploration_type`` RANDOM samples and the other
    types use the mean, and ``sample=False`` at construction uses the mean outside any block.

    Args:
        rollout: the object rollout whose prior and GRU cell are used (shared, not copied).
        sample: draw z' when no ``noise`` is passed (TorchRL's behaviour) or use the mean.

    Shapes:
        state: [*, Z]; belief: [*, D_h]; action: [*, A] (A = 0 allowed for an action-free prior).
        Returns [*, Z], [*, Z], [*, Z], [*, D_h].
    """

    def __init__(self, rollout: ObjectRSSMRollout, *, sample: bool = True):
        super().__init__()
        if not rollout.stochastic:
            raise ValueError("the deterministic-GRU rollout has no prior distribution to expose")
        self.rollout, self.sample = rollout, sample

    def forward(
        self, state: Tensor, belief: Tensor, action: Tensor | None = None, noise: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if action is not None and action.shape[-1] == 0:
            action = None  # an action-free prior inside a loop that always passes an action
        mean, std = self.rollout.prior(belief, action)
        z = mean + _noise_like(std, noise, self.sample) * std
        return mean, std, z, self.rollout.cell(z, belief)


class TorchRLStylePosterior(nn.Module):
    """:class:`~torchrl_riskworld.modules.rssm.ObjectRSSMPosterior` with TorchRL's ``RSSMPosterior``
    signature.

    ``forward(belief, obs_embedding)`` returns ``(posterior_mean, posterior_std, state)``, the
    state drawn as for :class:`TorchRLStylePrior`.

    Shapes:
        belief: [*, D_h]; obs_embedding: [*, D]. Returns 3 × [*, Z].
    """

    def __init__(self, posterior: ObjectRSSMPosterior, *, sample: bool = True):
        super().__init__()
        if not posterior.stochastic:
            raise ValueError("the deterministic-GRU posterior has no distribution to expose")
        self.posterior, self.sample = posterior, sample

    def forward(
        self, belief: Tensor, obs_embedding: Tensor, noise: Tensor | None = None
    ) -> tuple[Tensor, ...]:
        mean, std = self.posterior(belief, obs_embedding)
        return mean, std, mean + _noise_like(std, noise, self.sample) * std


def torchrl_prior_module(prior: nn.Module) -> TensorDictModule:
    """A prior with TorchRL's signature, under the keys of TorchRL's Dreamer world model.

    in ``state``, ``belief``, ``action``; out ``("next", "prior_mean")``, ``("next", "prior_std")``,
    ``"_"``, ``("next", "belief")``.
    """
    return TensorDictModule(
        prior,
        in_keys=["state", "belief", "action"],
        out_keys=[("next", "prior_mean"), ("next", "prior_std"), "_", ("next", "belief")],
    )


def torchrl_posterior_module(posterior: nn.Module) -> TensorDictModule:
    """A posterior with TorchRL's signature, under the keys of TorchRL's Dreamer world model.

    in ``("next", "belief")``, ``("next", "encoded_latents")``; out ``("next", "posterior_mean")``,
    ``("next", "posterior_std")``, ``("next", "state")``.
    """
    return TensorDictModule(
        posterior,
        in_keys=[("next", "belief"), ("next", "encoded_latents")],
        out_keys=[("next", "posterior_mean"), ("next", "posterior_std"), ("next", "state")],
    )


class TorchRLPartsRollout(nn.Module):
    """The object rollout of :class:`~torchrl_riskworld.modules.rssm.ObjectRSSMRollout`, on TorchRL's RSSM
    parts.

    h_0 = tanh(f_init(x̃)); z_0 ~ q(z_0 | h_0, x̃) (TorchRL's ``RSSMPosterior``); then for k = 1..H
    TorchRL's ``RSSMPrior`` steps (z_{k-1}, h_{k-1}, a_{k-1}) to (z_k, h_k): h_k = GRU(proj[z_{k-1},
    a_{k-1}], h_{k-1}), z_k ~ p(z | h_k). TorchRL's transition feeds z into the GRU before the
    prior (the object RSSM draws z from h first), so the two are different models with the same
    interface, not the same numbers. The k = 0 prior p(z_0 | h_0) is the prior's
    ``rnn_to_prior_projector`` (TorchRL's attribute) applied to h_0. Without an action-conditioned
    model (``action_dim = 0``) the prior is given a zero-width action. Sampling follows
    ``set_exploration_type``, then :attr:`sample`, then ``.training``, as ObjectRSSMRollout's.

    Same forward and outputs as ObjectRSSMRollout (belief, state and the k = 0 prior and
    posterior mean/std, padded candidates zero), so it can stand in for it in the model:
    ``model.rollout.module = TorchRLPartsRollout(...)``.

    Args:
        prior: ``torchrl.modules.RSSMPrior`` with ``rnn_hidden_dim`` = D_h (TorchRL's projector reads the
            belief with a layer of its ``hidden_dim`` inputs, so the two must be equal).
        posterior: ``torchrl.modules.RSSMPosterior`` reading [h, x̃].
        token_dim: D.
        hidden_dim: width of f_init.
        horizon: H.
        action_dim: A of the ego actions (0: none).

    Shapes:
        token: [*B, N, D]; mask: [*B, N] bool; action: [*B, H, A]. Returns belief [*B, N, H, D_h],
        state [*B, N, H, Z] and 4 × [*B, N, Z].
    """

    stochastic = True

    def __init__(
        self,
        *,
        prior: nn.Module,
        posterior: nn.Module,
        token_dim: int,
        hidden_dim: int,
        horizon: int,
        action_dim: int = 0,
    ):
        super().__init__()
        self.prior, self.posterior = prior, posterior
        self.belief_dim, self.state_dim = prior.rnn_hidden_dim, prior.state_dim
        self.token_dim, self.horizon, self.action_dim = token_dim, horizon, action_dim
        self.init = MLP(in_dim=token_dim, hidden_dim=hidden_dim, out_dim=self.belief_dim)
        self.sample: bool | None = None

    def _sampling(self) -> bool:
        return follows_exploration(self.training if self.sample is None else self.sample)

    def roll(self, token: Tensor, action: Tensor | None = None) -> tuple[Tensor, ...]:
        """Packed rows: token [R, D] (action [R, H, A]) -> belief [R, H, D_h], state [R, H, Z], 4 × [R, Z]."""
        R, sample = token.shape[0], self._sampling()
        h = torch.tanh(self.init(token))
        prior_mean, prior_std = self.prior.rnn_to_prior_projector(h)
        post_mean, post_std, _ = self.posterior(h, token, noise=torch.zeros_like(prior_std))
        z = post_mean + (torch.randn_like(post_std) if sample else 0.0) * post_std
        if action is None:
            action = token.new_zeros(R, self.horizon, 0)
        beliefs, states = [], []
        for a in action.unbind(1):
            mean, std, _, h = self.prior(z, h, a, noise=torch.zeros_like(z))
            z = mean + (torch.randn_like(std) if sample else 0.0) * std
            beliefs.append(h)
            states.append(z)
        return torch.stack(beliefs, 1), torch.stack(states, 1), prior_mean, prior_std, post_mean, post_std

    def forward(self, token: Tensor, mask: Tensor, action: Tensor | None = None) -> tuple[Tensor, ...]:
        *B, N, D = token.shape
        if D != self.token_dim or mask.shape != (*B, N):
            raise ValueError(
                f"token {tuple(token.shape)} / mask {tuple(mask.shape)}: expected [*B, N, {self.token_dim}]"
                " and [*B, N]"
            )
        if (action is None) != (self.action_dim == 0):
            raise ValueError(
                f"action_dim={self.action_dim} but action is {'None' if action is None else 'given'}"
            )
        packed_action = None
        if action is not None:
            packed_action = action.unsqueeze(-3).expand(*B, N, *action.shape[-2:])[mask]  # [R, H, A]
        rows = self.roll(token[mask], packed_action)
        outputs = []
        for packed in rows:
            full = packed.new_zeros(*B, N, *packed.shape[1:])
            full[mask] = packed
            outputs.append(full)
        return tuple(outputs)
