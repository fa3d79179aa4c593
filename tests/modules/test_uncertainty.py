import math

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.modules.uncertainty import STATISTIC_KEYS, SampledRollouts, rollout_statistics
from torchrl_riskworld.testing import randomize_residual


def _model(cfg):
    torch.manual_seed(0)
    # untrained, a kinematic residual is 0: the decode would not read z at all
    return randomize_residual(make_riskworld(cfg).eval(), std=0.3)


def _batch(cfg, batch=(3,)):
    return make_dummy_batch(cfg, list(batch), generator=torch.Generator().manual_seed(1))


def _force_std(module, value: float) -> None:
    """Make a prior/posterior output std = softplus(bias) + min_std with softplus(bias) = ``value``
    exactly."""
    last = module.net.net[-1]
    Z = module.state_dim
    with torch.no_grad():
        last.weight[Z:] = 0.0
        # softplus(-1e4) is exactly 0 in float32; else softplus⁻¹(value) = log(expm1(value))
        last.bias[Z:] = -1e4 if value == 0 else math.log(math.expm1(value))


@pytest.mark.parametrize("batch", [(3,), (2, 3)])
def test_one_sample_in_eval_has_the_deterministic_shapes_and_no_spread(cfg, batch):
    model = _model(cfg)
    td = _batch(cfg, batch)
    reference = model(td.clone())
    out = SampledRollouts(model, num_samples=1)(td.clone())
    for key in (
        keys.RISK_LOGIT,
        keys.PRED_XY,
        keys.MIN_DIST,
        keys.TTR,
    ):  # the deterministic path is untouched
        torch.testing.assert_close(out.get(key), reference.get(key), equal_nan=True)
    for key in STATISTIC_KEYS:
        assert out.get(key).shape == reference.get(keys.RISK_LOGIT).shape, key
    mask = out.get(keys.OBJECT_MASK)
    assert (out.get(keys.RISK_STD) == 0).all() and (out.get(keys.MIN_DIST_STD) == 0).all()
    crossed = out.get(keys.TTR_CROSSED)[mask]
    assert ((crossed == 0) | (crossed == 1)).all()
    assert model.rollout.module.sample is None  # the switch is restored


def test_more_samples_spread_only_when_the_distributions_have_a_std(cfg):
    # min_std = 0 so that the std can actually reach 0 (with min_std > 0 the floor itself is > 0).
    cfg = cfg.replace(min_std=0.0)
    td = _batch(cfg)
    mask = td.get(keys.OBJECT_MASK)

    def spread(prior_std=None, posterior_std=None):
        model = _model(cfg)
        rollout = model.rollout.module
        if prior_std is not None:
            _force_std(rollout.prior, prior_std)
        if posterior_std is not None:
            _force_std(rollout.posterior, posterior_std)
        torch.manual_seed(2)
        out = SampledRollouts(model, num_samples=6, samples_per_pass=4)(td.clone())
        return out.get(keys.RISK_STD)[mask], out.get(keys.MIN_DIST_STD)[mask]

    risk, dist = spread(prior_std=0.0, posterior_std=0.0)
    assert (risk == 0).all() and (dist == 0).all()
    risk, dist = spread()  # the trained-from-scratch prior and posterior: std > 0
    assert (risk > 0).all() and (dist > 0).all()
    # z_0 is sampled from the posterior too: a zero prior std alone leaves a spread.
    assert (spread(prior_std=0.0)[0] > 0).all()
    # ... and the spread goes to 0 with the std.
    large, small = spread(prior_std=0.3, posterior_std=0.3)[0], spread(prior_std=1e-4, posterior_std=1e-4)[0]
    assert small.mean() < 0.01 * large.mean()


@pytest.mark.parametrize("rollout", ["gru", "none"])
def test_deterministic_rollouts_have_no_spread(cfg, rollout):
    cfg = cfg.replace(rollout=rollout)
    td = _batch(cfg)
    out = SampledRollouts(_model(cfg), num_samples=3)(td)
    assert (out.get(keys.RISK_STD) == 0).all()
    torch.testing.assert_close(
        out.get(keys.RISK_MEAN), torch.sigmoid(out.get(keys.RISK_LOGIT)) * td.get(keys.OBJECT_MASK)
    )


def test_padding_gets_zeros_and_nan_times(cfg):
    td = _batch(cfg)
    out = SampledRollouts(_model(cfg), num_samples=3)(td)
    padded = ~td.get(keys.OBJECT_MASK)
    assert padded.any()
    for key in (keys.RISK_MEAN, keys.RISK_STD, keys.MIN_DIST_MEAN, keys.TTR_CROSSED):
        assert (out.get(key)[padded] == 0).all(), key
    assert torch.isnan(out.get(keys.TTR_MEAN)[padded]).all()


def test_mean_is_the_mean_of_the_samples(cfg):
    # Folding the samples into the batch gives the same numbers as S separate sampled forwards.
    model = _model(cfg)
    td = _batch(cfg)
    torch.manual_seed(3)
    out = SampledRollouts(model, num_samples=2, samples_per_pass=1)(td.clone())
    # Its deterministic pass draws no random number, so the same seed replays its two sampled passes.
    model.rollout.module.sample = True
    torch.manual_seed(3)
    first = torch.sigmoid(model(td.clone()).get(keys.RISK_LOGIT))
    second = torch.sigmoid(model(td.clone()).get(keys.RISK_LOGIT))
    model.rollout.module.sample = None
    mask = td.get(keys.OBJECT_MASK)
    torch.testing.assert_close(out.get(keys.RISK_MEAN)[mask], ((first + second) / 2)[mask])


def test_samples_are_drawn_under_any_surrounding_exploration_type(cfg):
    # The S futures are sampled even inside DETERMINISTIC (e.g. a LossModule's forward); the model's own
    # outputs follow the block: the means.
    model = _model(cfg)
    td = _batch(cfg)
    mask = td.get(keys.OBJECT_MASK)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = SampledRollouts(model.train(), num_samples=4)(td.clone())
    assert (out.get(keys.RISK_STD)[mask] > 0).all()
    reference = model.eval()(td.clone())
    torch.testing.assert_close(out.get(keys.RISK_LOGIT), reference.get(keys.RISK_LOGIT))


def test_rollout_statistics_time_to_risk_over_crossing_samples():
    nan = float("nan")
    ttr = torch.tensor([[[1.0, nan, nan]], [[3.0, 2.0, nan]], [[nan, 4.0, nan]]])  # [S=3, B=1, N=3]
    zeros = torch.zeros_like(ttr)
    out = rollout_statistics(zeros, zeros, ttr, torch.tensor([[True, True, True]]))
    torch.testing.assert_close(out[keys.TTR_MEAN][0, :2], torch.tensor([2.0, 3.0]))
    torch.testing.assert_close(out[keys.TTR_STD][0, :2], torch.tensor([1.0, 1.0]))
    assert math.isnan(out[keys.TTR_MEAN][0, 2]) and math.isnan(out[keys.TTR_STD][0, 2])
    torch.testing.assert_close(out[keys.TTR_CROSSED][0], torch.tensor([2 / 3, 2 / 3, 0.0]))
    torch.testing.assert_close(out[keys.RISK_MEAN][0], torch.full((3,), 0.5))


def test_bad_arguments():
    model = make_riskworld(RiskWorldConfig.tiny())
    with pytest.raises(ValueError, match="num_samples"):
        SampledRollouts(model, num_samples=0)
    with pytest.raises(ValueError, match="samples_per_pass"):
        SampledRollouts(model, num_samples=2, samples_per_pass=0)
    with pytest.raises(TypeError, match="RiskWorldModel"):
        SampledRollouts(torch.nn.Linear(2, 2), num_samples=2)
