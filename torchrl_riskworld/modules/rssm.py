"""The object RSSM: prior p(z | h), posterior q(z_0 | h_init, x̃) and the H-step object rollout.

Objects are folded into the batch and only valid candidates are rolled out (packed, rolled,
scattered back), so parameters are shared across objects and padding costs nothing.
Naming follows TorchRL's RSSM: ``belief`` is the deterministic h, ``state`` the stochastic z.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_riskworld.modules.mlp import MLP


def _gaussian(raw: Tensor, min_std: float) -> tuple[Tensor, Tensor]:
    mean, std_raw = raw.chunk(2, dim=-1)
    return mean, F.softplus(std_raw) + min_std


class ObjectRSSMPrior(nn.Module):
    """Diagonal-Gaussian prior p(z | h) from the deterministic state (and optionally the ego action).

    std = softplus(·) + ``min_std`` (a smooth floor). With ``stochastic=False`` the network
    predicts the mean only and the std is zero: the deterministic-GRU ablation.

    The paper's prior reads h alone (``action_dim=0``, the default). With ``action_dim=A > 0``
    it reads [h, a], a being the ego action applied during the step, so that model-based agents
    can imagine every object's future under their own actions (p(z_k | h_{k-1}, a_{k-1})).

    Args:
        belief_dim: width of h.
        state_dim: Z, width of z.
        hidden_dim: width of the MLP.
        min_std: std floor.
        stochastic: predict a std (True) or a deterministic z (False).
        action_dim: A, width of the ego action (0: no action input).

    Shapes:
        belief: [*, D_h]; action: [*, A] (only when ``action_dim > 0``). Returns (mean [*, Z], std [*, Z]).

    Examples:
        >>> import torch
        >>> prior = ObjectRSSMPrior(belief_dim=6, state_dim=2, hidden_dim=8, min_std=0.1)
        >>> mean, std = prior(torch.zeros(4, 6))
        >>> mean.shape, bool((std >= 0.1).all())
        (torch.Size([4, 2]), True)
    """

    def __init__(
        self, *, belief_dim: int, state_dim: int, hidden_dim: int, min_std: float, stochastic: bool = True,
        action_dim: int = 0,
    ):  # fmt: skip
        super().__init__()
        if action_dim < 0:
            raise ValueError(f"action_dim must be >= 0, got {action_dim}")
        self.belief_dim, self.state_dim, self.action_dim = belief_dim, state_dim, action_dim
        self.min_std, self.stochastic = min_std, stochastic
        out = 2 * state_dim if stochastic else state_dim
        self.net = MLP(in_dim=belief_dim + action_dim, hidden_dim=hidden_dim, out_dim=out)

    def forward(self, belief: Tensor, action: Tensor | None = None) -> tuple[Tensor, Tensor]:
        assert belief.shape[-1] == self.belief_dim, (belief.shape, self.belief_dim)
        if self.action_dim:
            if action is None:
                raise ValueError(f"this prior is action-conditioned (action_dim={self.action_dim}): pass the action")
            assert action.shape == (*belief.shape[:-1], self.action_dim), (action.shape, belief.shape, self.action_dim)
            belief = torch.cat((belief, action), dim=-1)
        elif action is not None:
            raise ValueError("this prior takes no action (action_dim=0)")
        raw = self.net(belief)
        if not self.stochastic:
            return raw, torch.zeros_like(raw)
        return _gaussian(raw, self.min_std)


class ObjectRSSMPosterior(nn.Module):
    """Diagonal-Gaussian posterior q(z_0 | h_init, x̃) grounding z_0 in the object token.

    Args:
        belief_dim: width of h.
        token_dim: D, width of x̃.
        state_dim: Z.
        hidden_dim: width of the MLP.
        min_std: std floor.
        stochastic: as for :class:`ObjectRSSMPrior`.

    Shapes:
        belief: [*, D_h]; token: [*, D]. Returns (mean [*, Z], std [*, Z]).
    """

    def __init__(
        self, *, belief_dim: int, token_dim: int, state_dim: int, hidden_dim: int, min_std: float,
        stochastic: bool = True,
    ):  # fmt: skip
        super().__init__()
        self.belief_dim, self.token_dim, self.state_dim = belief_dim, token_dim, state_dim
        self.min_std, self.stochastic = min_std, stochastic
        out = 2 * state_dim if stochastic else state_dim
        self.net = MLP(in_dim=belief_dim + token_dim, hidden_dim=hidden_dim, out_dim=out)

    def forward(self, belief: Tensor, token: Tensor) -> tuple[Tensor, Tensor]:
        assert belief.shape[-1] == self.belief_dim, (belief.shape, self.belief_dim)
        assert token.shape[:-1] == belief.shape[:-1] and token.shape[-1] == self.token_dim, (
            token.shape, belief.shape, self.token_dim)  # fmt: skip
        raw = self.net(torch.cat((belief, token), dim=-1))
        if not self.stochastic:
            return raw, torch.zeros_like(raw)
        return _gaussian(raw, self.min_std)


class ObjectRSSMRollout(nn.Module):
    """Roll every valid candidate's token H steps forward in latent space.

    h_init = tanh(f_init(x̃)); z_0 ~ q(z_0 | h_init, x̃); h_0 = GRU(z_0, h_init); then for
    k = 1..H: z_k ~ p(z_k | h_{k-1}), h_k = GRU(z_k, h_{k-1}). No observation enters after k = 0.
    In training mode z is sampled (reparameterised); in eval mode the posterior mean is used at
    k = 0 and prior means afterwards, so eval outputs are deterministic. Setting the attribute
    :attr:`sample` to True samples in eval mode too (sampled futures for rollout uncertainty),
    False never samples; None (the default) follows the training mode.

    With an action-conditioned prior (``prior.action_dim = A > 0``) the forward takes the ego
    actions of the H future steps, ``action[..., k-1, :]`` driving the transition into step k,
    shared by every object of a batch element.

    For step-by-step use (imagination): :meth:`initial` gives (h_0, z_0) of packed tokens and
    :meth:`step` advances (h, a) by one step; :meth:`roll` is their composition.

    Padded candidates are not rolled out: their outputs are zero.

    With a deterministic prior/posterior (``stochastic=False``, the "deterministic GRU" ablation)
    the forward returns ``(belief, state)`` only: there is no distribution to regularise.

    Args:
        prior: an :class:`ObjectRSSMPrior`.
        posterior: an :class:`ObjectRSSMPosterior`.
        token_dim: D, width of x̃.
        hidden_dim: width of f_init.
        horizon: H.

    Shapes:
        token: [*B, N, D]; mask: [*B, N] bool; action: [*B, H, A] (action-conditioned prior only). Returns
        belief [*B, N, H, D_h], state [*B, N, H, Z] and, when stochastic, the k = 0 prior mean/std
        and posterior mean/std, each [*B, N, Z].

    Examples:
        >>> import torch
        >>> kw = dict(belief_dim=6, state_dim=2, hidden_dim=8, min_std=0.1)
        >>> rollout = ObjectRSSMRollout(
        ...     prior=ObjectRSSMPrior(**kw), posterior=ObjectRSSMPosterior(token_dim=5, **kw),
        ...     token_dim=5, hidden_dim=8, horizon=3)
        >>> belief, state, *dists = rollout.eval()(torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool))
        >>> belief.shape, state.shape, dists[0].shape
        (torch.Size([2, 4, 3, 6]), torch.Size([2, 4, 3, 2]), torch.Size([2, 4, 2]))
    """

    def __init__(
        self, *, prior: ObjectRSSMPrior, posterior: ObjectRSSMPosterior, token_dim: int, hidden_dim: int,
        horizon: int,
    ):  # fmt: skip
        super().__init__()
        if prior.stochastic != posterior.stochastic:
            raise ValueError("prior and posterior must both be stochastic or both deterministic")
        if (prior.belief_dim, prior.state_dim) != (posterior.belief_dim, posterior.state_dim):
            raise ValueError("prior and posterior disagree on belief_dim/state_dim")
        if posterior.token_dim != token_dim:
            raise ValueError(f"posterior.token_dim {posterior.token_dim} != token_dim {token_dim}")
        self.prior, self.posterior = prior, posterior
        self.token_dim, self.horizon = token_dim, horizon
        self.belief_dim, self.state_dim = prior.belief_dim, prior.state_dim
        self.stochastic = prior.stochastic
        self.action_dim = prior.action_dim
        self.init = MLP(in_dim=token_dim, hidden_dim=hidden_dim, out_dim=self.belief_dim)
        self.cell = nn.GRUCell(self.state_dim, self.belief_dim)
        self.sample: bool | None = None

    def _draw(self, mean: Tensor, std: Tensor) -> Tensor:
        sample = self.training if self.sample is None else self.sample
        if self.stochastic and sample:
            return mean + std * torch.randn_like(std)
        return mean

    def initial(self, token: Tensor) -> tuple[Tensor, ...]:
        """h_0 and z_0 of packed tokens [R, D], with the k = 0 prior and posterior: 6 × [R, ·].

        Returns (h_0 [R, D_h], z_0 [R, Z], prior_mean, prior_std, posterior_mean, posterior_std).
        The k = 0 prior is p(z_0 | h_init) (with a zero action when action-conditioned: no action
        precedes the observation).
        """
        h_init = torch.tanh(self.init(token))  # [R, D_h]
        no_action = h_init.new_zeros(*h_init.shape[:-1], self.action_dim) if self.action_dim else None
        prior_mean, prior_std = self.prior(h_init, no_action)
        posterior_mean, posterior_std = self.posterior(h_init, token)
        z = self._draw(posterior_mean, posterior_std)
        return self.cell(z, h_init), z, prior_mean, prior_std, posterior_mean, posterior_std

    def step(self, belief: Tensor, action: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One imagined step: z_k ~ p(z_k | h_{k-1}[, a_{k-1}]), h_k = GRU(z_k, h_{k-1}); returns (h_k, z_k)."""
        mean, std = self.prior(belief, action)
        z = self._draw(mean, std)
        return self.cell(z, belief), z

    def roll(self, token: Tensor, action: Tensor | None = None) -> tuple[Tensor, ...]:
        """The rollout on packed rows: token [R, D] (action [R, H, A]) -> belief [R, H, D_h], state [R, H, Z], 4 × [R, Z]."""
        h, _, *dists = self.initial(token)  # h_0
        actions = (None,) * self.horizon if action is None else action.unbind(1)
        beliefs, states = [], []
        for a in actions:
            h, z = self.step(h, a)
            beliefs.append(h)
            states.append(z)
        belief = torch.stack(beliefs, dim=1)  # [R, H, D_h]
        state = torch.stack(states, dim=1)  # [R, H, Z]
        return belief, state, *dists

    def forward(self, token: Tensor, mask: Tensor, action: Tensor | None = None) -> tuple[Tensor, ...]:
        *B, N, D = token.shape
        assert D == self.token_dim, (token.shape, self.token_dim)
        assert mask.shape == (*B, N), (mask.shape, (*B, N))
        packed_action = None
        if self.action_dim:
            if action is None:
                raise ValueError(f"the prior is action-conditioned (action_dim={self.action_dim}): pass the ego actions")
            H, A = self.horizon, self.action_dim
            assert action.shape == (*B, H, A), (action.shape, (*B, H, A))
            packed_action = action.unsqueeze(-3).expand(*B, N, H, A)[mask]  # [R, H, A]
        elif action is not None:
            raise ValueError("the prior takes no action (action_dim=0)")
        rows = self.roll(token[mask], packed_action)  # each [R, ...], R = number of valid candidates
        outputs = []
        for packed in rows:
            full = packed.new_zeros(*B, N, *packed.shape[1:])  # [*B, N, ...]
            full[mask] = packed
            outputs.append(full)
        return tuple(outputs) if self.stochastic else tuple(outputs[:2])
