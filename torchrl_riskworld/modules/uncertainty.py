"""Rollout uncertainty: S sampled futures per candidate, summarised as a mean and a spread.

:class:`SampledRollouts` keeps the deterministic path and adds S sampled rollouts of the same tokens
(z_0 from the posterior, z_k from the prior), folded into the batch, decoded by the same heads; per
candidate it writes the mean and std of the risk score, minimum distance and time-to-risk
(``keys.RISK_MEAN`` … ``keys.TTR_CROSSED``). Costs and when the spread is zero: ``docs/analysis_views.md``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import keys

#: The keys :class:`SampledRollouts` writes besides the model's own outputs.
STATISTIC_KEYS = (
    keys.RISK_MEAN,
    keys.RISK_STD,
    keys.MIN_DIST_MEAN,
    keys.MIN_DIST_STD,
    keys.TTR_MEAN,
    keys.TTR_STD,
    keys.TTR_CROSSED,
)


def rollout_statistics(risk_logit: Tensor, min_dist: Tensor, ttr: Tensor, mask: Tensor) -> dict:
    """Per-candidate mean and population std over S sampled rollouts.

    The time-to-risk is averaged over the samples whose curve crosses γ_ttr (a NaN ``ttr``
    means "never"); ``TTR_CROSSED`` is the fraction that does. Padded candidates get zeros
    (and NaN time-to-risk statistics), like the heads' padding.

    Args:
        risk_logit: logits r_t^i of every sample.
        min_dist: minimum decoded distance of every sample [m].
        ttr: time-to-risk of every sample [s], NaN where the curve never crosses.
        mask: ν, valid candidates.

    Shapes:
        risk_logit, min_dist, ttr: [S, *B, N]; mask: [*B, N] bool. Returns ``{key: [*B, N]}`` for
        the keys of :data:`STATISTIC_KEYS`.

    Examples:
        >>> import math, torch
        >>> logit = torch.tensor([[0.0, 0.0], [math.log(3.0), 0.0]])  # S = 2 samples, N = 2
        >>> ttr = torch.tensor([[1.0, float("nan")], [2.0, float("nan")]])
        >>> out = rollout_statistics(logit, torch.tensor([[4.0, 1.0], [6.0, 1.0]]), ttr, torch.tensor([True,
        ...     True]))
        >>> out[keys.RISK_MEAN].tolist(), [round(v,
        ...     6) for v in out[keys.RISK_STD].tolist()]  # σ = 0.5 and 0.75
        ([0.625, 0.5], [0.125, 0.0])
        >>> out[keys.MIN_DIST_MEAN].tolist(), out[keys.TTR_MEAN].tolist()[0], out[keys.TTR_CROSSED].tolist()
        ([5.0, 1.0], 1.5, [1.0, 0.0])
    """
    S, *rest = risk_logit.shape
    assert S >= 1 and tuple(rest) == tuple(mask.shape), (risk_logit.shape, mask.shape)
    assert min_dist.shape == risk_logit.shape and ttr.shape == risk_logit.shape, (
        risk_logit.shape,
        min_dist.shape,
        ttr.shape,
    )
    prob = torch.sigmoid(risk_logit)
    crossed = ~torch.isnan(ttr)  # [S, *B, N]
    count = crossed.sum(0)  # [*B, N]
    ttr_mean = torch.where(crossed, ttr, 0.0).sum(0) / count  # 0 / 0 = NaN where no sample crosses
    ttr_var = torch.where(crossed, (ttr - ttr_mean).square(), 0.0).sum(0) / count
    out = {
        keys.RISK_MEAN: prob.mean(0),
        keys.RISK_STD: prob.std(0, correction=0),  # population std: 0, not NaN, for S = 1
        keys.MIN_DIST_MEAN: min_dist.mean(0),
        keys.MIN_DIST_STD: min_dist.std(0, correction=0),
        keys.TTR_MEAN: ttr_mean,
        keys.TTR_STD: ttr_var.sqrt(),
        keys.TTR_CROSSED: count.to(prob.dtype) / S,
    }
    for key, value in out.items():
        out[key] = value.masked_fill(~mask, float("nan") if key in (keys.TTR_MEAN, keys.TTR_STD) else 0.0)
    return out


class SampledRollouts(TensorDictModuleBase):
    """A RiskWorld model plus S sampled rollouts: the deterministic outputs and their spread.

    Calling it runs ``model`` as usual (all of its ``("pred", ...)`` keys; they follow the
    surrounding ``set_exploration_type`` as any model call does: deterministic in eval mode outside
    one), then the model's rollout and heads on S copies of the tokens under
    ``set_exploration_type(RANDOM)``, and writes :data:`STATISTIC_KEYS` (module docstring). Draws use
    torch's global generator: seed it for reproducible samples.

    Args:
        model: a :class:`~torchrl_riskworld.modules.world_model.RiskWorldModel` (``make_riskworld(cfg)``).
        num_samples: S >= 1.
        samples_per_pass: samples folded into one forward (default: all S); lower it to bound memory
            (the rollout holds [S', *B, N, H, D_h] beliefs at once).

    Shapes:
        Reads the model's inputs (batch ``*B``, N candidates); writes the model's outputs and
        each key of :data:`STATISTIC_KEYS` as [*B, N].

    Examples:
        >>> import torch
        >>> from torchrl_riskworld import RiskWorldConfig, make_dummy_batch, make_riskworld
        >>> cfg = RiskWorldConfig.tiny()
        >>> sampled = SampledRollouts(make_riskworld(cfg).eval(), num_samples=4)
        >>> td = sampled(make_dummy_batch(cfg, [3], generator=torch.Generator().manual_seed(0)))
        >>> td["pred", "risk_mean"].shape, bool((td["pred", "risk_std"] >= 0).all())
        (torch.Size([3, 8]), True)
    """

    def __init__(self, model: TensorDictModuleBase, *, num_samples: int, samples_per_pass: int | None = None):
        super().__init__()
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}")
        if samples_per_pass is not None and samples_per_pass < 1:
            raise ValueError(f"samples_per_pass must be >= 1 (or None), got {samples_per_pass}")
        for part in ("rollout", "heads"):
            if not hasattr(model, part):
                raise TypeError(
                    f"model must expose .rollout and .heads (a RiskWorldModel), got {type(model).__name__}"
                )
        self.model = model
        self.num_samples = num_samples
        self.samples_per_pass = samples_per_pass or num_samples
        self.in_keys = list(model.in_keys)
        self.out_keys = [*model.out_keys, *STATISTIC_KEYS]

    def _sampled(self, inputs: TensorDictBase, count: int) -> tuple[Tensor, Tensor, Tensor]:
        # Fold the samples into the batch: [count, *B] copies of the tokens (expanded views, no copy).
        td = inputs.expand(count, *inputs.batch_size)
        td = self.model.heads(self.model.rollout(td))
        return td.get(keys.RISK_LOGIT), td.get(keys.MIN_DIST), td.get(keys.TTR)  # each [count, *B, N]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.model(tensordict)
        # what the rollout and the heads read, less the rollout's outputs (kinematic decoding: the states)
        heads_in = [key for key in self.model.heads.in_keys if key not in self.model.rollout.out_keys]
        inputs = tensordict.select(*dict.fromkeys([*self.model.rollout.in_keys, *heads_in]))
        parts: list[tuple[Tensor, Tensor, Tensor]] = []
        with set_exploration_type(
            ExplorationType.RANDOM
        ):  # (the multi-horizon decoder has nothing to sample)
            done = 0
            while done < self.num_samples:
                count = min(self.samples_per_pass, self.num_samples - done)
                parts.append(self._sampled(inputs, count))
                done += count
        risk_logit, min_dist, ttr = (
            torch.cat(values, dim=0) for values in zip(*parts, strict=True)
        )  # [S, *B, N]
        stats = rollout_statistics(risk_logit, min_dist, ttr, tensordict.get(keys.OBJECT_MASK))
        for key, value in stats.items():
            tensordict.set(key, value)
        return tensordict
