"""The object RSSM: prior p(z | h), posterior q(z_0 | h_init, x̃) and the H-step object rollout.

Objects are folded into the batch and only valid candidates are rolled out (packed, rolled,
scattered back), so parameters are shared across objects and padding costs nothing.
Naming follows TorchRL's RSSM: ``belief`` is the deterministic h, ``state`` the stochastic z.

Two paths compute the same rollout. ``initial`` + ``step`` is the straightforward reference
(module calls, one step at a time, for imagination). ``roll`` is the fast path the model uses:
the prior's std is not computed when nothing is sampled, the GRU update runs in place on its
gate tensors (nn.GRUCell's arithmetic), without autograd every h_k is written straight into
the output, and there is no per-step TensorDict or module dispatch. Tests hold the two paths
equal (outputs and gradients) to float tolerance; ``benchmarks/bench_rollout.py`` measures
them (figures in benchmarks/RESULTS.md).

A third path exists for training only: :meth:`ObjectRSSMRollout.filter`, a posterior at every step that
reads the logged future (``prior_training="filtered"``, Dreamer / PlaNet style), and
:meth:`ObjectRSSMRollout.overshoot`, the prior rolled open-loop from its beliefs. It uses the reference
arithmetic (module calls, one step at a time) and has no fast variant; inference never takes it.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_riskworld.modules.fused_gru import (
    _gru_step,
    _gru_update,  # noqa: F401 (re-exported: it was defined here)
    _gru_weights,
)
from torchrl_riskworld.modules.mlp import MLP
from torchrl_riskworld.modules.packing import scatter_rows, valid_index
from torchrl_riskworld.modules.quantization import plain_float


def _gaussian(raw: Tensor, min_std: float) -> tuple[Tensor, Tensor]:
    mean, std_raw = raw.chunk(2, dim=-1)
    return mean, F.softplus(std_raw) + min_std


def follows_exploration(default: bool) -> bool:
    """Whether to sample: True inside ``set_exploration_type(RANDOM)``, False inside any other
    exploration type (DETERMINISTIC, MEAN, ...), ``default`` outside any block.

    Examples:
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     follows_exploration(False)
        True
        >>> follows_exploration(False)
        False
    """
    mode = exploration_type()
    return default if mode is None else mode == ExplorationType.RANDOM


def matched_hidden_dims(*, in_dims: tuple[int, ...], hidden_dim: int, state_dim: int) -> tuple[int, ...]:
    """Hidden widths of deterministic prior/posterior MLPs, together parameter-matched to the stochastic ones.

    A stochastic network ``in_dim -> hidden_dim -> 2 Z`` (mean and std) has
    ``hidden_dim (in_dim + 3 + 2 Z) + 2 Z`` parameters (two linear layers and a LayerNorm); the
    deterministic one outputs Z only, so with hidden width w it has ``w (in_dim + 3 + Z) + Z``.
    Each network's w is its real-valued match rounded down or up, the choice (over all networks)
    whose total is nearest to the stochastic networks' total, ties going to the smaller per-network
    deviations. The freed capacity thus stays in the same networks, in the layer both variants
    have: the "deterministic GRU" ablation differs from the model by the missing z noise and KL
    term, not by its size (off by less than one unit of width in all).

    Args:
        in_dims: the input width of each network (prior: D_h + A; posterior: D_h + D).
        hidden_dim: the stochastic networks' hidden width.
        state_dim: Z.

    Examples:
        >>> matched_hidden_dims(in_dims=(256, 512), hidden_dim=256, state_dim=64)
        (306, 285)
    """
    Z = state_dim
    target = [hidden_dim * (n + 3 + 2 * Z) + 2 * Z for n in in_dims]
    exact = [(t - Z) / (n + 3 + Z) for t, n in zip(target, in_dims, strict=True)]
    choices = itertools.product(*[sorted({max(1, math.floor(w)), max(1, math.ceil(w))}) for w in exact])

    def deviation(widths: tuple[int, ...]) -> tuple[int, int]:
        errors = [w * (n + 3 + Z) + Z - t for w, n, t in zip(widths, in_dims, target, strict=True)]
        return abs(sum(errors)), sum(map(abs, errors))

    return min(choices, key=deviation)


class ObjectRSSMPrior(nn.Module):
    """Diagonal-Gaussian prior p(z | h) from the deterministic state (and optionally the ego action).

    std = softplus(·) + ``min_std`` (a smooth floor). With ``stochastic=False`` the network
    predicts the mean only and the std is zero: the deterministic-GRU ablation (whose factory
    widens ``hidden_dim`` by :func:`matched_hidden_dims`, to keep the model's parameter count).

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
        self,
        *,
        belief_dim: int,
        state_dim: int,
        hidden_dim: int,
        min_std: float,
        stochastic: bool = True,
        action_dim: int = 0,
    ):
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
                raise ValueError(
                    f"this prior is action-conditioned (action_dim={self.action_dim}): pass the action"
                )
            assert action.shape == (*belief.shape[:-1], self.action_dim), (
                action.shape,
                belief.shape,
                self.action_dim,
            )
            belief = torch.cat((belief, action), dim=-1)
        elif action is not None:
            raise ValueError("this prior takes no action (action_dim=0)")
        raw = self.net(belief)
        if not self.stochastic:
            return raw, torch.zeros_like(raw)
        return _gaussian(raw, self.min_std)

    def input_layer(self) -> tuple[Tensor, Tensor]:
        """The first linear layer's (weight [hidden, D_h + A], bias [hidden]): its input is [h, a] (or h).

        For :meth:`ObjectRSSMRollout.roll`, which applies it without a module call and then
        :meth:`preactivation_tail`.
        """
        first = self.net.net[0]  # MLP: Linear, LayerNorm, SiLU, Linear
        return first.weight, first.bias

    def preactivation_tail(self, with_std: bool = True):
        """The prior after its first layer, as a function ``pre [*, hidden] -> (mean [*, Z], std or None)``.

        ``forward(x)`` equals ``tail(first_linear(x))``. The parameters are looked up once, here,
        and the function calls no module, so that a loop calling it H times pays no module
        dispatch. With ``with_std=False`` (or a deterministic prior) only the mean half of the
        last layer is computed and std is None.
        """
        _, norm, activation, last = self.net.net  # MLP: Linear, LayerNorm, SiLU, Linear
        assert isinstance(norm, nn.LayerNorm) and isinstance(activation, nn.SiLU), self.net
        shape, norm_weight, norm_bias, eps = norm.normalized_shape, norm.weight, norm.bias, norm.eps
        Z, min_std = self.state_dim, self.min_std
        mean_only = not (self.stochastic and with_std)
        # The mean's rows come first in the output layer.
        weight, bias = (last.weight[:Z], last.bias[:Z]) if mean_only else (last.weight, last.bias)

        def tail(pre: Tensor) -> tuple[Tensor, Tensor | None]:
            raw = F.linear(F.silu(F.layer_norm(pre, shape, norm_weight, norm_bias, eps)), weight, bias)
            return (raw, None) if mean_only else _gaussian(raw, min_std)

        return tail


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
        self,
        *,
        belief_dim: int,
        token_dim: int,
        state_dim: int,
        hidden_dim: int,
        min_std: float,
        stochastic: bool = True,
    ):
        super().__init__()
        self.belief_dim, self.token_dim, self.state_dim = belief_dim, token_dim, state_dim
        self.min_std, self.stochastic = min_std, stochastic
        out = 2 * state_dim if stochastic else state_dim
        self.net = MLP(in_dim=belief_dim + token_dim, hidden_dim=hidden_dim, out_dim=out)

    def forward(self, belief: Tensor, token: Tensor) -> tuple[Tensor, Tensor]:
        assert belief.shape[-1] == self.belief_dim, (belief.shape, self.belief_dim)
        assert token.shape[:-1] == belief.shape[:-1] and token.shape[-1] == self.token_dim, (
            token.shape,
            belief.shape,
            self.token_dim,
        )
        raw = self.net(torch.cat((belief, token), dim=-1))
        if not self.stochastic:
            return raw, torch.zeros_like(raw)
        return _gaussian(raw, self.min_std)


class ObjectRSSMStepPosterior(nn.Module):
    """Diagonal-Gaussian filtering posterior q(z_k | h_{k-1}, o_{t+k}) of the rollout's steps k = 1..H.

    Dreamer / PlaNet train their prior against a posterior that reads each step's observation; here the
    observation o_{t+k} is built from the logged future of the candidate
    (:func:`~torchrl_riskworld.modules.filtered_rollout.future_observation`), so this network exists
    only in training: inference and imagination run the prior. It reads the same h_{k-1} as the prior
    p(z_k | h_{k-1}), so that the KL between the two says how much the observation adds to what the
    prior already predicts.

    Args:
        belief_dim: width of h.
        observation_dim: O, width of o.
        state_dim: Z.
        hidden_dim: width of the MLP.
        min_std: std floor.

    Shapes:
        belief: [*, D_h]; observation: [*, O]. Returns (mean [*, Z], std [*, Z]).

    Examples:
        >>> import torch
        >>> posterior = ObjectRSSMStepPosterior(belief_dim=6, observation_dim=4, state_dim=2, hidden_dim=8,
        ...                                     min_std=0.1)
        >>> mean, std = posterior(torch.zeros(3, 6), torch.zeros(3, 4))
        >>> mean.shape, bool((std >= 0.1).all())
        (torch.Size([3, 2]), True)
    """

    def __init__(
        self, *, belief_dim: int, observation_dim: int, state_dim: int, hidden_dim: int, min_std: float
    ):
        super().__init__()
        self.belief_dim, self.observation_dim, self.state_dim = belief_dim, observation_dim, state_dim
        self.min_std = min_std
        self.net = MLP(in_dim=belief_dim + observation_dim, hidden_dim=hidden_dim, out_dim=2 * state_dim)

    def forward(self, belief: Tensor, observation: Tensor) -> tuple[Tensor, Tensor]:
        assert belief.shape[-1] == self.belief_dim, (belief.shape, self.belief_dim)
        assert observation.shape == (*belief.shape[:-1], self.observation_dim), (
            observation.shape,
            belief.shape,
            self.observation_dim,
        )
        return _gaussian(self.net(torch.cat((belief, observation), dim=-1)), self.min_std)


class FilteredRollout(NamedTuple):
    """What :meth:`ObjectRSSMRollout.filter` returns for R packed rows (k = 1..H at index k - 1)."""

    belief: Tensor  #: [R, H, D_h] h_1..h_H of the filtered path
    state: Tensor  #: [R, H, Z] z_1..z_H (from q_k where step k is observed, from p_k elsewhere)
    prior_mean: Tensor  #: [R, Z] p(z_0 | h_init)
    prior_std: Tensor  #: [R, Z]
    posterior_mean: Tensor  #: [R, Z] q(z_0 | h_init, x̃)
    posterior_std: Tensor  #: [R, Z]
    step_prior_mean: Tensor  #: [R, H, Z] p(z_k | h_{k-1}[, a_{k-1}])
    step_prior_std: Tensor  #: [R, H, Z]
    step_posterior_mean: Tensor  #: [R, H, Z] q(z_k | h_{k-1}, o_{t+k})
    step_posterior_std: Tensor  #: [R, H, Z]
    belief_before: Tensor  #: [R, H, D_h] h_0..h_{H-1}: the belief each step starts from


class ObjectRSSMRollout(nn.Module):
    """Roll every valid candidate's token H steps forward in latent space.

    h_init = tanh(f_init(x̃)); z_0 ~ q(z_0 | h_init, x̃); h_0 = GRU(z_0, h_init); then for
    k = 1..H: z_k ~ p(z_k | h_{k-1}), h_k = GRU(z_k, h_{k-1}). No observation enters after k = 0, except
    on the training-only filtered path (:meth:`filter`, :meth:`forward_filtered`) of a rollout built with a
    ``step_posterior``.

    Whether z is sampled (reparameterised) or the means are used (the posterior mean at k = 0,
    prior means afterwards: deterministic outputs) follows TorchRL's
    :func:`~torchrl.envs.utils.set_exploration_type`, as a probabilistic TorchRL module does:

    1. inside ``set_exploration_type(ExplorationType.RANDOM)``: sampled;
       ``DETERMINISTIC``, ``MEAN``, ``MODE`` or ``MEDIAN``: the means (all equal for a Gaussian);
    2. outside any such block, the rollout's own default (TorchRL's ``default_interaction_type``):
       the attribute :attr:`sample` when set (True samples, False never does), else the module's
       mode (training samples, eval uses the means: the paper's training and inference).

    So the block wins over ``sample``, as ``set_exploration_type`` wins over a TorchRL module's
    default. ``sample`` is kept as that default (it was the only switch before); TorchRL's
    ``LossModule`` forwards run under ``DETERMINISTIC`` unless the loss sets the type itself, which
    :class:`~torchrl_riskworld.RiskWorldLoss` does (RANDOM when the model is in training mode).

    With an action-conditioned prior (``prior.action_dim = A > 0``) the forward takes the ego
    actions of the H future steps, ``action[..., k-1, :]`` driving the transition into step k,
    shared by every object of a batch element.

    For step-by-step use (imagination): :meth:`initial` gives (h_0, z_0) of packed tokens and
    :meth:`step` advances (h, a) by one step; :meth:`roll` is their composition, computed by one
    loop without module calls (same numbers to float tolerance, same random draws in the same order).

    Device and precision follow the inputs and parameters: build under ``with torch.device(...)``
    or call ``.to(device)``; run under ``torch.autocast(device_type, dtype=torch.bfloat16)`` for
    bf16 matmuls. :meth:`compile_loop` compiles the rollout loop with ``torch.compile`` (e.g.
    ``mode="reduce-overhead"`` for CUDA-graph capture on a GPU); it is off by default.

    Padded candidates are not rolled out: their outputs are zero. With :attr:`dense` set
    (``RiskWorldModel.set_dense``, for ``torch.compile(fullgraph=True)``) every slot is rolled out
    instead and the padded rows are zeroed after: no boolean-mask indexing (whose shape depends on
    the data), the same valid outputs to float tolerance under the means; sampled, it draws noise
    for every slot, so its draws are not the packed path's.

    With a deterministic prior/posterior (``stochastic=False``, the "deterministic GRU" ablation)
    the forward returns ``(belief, state)`` only: there is no distribution to regularise. Built by
    ``make_riskworld``, that variant is parameter-matched to the model (:func:`matched_hidden_dims`).

    Args:
        prior: an :class:`ObjectRSSMPrior`.
        posterior: an :class:`ObjectRSSMPosterior`.
        token_dim: D, width of x̃.
        hidden_dim: width of f_init.
        horizon: H.
        step_posterior: an :class:`ObjectRSSMStepPosterior`, for training the prior on the filtered path
            (:meth:`filter`, :meth:`overshoot`); None (the paper's model): no filtering.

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
        self,
        *,
        prior: ObjectRSSMPrior,
        posterior: ObjectRSSMPosterior,
        token_dim: int,
        hidden_dim: int,
        horizon: int,
        step_posterior: ObjectRSSMStepPosterior | None = None,
    ):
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
        if step_posterior is not None:
            if not self.stochastic:
                raise ValueError("a filtering step posterior needs a stochastic prior")
            if (step_posterior.belief_dim, step_posterior.state_dim) != (self.belief_dim, self.state_dim):
                raise ValueError("the step posterior disagrees with the prior on belief_dim/state_dim")
        # A submodule only when given: the paper's model keeps its state dict.
        self.step_posterior = step_posterior
        self.sample: bool | None = None  # the default outside set_exploration_type (class docstring)
        self._compiled_loop = None  # set by compile_loop
        self.dense = False  # roll every slot (masked) instead of the valid ones: see the class docstring

    def _sampling(self) -> bool:
        return self.stochastic and follows_exploration(self.training if self.sample is None else self.sample)

    def _draw(self, mean: Tensor, std: Tensor) -> Tensor:
        if self._sampling():
            return mean + std * torch.randn_like(std)
        return mean

    def compile_loop(self, **compile_kwargs: object) -> ObjectRSSMRollout:
        """Compile :meth:`roll`'s H-step loop with ``torch.compile(**compile_kwargs)``; returns self.

        Optional: on a CPU it was measured no faster (benchmarks/RESULTS.md); on a GPU,
        ``mode="reduce-overhead"`` captures the loop in CUDA graphs. ``compile_loop(disable=True)``
        goes back to eager.
        """
        disable = compile_kwargs.get("disable", False)
        self._compiled_loop = None if disable else torch.compile(self._imagine, **compile_kwargs)
        return self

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
        """One imagined step: z_k ~ p(z_k | h_{k-1}[, a_{k-1}]), h_k = GRU(z_k, h_{k-1}); returns (h_k,
        z_k)."""
        mean, std = self.prior(belief, action)
        z = self._draw(mean, std)
        return self.cell(z, belief), z

    def _check_action(self, method: str, action: Tensor | None) -> None:
        """An action is passed exactly when the prior is action-conditioned."""
        if (action is None) != (self.action_dim == 0):
            given = "None" if action is None else "given"
            raise ValueError(f"{method}: action_dim={self.action_dim} but action is {given}")

    def roll(self, token: Tensor, action: Tensor | None = None) -> tuple[Tensor, ...]:
        """The rollout of packed rows: token [R, D] (action [R, H, A]) -> belief [R, H, D_h], state [R, H, Z],
        4 × [R, Z]

        Equal, to float tolerance, to :meth:`initial` followed by H calls of :meth:`step` (the
        reference), with the same random draws in the same order; computed by one loop without
        module calls.
        """
        R = token.shape[0]
        self._check_action("roll", action)
        if action is not None:
            expected = (R, self.horizon, self.action_dim)
            assert action.shape == expected, (action.shape, expected)
        h, _, *dists = self.initial(token)  # h_0
        loop = self._imagine if self._compiled_loop is None else self._compiled_loop
        if not plain_float(self.cell, self.prior):
            loop = self._imagine_by_steps  # quantised layers (modules.quantization): no weights to read
        belief, state = loop(h, action, self._sampling())
        return belief, state, *dists

    def _imagine(self, h: Tensor, action: Tensor | None, sample: bool) -> tuple[Tensor, Tensor]:
        """H steps of z_k ~ p(z_k | h_{k-1}[, a_{k-1}]), h_k = GRU(z_k, h_{k-1}) from h_0 [R, D_h]."""
        R, H, D_h, Z = h.shape[0], self.horizon, self.belief_dim, self.state_dim
        w_hh, b_hh, w_ih_ru, w_ih_n, b_ih_n = _gru_weights(self.cell)
        w_prior, b_prior = self.prior.input_layer()
        prior_tail = self.prior.preactivation_tail(with_std=sample)
        # As step() does: [h, a] through the first layer. Precomputing the action's share for all H
        # steps at once measured no faster and holds an [R, H, hidden] tensor.
        actions = (None,) * H if action is None else action.unbind(1)  # unbind: indexing slows backward
        # Without autograd every h_k goes straight into the output (no stack); not while torch.compile
        # traces: it refuses an out= view, and it fuses the stack itself.
        direct = not torch.is_grad_enabled() and not torch.compiler.is_compiling()
        belief, state = (h.new_empty(R, H, D_h), h.new_empty(R, H, Z)) if direct else (None, None)
        beliefs, states = [], []
        for k, a in enumerate(actions):
            # Two matmuls read h_{k-1}: one over their concatenated weights measured no faster on a
            # CPU (bench_rollout.py), and LayerNorm would then read a strided slice (one more copy).
            gates_h = F.linear(h, w_hh, b_hh)  # [R, 3 D_h]
            pre = F.linear(h if a is None else torch.cat((h, a), dim=-1), w_prior, b_prior)  # [R, hidden]
            mean, std = prior_tail(pre)
            z = mean + std * torch.randn_like(std) if sample else mean  # the draws of step(), in its order
            h = _gru_step(gates_h, z, w_ih_ru, w_ih_n, b_ih_n, h, out=belief[:, k] if direct else None)
            if direct:
                state[:, k] = z
            else:
                beliefs.append(h)
                states.append(z)
        if direct:
            return belief, state  # [R, H, D_h], [R, H, Z]
        return torch.stack(beliefs, dim=1), torch.stack(states, dim=1)

    def _imagine_by_steps(self, h: Tensor, action: Tensor | None, sample: bool) -> tuple[Tensor, Tensor]:
        """:meth:`_imagine` as H calls of :meth:`step` (module calls: what a quantised copy's layers need)."""
        actions = (None,) * self.horizon if action is None else action.unbind(1)
        beliefs, states = [], []
        for a in actions:
            h, z = self.step(h, a)  # draws as step() does: `sample` is self._sampling(), which it reads
            beliefs.append(h)
            states.append(z)
        return torch.stack(beliefs, dim=1), torch.stack(states, dim=1)

    def filter(
        self, token: Tensor, observation: Tensor, observed: Tensor, action: Tensor | None = None
    ) -> FilteredRollout:
        """The training rollout of packed rows that filters the logged future (Dreamer / PlaNet style).

        h_0, z_0 as :meth:`initial`; then for k = 1..H the prior p_k = p(z_k | h_{k-1}[, a_{k-1}]) and the
        posterior q_k = q(z_k | h_{k-1}, o_{t+k}) are computed from the same h_{k-1}, z_k is drawn from q_k
        where step k is observed and from p_k where it is not (past the clip's end), and
        h_k = GRU(z_k, h_{k-1}). Draws follow :meth:`_sampling` as everywhere (one draw per step). Module
        calls, one step at a time: the reference path's arithmetic; this training-only path has no fast
        variant.

        Args:
            token: [R, D] packed tokens.
            observation: [R, H, O] o_{t+1}..o_{t+H} (any finite value where not observed).
            observed: [R, H] bool, step k observed.
            action: [R, H, A] the ego actions (action-conditioned prior only).
        """
        if self.step_posterior is None:
            raise ValueError("this rollout has no step posterior: build it with step_posterior=... to filter")
        R, H = token.shape[0], self.horizon
        assert observation.shape == (R, H, self.step_posterior.observation_dim), (observation.shape, R, H)
        assert observed.shape == (R, H) and observed.dtype == torch.bool, (observed.shape, observed.dtype)
        self._check_action("filter", action)
        h, _, *dists = self.initial(token)
        actions = (None,) * H if action is None else action.unbind(1)
        steps: list[tuple[Tensor, ...]] = []
        for k, a in enumerate(actions):
            prior_mean, prior_std = self.prior(h, a)
            posterior_mean, posterior_std = self.step_posterior(h, observation[:, k])
            seen = observed[:, k, None]
            z = self._draw(
                torch.where(seen, posterior_mean, prior_mean), torch.where(seen, posterior_std, prior_std)
            )
            h_next = self.cell(z, h)
            steps.append((h_next, z, prior_mean, prior_std, posterior_mean, posterior_std, h))
            h = h_next
        belief, state, *step_dists, before = (
            torch.stack(column, dim=1) for column in zip(*steps, strict=True)
        )
        return FilteredRollout(belief, state, *dists, *step_dists, before)

    def overshoot(
        self, belief_before: Tensor, distance: int, action: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """PlaNet's latent overshooting: the prior rolled open-loop d = 2..D steps from every filtered belief.

        From each h_j (j = 0..H-1, ``belief_before`` of :meth:`filter`) the prior runs d steps without
        observations (z ~ p, h = GRU(z, h), the draws following :meth:`_sampling`); its d-th distribution
        predicts z_{j+d} from h_j. All H starts run at once (rows [R·H]), so D steps cost D batched
        transitions, not H·D sequential ones.

        Args:
            belief_before: [R, H, D_h] h_0..h_{H-1}.
            distance: D >= 2.
            action: [R, H, A] the ego actions (action-conditioned prior only); a_{j+d-1} drives the d-th
                transition from h_j (zero past the horizon, where nothing is predicted).

        Returns:
            (mean, std), each [R, H, D - 1, Z]: [:, k - 1, d - 2] is p(z_k | h_{k-d}); where k < d there is
            no start and the entry is the standard normal (mean 0, std 1), which the loss masks out.
        """
        R, H, D_h = belief_before.shape
        if not 2 <= distance <= H:
            raise ValueError(f"overshoot: distance must lie in 2..{H}, got {distance}")
        self._check_action("overshoot", action)
        h = belief_before.reshape(R * H, D_h)
        if action is not None:  # padded so that start j's m-th transition reads a_{j+m-1}
            action = torch.cat((action, action.new_zeros(R, distance, self.action_dim)), dim=1)
        means, stds = [], []
        for m in range(1, distance + 1):
            a = None if action is None else action[:, m - 1 : m - 1 + H].reshape(R * H, self.action_dim)
            mean, std = self.prior(h, a)
            if m >= 2:  # m = 1 is the filtered step's own prior p(z_{j+1} | h_j)
                mean, std = mean.view(R, H, -1), std.view(R, H, -1)
                # start j predicts step j + m, at index j + m - 1; the first m - 1 entries have no start
                means.append(torch.cat((torch.zeros_like(mean[:, : m - 1]), mean[:, : H - m + 1]), dim=1))
                stds.append(torch.cat((torch.ones_like(std[:, : m - 1]), std[:, : H - m + 1]), dim=1))
                mean, std = mean.reshape(R * H, -1), std.reshape(R * H, -1)
            if m < distance:
                h = self.cell(self._draw(mean, std), h)
        return torch.stack(means, dim=2), torch.stack(stds, dim=2)

    def forward(self, token: Tensor, mask: Tensor, action: Tensor | None = None) -> tuple[Tensor, ...]:
        *B, N, D = token.shape
        assert D == self.token_dim, (token.shape, self.token_dim)
        assert mask.shape == (*B, N), (mask.shape, (*B, N))
        index = None if self.dense else valid_index(mask)  # [R]
        packed_action = self._pack_action(action, index, B, N)
        if self.dense:
            return self._dense(token, mask, action)
        rows = self.roll(token.reshape(-1, D).index_select(0, index), packed_action)  # each [R, ...]
        if not self.stochastic:  # no distribution to regularise
            rows = rows[:2]
        return _unpack(rows, index, mask)

    def forward_filtered(
        self,
        token: Tensor,
        mask: Tensor,
        observation: Tensor,
        observed: Tensor,
        action: Tensor | None = None,
        overshooting: int = 0,
    ) -> tuple[Tensor, ...]:
        """:meth:`filter` (and, with ``overshooting`` = D >= 2, :meth:`overshoot`) of the valid candidates.

        The training forward of a model whose prior is trained on the filtered path; packed rows only
        (not on the dense path: ``torch.compile`` of this forward is not supported).

        Shapes:
            token: [*B, N, D]; mask: [*B, N] bool; observation: [*B, N, H, O]; observed: [*B, N, H] bool;
            action: [*B, H, A] (action-conditioned prior only). Returns belief [*B, N, H, D_h], state
            [*B, N, H, Z], the four k = 0 distributions [*B, N, Z], the four step distributions (prior
            mean, std, posterior mean, std) [*B, N, H, Z] and, with overshooting, the overshooting prior's
            mean and std [*B, N, H, D - 1, Z].
        """
        *B, N, D = token.shape
        assert D == self.token_dim, (token.shape, self.token_dim)
        assert mask.shape == (*B, N) and observed.shape == (*B, N, self.horizon), (mask.shape, observed.shape)
        if self.dense:
            raise ValueError("the filtered training forward runs on the packed path: call set_dense(False)")
        index = valid_index(mask)
        packed_action = self._pack_action(action, index, B, N)

        def pack(x: Tensor) -> Tensor:
            return x.reshape(-1, *x.shape[len(B) + 1 :]).index_select(0, index)

        filtered = self.filter(pack(token), pack(observation), pack(observed), packed_action)
        rows = tuple(filtered[:-1])  # belief_before is for overshoot only
        if overshooting:
            rows += self.overshoot(filtered.belief_before, overshooting, packed_action)
        return _unpack(rows, index, mask)

    def _pack_action(
        self, action: Tensor | None, index: Tensor | None, B: list[int], N: int
    ) -> Tensor | None:
        """The ego actions [*B, H, A] of each packed candidate's frame, [R, H, A] (None without an action, or
        on the dense path, where ``index`` is None); refuses an action the prior does not take."""
        if not self.action_dim:
            if action is not None:
                raise ValueError("the prior takes no action (action_dim=0)")
            return None
        if action is None:
            raise ValueError(
                f"the prior is action-conditioned (action_dim={self.action_dim}): pass the ego actions"
            )
        H, A = self.horizon, self.action_dim
        assert action.shape == (*B, H, A), (action.shape, (*B, H, A))
        if index is None:
            return None
        # each candidate's frame: flat position // N
        return action.reshape(-1, H, A).index_select(0, torch.div(index, N, rounding_mode="floor"))

    def _dense(self, token: Tensor, mask: Tensor, action: Tensor | None) -> tuple[Tensor, ...]:
        """:meth:`forward` over every slot, padded rows zeroed after: every shape follows from the inputs'
        shapes."""
        *B, N, D = token.shape
        R = math.prod(B) * N  # not -1 in the reshapes: with R = 0 it would be ambiguous
        valid = mask.reshape(R)  # [R]
        rows = token.masked_fill(~mask.unsqueeze(-1), 0.0).reshape(R, D)  # padding may hold anything
        if action is not None:
            H, A = self.horizon, self.action_dim
            action = action.unsqueeze(-3).expand(*B, N, H, A).reshape(R, H, A)
        outputs = self.roll(rows, action)
        if not self.stochastic:
            outputs = outputs[:2]
        return tuple(
            out.masked_fill(~valid.view(R, *(1,) * (out.dim() - 1)), 0.0).reshape(*B, N, *out.shape[1:])
            for out in outputs
        )


def _unpack(rows: tuple[Tensor, ...], index: Tensor, mask: Tensor) -> tuple[Tensor, ...]:
    """Packed rows [R, ...] of the valid candidates as [*B, N, ...] outputs, zero for padding."""
    shape = tuple(mask.shape)
    if rows[0].shape[0] == mask.numel():  # every candidate valid: the packed rows are the output
        return tuple(packed.reshape(*shape, *packed.shape[1:]) for packed in rows)
    # The belief keeps its packed rows: the heads decode those, without a gather (scatter_rows).
    belief = scatter_rows(rows[0], index, mask.numel(), (*shape, *rows[0].shape[1:]))
    others = (
        scatter_rows(packed, index, mask.numel()).reshape(*shape, *packed.shape[1:]) for packed in rows[1:]
    )
    return belief, *others
