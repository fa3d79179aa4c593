"""RiskWorldLoss: L = λ_obj L_obj + λ_xy L_xy + λ_dist L_dist + λ_min L_min + λ_curve L_curve + β L_kl.

With a prior trained on the filtered path (``prior_training="filtered"``) the KL has two more terms, each
weighted by the same β: a KL at every observed step and, with latent overshooting, the open-loop KLs.

Written like TorchRL's Dreamer losses: tensordict keys are declared in ``_AcceptedKeys`` and
renamed with ``set_keys``; the output holds ``loss_*`` entries, each already weighted, plus
unprefixed, detached diagnostics.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.common import LossModule

from torchrl_riskworld import keys

_EPS = 1e-6


def balanced_bce_with_logits(logits: Tensor, targets: Tensor, mask: Tensor) -> Tensor:
    """Class-balanced binary cross-entropy over the entries where ``mask`` is True.

    With soft targets y ∈ [0, 1], positive mass P = Σ y and negative mass Q = Σ (1 - y) over the
    masked entries::

        L = ½ · Σ y · (-log σ(l)) / P  +  ½ · Σ (1 - y) · (-log(1 - σ(l))) / Q

    so that positives and negatives weigh the same however rare the positives are. When one
    class is absent (P = 0 or Q = 0) the other class's mean takes the whole weight; when no
    entry is masked in, the loss is 0 (and still part of the graph).

    Shapes:
        logits, targets, mask: the same shape. Returns a scalar.

    Examples:
        >>> import torch
        >>> logits = torch.tensor([0.0, 0.0, 0.0, 0.0])
        >>> targets = torch.tensor([1.0, 0.0, 0.0, 0.0])
        >>> round(balanced_bce_with_logits(logits, targets, torch.ones(4, dtype=torch.bool)).item(), 4)
        0.6931
    """
    assert logits.shape == targets.shape == mask.shape, (logits.shape, targets.shape, mask.shape)
    weight = mask.to(logits.dtype)
    targets = targets.to(logits.dtype) * weight
    positive = targets
    negative = (1.0 - targets) * weight
    pos_mass, neg_mass = positive.sum(), negative.sum()
    pos_term = (positive * F.softplus(-logits)).sum() / pos_mass.clamp_min(_EPS)
    neg_term = (negative * F.softplus(logits)).sum() / neg_mass.clamp_min(_EPS)
    has_pos, has_neg = pos_mass > _EPS, neg_mass > _EPS
    both = has_pos & has_neg
    pos_weight = torch.where(both, 0.5, has_pos.to(logits.dtype))
    neg_weight = torch.where(both, 0.5, has_neg.to(logits.dtype))
    return pos_weight * pos_term + neg_weight * neg_term


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    # Mean over masked-in entries; 0 (still in the graph) when there are none. `where`, not a product:
    # masked-out entries may hold inf/NaN (e.g. the KL of padded candidates, whose std is 0).
    kept = torch.where(mask, values, torch.zeros_like(values))
    return kept.sum() / mask.sum().clamp_min(1).to(values.dtype)


def _keep(values: Tensor, mask: Tensor) -> Tensor:
    # Zero the masked-out entries of a target (broadcasting the mask over trailing dims): a NaN there
    # would otherwise turn into NaN gradients through the loss's backward, even when masked later.
    mask = mask.reshape(*mask.shape, *([1] * (values.ndim - mask.ndim)))
    return torch.where(mask, values, torch.zeros_like(values))


def gaussian_kl(mean_q: Tensor, std_q: Tensor, mean_p: Tensor, std_p: Tensor) -> Tensor:
    """KL[N(mean_q, std_q²) ‖ N(mean_p, std_p²)] summed over the last (diagonal) dimension.

    Shapes:
        every argument: [*, Z]. Returns [*].
    """
    var_ratio = (std_q / std_p).pow(2)
    mahalanobis = ((mean_q - mean_p) / std_p).pow(2)
    return 0.5 * (var_ratio + mahalanobis - 1.0 - torch.log(var_ratio)).sum(-1)


class RiskWorldLoss(LossModule):
    """The RiskWorld objective (paper Eq. "Joint objective").

    The loss runs ``model`` on a shallow copy of the input, under
    ``set_exploration_type(RANDOM)`` when the model is in training mode (z sampled, as the paper
    trains) and ``DETERMINISTIC`` in eval mode (:meth:`model_exploration_type`), and reads its outputs:

    - ``loss_obj``: class-balanced BCE (:func:`balanced_bce_with_logits`) of the risk logit r_t
      against y_t over valid candidates;
    - ``loss_curve``: class-balanced BCE of the step-wise risk logits against R*_{t+k} over valid
      candidates and valid future steps;
    - ``loss_xy``, ``loss_dist``: smooth-L1 of the decoded future position / distance [m] over the
      same entries; ``loss_min``: smooth-L1 of min_k d̂ against min_k d*, both over valid steps only,
      for candidates with at least one valid step;
    - ``loss_kl``: KL[q(z_0) ‖ p(z_0)], summed over z, mean over valid candidates.
    - ``loss_kl_filter`` (``filtered=True``): KL[q(z_k | h_{k-1}, o_{t+k}) ‖ p(z_k | h_{k-1})] of the
      filtered path (``keys.STEP_*``), summed over z, mean over valid candidates and observed steps k =
      1..H; times β.
    - ``loss_kl_overshoot`` (``overshooting`` = D >= 2): PlaNet's latent overshooting,
      KL[sg(q_k) ‖ p(z_k | h_{k-d})] (``keys.OVERSHOOT_*``), the posterior held fixed so that only the
      open-loop prior moves, mean over valid candidates, observed steps and distances d = 2..D with
      k >= d; times β.

    The filtered terms exist only where the filtered path ran: in training mode. In eval mode the model
    runs its prior alone (what inference does) and both are 0, so a validation loss holds the paper's
    terms only.

    Each ``loss_*`` is already multiplied by its weight. The four auxiliary future terms
    (curve, xy, dist, min) are also multiplied by an auxiliary scale in [0, 1] that the trainer
    advances: ``loss.set_aux_scale(RiskWorldLoss.warmup_scale(step, warmup_steps))`` gives the
    paper's linear warm-up. A term whose weight is 0 is exactly 0 and its keys are not read, so
    ablations that write no ``rssm`` distribution train with ``beta_kl=0``. Which terms run is fixed at
    construction (:meth:`term_on`), so the forward has no data-dependent branch and compiles as one
    graph (``torch.compile(loss, fullgraph=True)`` on a model in its dense path, ``model.set_dense()``).

    Diagnostics (detached, no ``loss_`` prefix): ``aux_scale``, ``num_objects`` (valid
    candidates in the batch) and, when their term is on, ``kl``, ``kl_filter``, ``kl_overshoot``
    (unweighted), ``xy_error`` (mean Euclidean error [m]) and ``positive_fraction`` (share of valid
    candidates with y = 1). A missing key raises ``KeyError`` naming it.

    Args:
        model: a TensorDict module writing the prediction keys (e.g. :func:`make_riskworld`).
        lambda_obj, lambda_curve, lambda_xy, lambda_dist, lambda_min, beta_kl: term weights
            (defaults: the paper's).
        smooth_l1_beta: the transition point of the smooth-L1 loss [m].
        filtered: add the KL of every filtered step (a model of ``prior_training="filtered"``).
        overshooting: D, add latent overshooting over distances 2..D (needs ``filtered``; 0: off).
        return_model_output: return ``(losses, model_td)`` as TorchRL's ``DreamerModelLoss`` does,
            ``model_td`` being the model's output tensordict (the input's keys and every prediction,
            detached: ``.data``), so that metrics need no second forward. False (the default): the
            losses alone, as before. The attribute of the same name switches it later.

    ``in_keys`` lists what the loss reads from its input (the model's ``in_keys``, the mask and the
    targets of the terms whose weight is > 0; ``set_keys`` updates it); ``out_keys`` the keys of the
    returned loss tensordict, as TorchRL's losses declare them.

    Examples:
        >>> import torch
        >>> from torchrl_riskworld import RiskWorldConfig, RiskWorldLoss, make_dummy_batch, make_riskworld
        >>> cfg = RiskWorldConfig.tiny()
        >>> loss = RiskWorldLoss.from_config(make_riskworld(cfg), cfg)
        >>> out = loss(make_dummy_batch(cfg, 4, generator=torch.Generator().manual_seed(0)))
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_curve', 'loss_dist', 'loss_kl', 'loss_min', 'loss_obj', 'loss_xy']
        >>> total = sum(v for k, v in out.items() if k.startswith("loss_"))
        >>> total.backward()
        >>> loss.return_model_output = True  # TorchRL's DreamerModelLoss convention
        >>> losses, model_td = loss(make_dummy_batch(cfg, 4))
        >>> model_td["pred", "risk_logit"].shape, sorted(losses.keys()) == sorted(loss.out_keys)
        (torch.Size([4, 8]), True)
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; rename them with ``set_keys(name=key)``.

        Attributes:
            object_mask: ν, valid candidates [*B, N] bool.
            risk_logit: r_t logit [*B, N].
            pred_xy, pred_dist, curve_logit: step-wise decodes [*B, N, H, 2], [*B, N, H], [*B, N, H].
            prior_mean, prior_std, posterior_mean, posterior_std: k = 0 distributions [*B, N, Z].
            step_prior_mean, step_prior_std, step_posterior_mean, step_posterior_std: the filtered path's
                step distributions [*B, N, H, Z] (``filtered`` only).
            overshoot_prior_mean, overshoot_prior_std: the open-loop priors [*B, N, H, D - 1, Z]
                (``overshooting`` only).
            target_risk, target_xy, target_dist, target_curve, future_mask: targets.
        """

        object_mask: NestedKey = keys.OBJECT_MASK
        risk_logit: NestedKey = keys.RISK_LOGIT
        pred_xy: NestedKey = keys.PRED_XY
        pred_dist: NestedKey = keys.PRED_DIST
        curve_logit: NestedKey = keys.CURVE_LOGIT
        prior_mean: NestedKey = keys.PRIOR_MEAN
        prior_std: NestedKey = keys.PRIOR_STD
        posterior_mean: NestedKey = keys.POSTERIOR_MEAN
        posterior_std: NestedKey = keys.POSTERIOR_STD
        step_prior_mean: NestedKey = keys.STEP_PRIOR_MEAN
        step_prior_std: NestedKey = keys.STEP_PRIOR_STD
        step_posterior_mean: NestedKey = keys.STEP_POSTERIOR_MEAN
        step_posterior_std: NestedKey = keys.STEP_POSTERIOR_STD
        overshoot_prior_mean: NestedKey = keys.OVERSHOOT_PRIOR_MEAN
        overshoot_prior_std: NestedKey = keys.OVERSHOOT_PRIOR_STD
        target_risk: NestedKey = keys.TARGET_RISK
        target_xy: NestedKey = keys.TARGET_XY
        target_dist: NestedKey = keys.TARGET_DIST
        target_curve: NestedKey = keys.TARGET_CURVE
        future_mask: NestedKey = keys.FUTURE_MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        model: TensorDictModuleBase,
        *,
        lambda_obj: float = 1.0,
        lambda_curve: float = 0.2,
        lambda_xy: float = 0.05,
        lambda_dist: float = 0.05,
        lambda_min: float = 0.02,
        beta_kl: float = 1e-3,
        smooth_l1_beta: float = 1.0,
        return_model_output: bool = False,
        filtered: bool = False,
        overshooting: int = 0,
    ):
        super().__init__()
        if overshooting and (overshooting < 2 or not filtered):
            raise ValueError(f"overshooting must be 0 or >= 2 with filtered=True, got {overshooting}")
        self.filtered, self.overshooting = filtered, overshooting
        self.model = model
        self.return_model_output = return_model_output
        weights = dict(
            lambda_obj=lambda_obj,
            lambda_curve=lambda_curve,
            lambda_xy=lambda_xy,
            lambda_dist=lambda_dist,
            lambda_min=lambda_min,
            beta_kl=beta_kl,
        )
        for name, value in weights.items():
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
            self.register_coeff_buffer(name, float(value))
        # Which terms run is decided here, in Python, once: a test on a weight buffer inside forward
        # would be a data-dependent branch, a graph break for torch.compile at every term.
        self._terms_on = frozenset(name for name, value in weights.items() if value > 0)
        self.register_coeff_buffer("aux_scale", 1.0)
        self.smooth_l1_beta = smooth_l1_beta
        self._set_in_keys()

    @classmethod
    def from_config(cls, model: TensorDictModuleBase, cfg) -> RiskWorldLoss:
        """The loss of a :class:`~torchrl_riskworld.RiskWorldConfig`, its ablation switches included.

        ``use_future_supervision=False`` zeroes the curve/xy/dist/min weights; a rollout other
        than ``"rssm"`` has no distribution, so ``beta_kl`` is 0.
        """
        future = 1.0 if cfg.use_future_supervision else 0.0
        return cls(
            model,
            lambda_obj=cfg.lambda_obj,
            lambda_curve=cfg.lambda_curve * future,
            lambda_xy=cfg.lambda_xy * future,
            lambda_dist=cfg.lambda_dist * future,
            lambda_min=cfg.lambda_min * future,
            beta_kl=cfg.beta_kl if cfg.rollout == "rssm" else 0.0,
            filtered=cfg.prior_training == "filtered",
            overshooting=cfg.overshooting,
        )

    def make_value_estimator(self, value_type=None, **hyperparams):
        """Refused: RiskWorldLoss trains a world model on logged windows and has no value function, so no
        value estimator (TD(λ), GAE) applies. A model-based agent built on it pairs its own actor/value
        losses (e.g. TorchRL's ``DreamerActorLoss`` / ``DreamerValueLoss``) with their estimators."""
        raise NotImplementedError(
            "RiskWorldLoss has no value estimator: it is a world-model loss (risk, future positions and "
            "distances, KL), with no value function to bootstrap; build the value estimator on your "
            "agent's actor/value loss instead"
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()  # no value estimator; set_keys may have renamed a target

    def term_on(self, weight: str) -> bool:
        """Whether the term of ``weight`` (e.g. ``"lambda_xy"``, ``"beta_kl"``) runs: its weight was > 0 at
        construction. A weight changed later rescales its term but does not switch it on or off."""
        return weight in self._terms_on

    @property
    def _filter_kl_on(self) -> bool:
        return self.filtered and self.term_on("beta_kl")

    @property
    def _needs_future(self) -> bool:
        aux = ("lambda_curve", "lambda_xy", "lambda_dist", "lambda_min")
        return self._filter_kl_on or any(self.term_on(name) for name in aux)

    def _set_in_keys(self) -> None:
        k = self.tensor_keys
        targets = [
            (("lambda_obj",), k.target_risk),
            (("lambda_curve",), k.target_curve),
            (("lambda_xy",), k.target_xy),
            (("lambda_dist", "lambda_min"), k.target_dist),
        ]
        read = [key for weights, key in targets if any(self.term_on(name) for name in weights)]
        if self._needs_future:
            read.append(k.future_mask)
        model_in = list(getattr(self.model, "in_keys", []))
        self._in_keys = list(dict.fromkeys([*model_in, k.object_mask, *read]))

    @property
    def in_keys(self) -> list[NestedKey]:
        """The keys :meth:`forward` reads from its input: the model's inputs and the targets of the terms in
        use."""
        return self._in_keys

    @property
    def out_keys(self) -> list[NestedKey]:
        """The keys of the loss tensordict: every ``loss_*`` term and the diagnostics the weights switch
        on."""
        names = [
            "loss_obj",
            "loss_curve",
            "loss_xy",
            "loss_dist",
            "loss_min",
            "loss_kl",
            "aux_scale",
            "num_objects",
        ]
        names += ["kl"] if self.term_on("beta_kl") else []
        names += ["loss_kl_filter", "kl_filter"] if self._filter_kl_on else []
        names += ["loss_kl_overshoot", "kl_overshoot"] if self._filter_kl_on and self.overshooting else []
        names += ["positive_fraction"] if self.term_on("lambda_obj") else []
        names += ["xy_error"] if self.term_on("lambda_xy") else []
        return names

    def set_aux_scale(self, scale: float) -> None:
        """Set the factor in [0, 1] applied to the auxiliary future terms (the warm-up)."""
        if not 0.0 <= scale <= 1.0:
            raise ValueError(f"aux scale must lie in [0, 1], got {scale}")
        self.aux_scale.fill_(scale)

    @staticmethod
    def warmup_scale(step: int, warmup_steps: int) -> float:
        """Linear warm-up: step / warmup_steps, capped at 1 (1 at once when warmup_steps is 0)."""
        return 1.0 if warmup_steps <= 0 else min(1.0, max(0.0, step / warmup_steps))

    def model_exploration_type(self) -> ExplorationType:
        """The exploration type the model runs under in :meth:`forward`: RANDOM in training mode, else
        DETERMINISTIC.

        The paper trains on sampled z (reparameterised) and validates on the means; the model's own
        train/eval mode says which. This is the one place the loss departs from TorchRL's rule: a
        ``LossModule`` forward otherwise runs under its ``deterministic_sampling_mode`` (DETERMINISTIC),
        which suits an actor whose samples the loss must not see, while this loss must train through
        sampled latents. ``deterministic_sampling_mode`` is therefore not read; to validate on samples,
        call the loss with the model in training mode under ``torch.no_grad()``.
        """
        return ExplorationType.RANDOM if self.model.training else ExplorationType.DETERMINISTIC

    def _filtered_kl(self, td: TensorDictBase, step_mask: Tensor, zero: Tensor) -> dict[str, Tensor]:
        """The filtered path's KL terms (weighted) and their diagnostics; 0 in eval mode (no such path)."""
        if not self.model.training:
            terms = ["filter", "overshoot"] if self.overshooting else ["filter"]
            return {
                name: value
                for t in terms
                for name, value in ((f"loss_kl_{t}", zero), (f"kl_{t}", zero.detach()))
            }
        k = self.tensor_keys
        step = gaussian_kl(
            td[k.step_posterior_mean], td[k.step_posterior_std], td[k.step_prior_mean], td[k.step_prior_std]
        )  # [*B, N, H]
        kls = {"filter": _masked_mean(step, step_mask)}
        if self.overshooting:
            mean_p, std_p = td[k.overshoot_prior_mean], td[k.overshoot_prior_std]  # [*B, N, H, D - 1, Z]
            H, D = mean_p.shape[-3], self.overshooting
            assert mean_p.shape[-2] == D - 1, (mean_p.shape, D)
            target_mean = td[k.step_posterior_mean].detach().unsqueeze(-2)  # sg(q_k), [*B, N, H, 1, Z]
            target_std = td[k.step_posterior_std].detach().unsqueeze(-2)
            open_loop = gaussian_kl(target_mean, target_std, mean_p, std_p)  # [*B, N, H, D - 1]
            steps = torch.arange(1, H + 1, device=step_mask.device).unsqueeze(-1)  # k
            distances = torch.arange(2, D + 1, device=step_mask.device)  # d
            has_start = steps >= distances  # [H, D - 1]
            kls["overshoot"] = _masked_mean(open_loop, step_mask.unsqueeze(-1) & has_start)
        out = {}
        for term, kl in kls.items():
            out[f"loss_kl_{term}"] = self.beta_kl * kl
            out[f"kl_{term}"] = kl.detach()
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDict | tuple[TensorDict, TensorDictBase]:
        with set_exploration_type(self.model_exploration_type()):
            td = self.model(tensordict.copy())
        k = self.tensor_keys
        mask = td[k.object_mask]
        risk_logit = td[k.risk_logit]
        out: dict[str, Tensor] = {}
        zero = risk_logit.sum() * 0.0  # a zero in the graph, for weights that are 0

        out["loss_obj"] = self.lambda_obj * (
            balanced_bce_with_logits(risk_logit, td[k.target_risk], mask)
            if self.term_on("lambda_obj")
            else zero
        )

        if self._needs_future:
            step_mask = td[k.future_mask] & mask.unsqueeze(-1)  # [*B, N, H]
        aux = self.aux_scale
        if self.term_on("lambda_curve"):
            curve = balanced_bce_with_logits(
                td[k.curve_logit], _keep(td[k.target_curve], step_mask), step_mask
            )
            out["loss_curve"] = self.lambda_curve * aux * curve
        else:
            out["loss_curve"] = zero
        pred_xy = td[k.pred_xy] if self.term_on("lambda_xy") else None
        if pred_xy is not None:
            target_xy = _keep(td[k.target_xy], step_mask)
            xy = F.smooth_l1_loss(pred_xy, target_xy, reduction="none", beta=self.smooth_l1_beta).mean(-1)
            out["loss_xy"] = self.lambda_xy * aux * _masked_mean(xy, step_mask)
        else:
            out["loss_xy"] = zero
        if self.term_on("lambda_dist") or self.term_on("lambda_min"):
            pred_dist, target_dist = td[k.pred_dist], _keep(td[k.target_dist], step_mask)
        if self.term_on("lambda_dist"):
            dist = F.smooth_l1_loss(pred_dist, target_dist, reduction="none", beta=self.smooth_l1_beta)
            out["loss_dist"] = self.lambda_dist * aux * _masked_mean(dist, step_mask)
        else:
            out["loss_dist"] = zero
        if self.term_on("lambda_min"):
            has_future = step_mask.any(-1)  # [*B, N]
            pred_min = pred_dist.masked_fill(~step_mask, torch.inf).amin(-1)
            target_min = target_dist.masked_fill(~step_mask, torch.inf).amin(-1)
            # Candidates without a valid step hold inf - inf: replace before the loss, then mask out.
            pred_min = torch.where(has_future, pred_min, torch.zeros_like(pred_min))
            target_min = torch.where(has_future, target_min, torch.zeros_like(target_min))
            min_term = F.smooth_l1_loss(pred_min, target_min, reduction="none", beta=self.smooth_l1_beta)
            out["loss_min"] = self.lambda_min * aux * _masked_mean(min_term, has_future)
        else:
            out["loss_min"] = zero

        if self.term_on("beta_kl"):
            kl = gaussian_kl(
                td[k.posterior_mean], td[k.posterior_std], td[k.prior_mean], td[k.prior_std]
            )  # [*B, N]
            kl = _masked_mean(kl, mask)
            out["loss_kl"] = self.beta_kl * kl
            out["kl"] = kl.detach()
        else:
            out["loss_kl"] = zero
        if self._filter_kl_on:
            out.update(self._filtered_kl(td, step_mask, zero))

        with torch.no_grad():
            out["aux_scale"] = aux.clone()
            out["num_objects"] = mask.sum().to(risk_logit.dtype)
            if self.term_on("lambda_obj"):
                out["positive_fraction"] = _masked_mean(td[k.target_risk].to(risk_logit.dtype), mask)
            if pred_xy is not None:
                error = torch.linalg.vector_norm(pred_xy - target_xy, dim=-1)
                out["xy_error"] = _masked_mean(error, step_mask)
        losses = TensorDict(out, batch_size=[])
        return (losses, td.data) if self.return_model_output else losses
