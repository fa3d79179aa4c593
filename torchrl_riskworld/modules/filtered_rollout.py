"""The rollout stage of a model whose prior is trained on the filtered path (``prior_training="filtered"``).

The paper trains the object RSSM with a posterior at k = 0 only: from k = 1 the rollout runs its prior, in
training as at inference, and the prior learns only through the decoders' losses. Dreamer and PlaNet train
an RSSM's prior differently: a posterior reads the observation of every step, the decoders read that
filtered path, and a KL at every step pulls the prior towards what the observations said. Here the
observation of step k is the candidate's logged future relative position at t + k
(:func:`future_observation`), so the filter exists only in training:

- in training mode, with ``("target", "xy")`` and ``("target", "future_mask")`` in the tensordict, the
  stage runs :meth:`~torchrl_riskworld.modules.rssm.ObjectRSSMRollout.forward_filtered` and writes the
  step-wise prior and posterior (and, with latent overshooting, the open-loop priors) for the loss;
- in eval mode, or without the targets, it is the plain rollout (the prior from k = 1, the paper's
  inference): nothing of the future is read, and the outputs are the ones a ``"z0"`` model of the same
  weights would give.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.modules.heads import kinematic_prior
from torchrl_riskworld.modules.rssm import ObjectRSSMRollout

#: O, the width of a step's observation (:func:`future_observation`).
OBSERVATION_DIM = 4


def future_observation(
    target_xy: Tensor,
    observed: Tensor,
    state: Tensor,
    ego_state: Tensor,
    *,
    position_scale: float,
    residual_scale: float,
    dt: float,
    ego_action: Tensor | None = None,
) -> Tensor:
    """The filter's observation o_{t+k} of every candidate and step: where the object is at t + k.

    Two views of the logged relative position p*_{t+k}, both of order 1: p*_{t+k} / s_p, and the mean
    velocity correction that puts the constant-velocity track of the current state (:func:`kinematic_prior`)
    on it, (p*_{t+k} - prior_k) / (s · τ_k) with τ_k = k·Δt. The second is what a kinematic step head
    decodes (docs/world_model.md), so the filter hands the path the deviation from constant velocity in the
    units the decoder uses. Entries of unobserved steps are 0 (their targets and the padded states may hold
    anything, NaN included).

    Args:
        target_xy: p*, ``("target", "xy")`` [m].
        observed: steps to read: ``("target", "future_mask")`` and the candidate mask.
        state, ego_state, ego_action: the model's inputs ``("objects", "state")``, ``("ego", "state")`` and,
            for an action-conditioned model, ``("ego", "future_action")``.
        position_scale: s_p [m]; residual_scale: s [m/s]; dt: Δt [s].

    Shapes:
        target_xy: [*B, N, H, 2]; observed: [*B, N, H] bool; state: [*B, N, F_obj]; ego_state: [*B, F_ego];
        ego_action: [*B, H, A]. Returns [*B, N, H, 4].

    Examples:
        >>> import torch
        >>> state = torch.zeros(1, 1, len(keys.OBJECT_STATE_FIELDS))
        >>> state[..., :4] = torch.tensor([20.0, 0.0, -10.0, 0.0])  # 20 m ahead, closing at 10 m/s
        >>> target = torch.tensor([[[[19.5, 0.0], [19.5, 0.0]]]])  # it stops after 0.05 s
        >>> o = future_observation(target, torch.ones(1, 1, 2, dtype=torch.bool), state,
        ...                        torch.tensor([[0.0, 0.0, 0.0]]), position_scale=50.0, residual_scale=5.0,
        ...                        dt=0.05)
        >>> [round(v, 3) for v in o[0, 0, 1].tolist()]  # at 0.1 s: 0.5 m behind the track, 5 m/s = 1 unit
        [0.39, 0.0, 1.0, 0.0]
    """
    H = target_xy.shape[-2]
    assert target_xy.shape == (*observed.shape, 2), (target_xy.shape, observed.shape)
    seen = observed.unsqueeze(-1)
    xy = torch.where(seen, target_xy, torch.zeros_like(target_xy))
    track = kinematic_prior(state, ego_state, horizon=H, dt=dt, ego_action=ego_action)  # [*B, N, H, 2]
    elapsed = torch.arange(1, H + 1, dtype=xy.dtype, device=xy.device).unsqueeze(-1) * dt  # [H, 1]
    correction = (xy - track) / (residual_scale * elapsed)
    observation = torch.cat((xy / position_scale, correction), dim=-1)
    return torch.where(seen, observation, torch.zeros_like(observation))


class FilteredRolloutStage(TensorDictModuleBase):
    """The rollout stage of a ``prior_training="filtered"`` model: filtered in training, the prior in eval.

    Reads, as the plain stage does, ``("objects", "token")``, ``("objects", "mask")`` (and the ego's future
    actions when action-conditioned) and writes the ``("rssm", ...)`` keys; these are its ``in_keys`` and
    ``out_keys``, so the model declares no target among its inputs. In training mode, when the tensordict
    carries ``("target", "xy")`` and ``("target", "future_mask")``, it also reads them and
    ``("objects", "state")``, ``("ego", "state")`` (:func:`future_observation`), rolls the filtered path
    (:meth:`~torchrl_riskworld.modules.rssm.ObjectRSSMRollout.forward_filtered`), whose beliefs the heads
    then decode, and writes :attr:`filter_out_keys` (``keys.STEP_*``, and ``keys.OVERSHOOT_*`` with latent
    overshooting) for :class:`~torchrl_riskworld.RiskWorldLoss`.

    Args:
        rollout: an :class:`~torchrl_riskworld.modules.rssm.ObjectRSSMRollout` built with a step posterior
            of ``observation_dim`` :data:`OBSERVATION_DIM`.
        position_scale, residual_scale, dt: the observation's units (:func:`future_observation`).
        overshooting: D, the latent-overshooting distance (0: off, else 2..H).
    """

    def __init__(
        self,
        rollout: ObjectRSSMRollout,
        *,
        position_scale: float,
        residual_scale: float,
        dt: float,
        overshooting: int = 0,
    ):
        super().__init__()
        if rollout.step_posterior is None or rollout.step_posterior.observation_dim != OBSERVATION_DIM:
            raise ValueError(
                f"the rollout needs a step posterior reading {OBSERVATION_DIM} observation features"
            )
        if overshooting and not 2 <= overshooting <= rollout.horizon:
            raise ValueError(f"overshooting must be 0 or lie in 2..{rollout.horizon}, got {overshooting}")
        self.module = rollout
        self.position_scale, self.residual_scale, self.dt = position_scale, residual_scale, dt
        self.overshooting = overshooting
        action = [keys.EGO_FUTURE_ACTION] if rollout.action_dim else []
        self.in_keys = [keys.OBJECT_TOKEN, keys.OBJECT_MASK, *action]
        self.out_keys = [
            keys.BELIEF,
            keys.STATE,
            keys.PRIOR_MEAN,
            keys.PRIOR_STD,
            keys.POSTERIOR_MEAN,
            keys.POSTERIOR_STD,
        ]
        #: What the filtered path reads besides ``in_keys`` (training mode only).
        self.observation_keys = [keys.TARGET_XY, keys.FUTURE_MASK, keys.OBJECT_STATE, keys.EGO_STATE]
        #: What the filtered path writes besides ``out_keys`` (training mode only).
        self.filter_out_keys = [
            keys.STEP_PRIOR_MEAN,
            keys.STEP_PRIOR_STD,
            keys.STEP_POSTERIOR_MEAN,
            keys.STEP_POSTERIOR_STD,
        ]
        if overshooting:
            self.filter_out_keys += [keys.OVERSHOOT_PRIOR_MEAN, keys.OVERSHOOT_PRIOR_STD]

    def filters(self, tensordict: TensorDictBase) -> bool:
        """Whether :meth:`forward` runs the filtered path: training mode and the logged future present."""
        if not self.training:  # decided before any key is looked at: eval mode never reads a target
            return False
        present = tensordict.keys(include_nested=True)
        return all(key in present for key in self.observation_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        token, mask = tensordict.get(keys.OBJECT_TOKEN), tensordict.get(keys.OBJECT_MASK)
        action = tensordict.get(keys.EGO_FUTURE_ACTION) if self.module.action_dim else None
        if not self.filters(tensordict):
            outputs, out_keys = self.module(token, mask, action), self.out_keys
        else:
            observed = tensordict.get(keys.FUTURE_MASK) & mask.unsqueeze(-1)
            observation = future_observation(
                tensordict.get(keys.TARGET_XY),
                observed,
                tensordict.get(keys.OBJECT_STATE),
                tensordict.get(keys.EGO_STATE),
                position_scale=self.position_scale,
                residual_scale=self.residual_scale,
                dt=self.dt,
                ego_action=action,
            )
            outputs = self.module.forward_filtered(
                token, mask, observation, observed, action, self.overshooting
            )
            out_keys = [*self.out_keys, *self.filter_out_keys]
        for key, value in zip(out_keys, outputs, strict=True):
            tensordict.set(key, value)
        return tensordict
