"""RiskWorldLoss's KL terms of the filtered path (prior_training="filtered"); the paper's recipe unchanged."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch.distributions import Normal, kl_divergence

from torchrl_riskworld import RiskWorldConfig, RiskWorldLoss, keys, make_dummy_batch, make_riskworld

B, N, H, Z, D = 2, 3, 5, 4, 3


class _Written(TensorDictModuleBase):
    """A stand-in model that writes given prediction and rssm tensors (a hand-built pair of distributions)."""

    def __init__(self, values: dict):
        super().__init__()
        self.values = values
        self.in_keys, self.out_keys = [keys.OBJECT_MASK], list(values)

    def forward(self, tensordict):
        for key, value in self.values.items():
            tensordict.set(key, value)
        return tensordict


def _hand_built(generator):
    def gaussian(*shape):
        return torch.randn(*shape, generator=generator), torch.rand(*shape, generator=generator) + 0.2

    q0, p0 = gaussian(B, N, Z), gaussian(B, N, Z)
    q, p = gaussian(B, N, H, Z), gaussian(B, N, H, Z)
    over = gaussian(B, N, H, D - 1, Z)
    values = {
        keys.RISK_LOGIT: torch.zeros(B, N),
        keys.POSTERIOR_MEAN: q0[0],
        keys.POSTERIOR_STD: q0[1],
        keys.PRIOR_MEAN: p0[0],
        keys.PRIOR_STD: p0[1],
        keys.STEP_POSTERIOR_MEAN: q[0],
        keys.STEP_POSTERIOR_STD: q[1],
        keys.STEP_PRIOR_MEAN: p[0],
        keys.STEP_PRIOR_STD: p[1],
        keys.OVERSHOOT_PRIOR_MEAN: over[0],
        keys.OVERSHOOT_PRIOR_STD: over[1],
    }
    mask = torch.tensor([[True, True, False], [True, False, True]])
    future = torch.rand(B, N, H, generator=generator) > 0.3
    data = TensorDict({keys.OBJECT_MASK: mask, keys.FUTURE_MASK: future}, batch_size=[B])
    return values, data, (q, p, over), mask.unsqueeze(-1) & future


def _loss(values):
    terms = dict(lambda_obj=0.0, lambda_curve=0.0, lambda_xy=0.0, lambda_dist=0.0, lambda_min=0.0)
    return RiskWorldLoss(_Written(values), beta_kl=0.5, filtered=True, overshooting=D, **terms)


def test_step_kl_is_kl_of_the_posterior_from_the_prior(generator):
    values, data, (q, p, _), observed = _hand_built(generator)
    out = _loss(values).train()(data)
    expected = kl_divergence(Normal(*q), Normal(*p)).sum(-1)[observed].mean()  # KL[q_k ‖ p_k]
    reverse = kl_divergence(Normal(*p), Normal(*q)).sum(-1)[observed].mean()
    torch.testing.assert_close(out["kl_filter"], expected)
    torch.testing.assert_close(out["loss_kl_filter"], 0.5 * expected)
    assert not torch.isclose(out["kl_filter"], reverse)


def test_overshooting_kl_by_hand(generator):
    values, data, (q, _, over), observed = _hand_built(generator)
    out = _loss(values).train()(data)
    kls = []
    for d in range(2, D + 1):
        for k in range(d, H + 1):  # starts h_{k-d} exist from k = d
            q_k = Normal(q[0][:, :, k - 1], q[1][:, :, k - 1])
            p_kd = Normal(over[0][:, :, k - 1, d - 2], over[1][:, :, k - 1, d - 2])
            kls.append(kl_divergence(q_k, p_kd).sum(-1)[observed[:, :, k - 1]])
    torch.testing.assert_close(out["kl_overshoot"], torch.cat(kls).mean())


def test_overshooting_holds_the_posterior_fixed(generator):
    values, data, *_ = _hand_built(generator)
    for key in (keys.STEP_POSTERIOR_MEAN, keys.OVERSHOOT_PRIOR_MEAN):
        values[key] = values[key].clone().requires_grad_(True)
    _loss(values).train()(data)["loss_kl_overshoot"].backward()
    assert values[keys.STEP_POSTERIOR_MEAN].grad is None  # sg(q_k)
    assert values[keys.OVERSHOOT_PRIOR_MEAN].grad.abs().sum() > 0


def test_eval_mode_has_no_filtered_terms(generator):
    values, data, *_ = _hand_built(generator)
    loss = _loss(values).eval()
    out = loss(data)
    assert sorted(out.keys()) == sorted(loss.out_keys)
    assert out["loss_kl_filter"] == 0 and out["loss_kl_overshoot"] == 0


def test_from_config_switches_the_terms_on():
    cfg = RiskWorldConfig.tiny(prior_training="filtered", overshooting=2)
    loss = RiskWorldLoss.from_config(make_riskworld(cfg), cfg)
    assert (loss.filtered, loss.overshooting) == (True, 2)
    assert {"loss_kl_filter", "loss_kl_overshoot"} <= set(loss.out_keys)
    assert keys.FUTURE_MASK in loss.in_keys
    out = loss(make_dummy_batch(cfg, 4, generator=torch.Generator().manual_seed(0)))
    assert sorted(out.keys()) == sorted(loss.out_keys) and out["kl_filter"] > 0 and out["kl_overshoot"] > 0
    with pytest.raises(ValueError, match="overshooting"):
        RiskWorldLoss(make_riskworld(cfg), overshooting=2)  # not filtered


def test_z0_loss_is_the_papers_loss(cfg):
    """The default recipe builds no filter term and gives the loss of the constructor's paper defaults, term
    for term, bit for bit, on the same seed."""
    assert RiskWorldConfig().prior_training == "z0" and cfg.prior_training == "z0"

    def run(build_loss):
        torch.manual_seed(0)
        model = make_riskworld(cfg)
        batch = make_dummy_batch(cfg, 4, generator=torch.Generator().manual_seed(0))
        torch.manual_seed(1)
        return build_loss(model)(batch)

    from_config = run(lambda model: RiskWorldLoss.from_config(model, cfg))
    paper = run(
        lambda model: RiskWorldLoss(
            model,
            lambda_obj=1.0,
            lambda_curve=0.2,
            lambda_xy=0.05,
            lambda_dist=0.05,
            lambda_min=0.02,
            beta_kl=1e-3,
        )
    )
    assert sorted(from_config.keys()) == sorted(paper.keys())
    assert not any("filter" in name or "overshoot" in name for name in from_config.keys())
    for name, value in paper.items():
        assert torch.equal(from_config[name], value), name
