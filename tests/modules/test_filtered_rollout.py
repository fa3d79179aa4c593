"""The filtered training path of the object RSSM (prior_training="filtered"): what it computes in training,
and that evaluation reads no target."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.modules.filtered_rollout import (
    OBSERVATION_DIM,
    FilteredRolloutStage,
    future_observation,
)
from torchrl_riskworld.modules.heads import kinematic_prior
from torchrl_riskworld.modules.rssm import (
    ObjectRSSMPosterior,
    ObjectRSSMPrior,
    ObjectRSSMRollout,
    ObjectRSSMStepPosterior,
)

PRED_KEYS = (keys.RISK_LOGIT, keys.PRED_XY, keys.PRED_DIST, keys.CURVE_LOGIT, keys.MIN_DIST, keys.TTR)


@pytest.fixture
def filtered_cfg() -> RiskWorldConfig:
    return RiskWorldConfig.tiny(prior_training="filtered", overshooting=3)


@pytest.fixture
def filtered_batch(filtered_cfg):
    td = make_dummy_batch(filtered_cfg, [3], num_objects=5, generator=torch.Generator().manual_seed(0))
    mask = td.get(keys.FUTURE_MASK).clone()
    mask[0, :, 5:] = False  # a clip that ends inside the horizon
    td.set(keys.FUTURE_MASK, mask)
    return td


def _rollout(horizon: int = 4, action_dim: int = 0) -> ObjectRSSMRollout:
    torch.manual_seed(0)
    kw = dict(belief_dim=6, state_dim=3, hidden_dim=8, min_std=0.1)
    return ObjectRSSMRollout(
        prior=ObjectRSSMPrior(action_dim=action_dim, **kw),
        posterior=ObjectRSSMPosterior(token_dim=5, **kw),
        token_dim=5,
        hidden_dim=8,
        horizon=horizon,
        step_posterior=ObjectRSSMStepPosterior(observation_dim=OBSERVATION_DIM, **kw),
    )


def _predictions(td):
    return {key: td.get(key).clone() for key in PRED_KEYS}


def _corrupted_targets(td):
    corrupted = td.clone()
    for key in keys.TARGET_KEYS:
        value = corrupted.get(key)
        corrupted.set(key, ~value if value.dtype == torch.bool else torch.randn_like(value.float()) * 30)
    return corrupted


def test_eval_outputs_read_no_target(filtered_cfg, filtered_batch):
    model = make_riskworld(filtered_cfg).eval()
    reference = _predictions(model(filtered_batch.clone()))
    changed = _predictions(model(_corrupted_targets(filtered_batch)))
    removed = model(filtered_batch.clone().exclude(keys.TARGET))
    for key, value in reference.items():
        torch.testing.assert_close(changed[key], value, rtol=0, atol=0, equal_nan=True)
        torch.testing.assert_close(removed.get(key), value, rtol=0, atol=0, equal_nan=True)
    assert keys.STEP_POSTERIOR_MEAN not in removed.keys(include_nested=True)
    # the model declares no target among its inputs, whatever its prior training
    assert all(key[0] != keys.TARGET for key in model.in_keys if isinstance(key, tuple))


def test_training_outputs_follow_the_logged_future(filtered_cfg, filtered_batch):
    """The counterpart: in training mode the decoders read the filtered path, which reads the targets."""
    model = make_riskworld(filtered_cfg).train()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        reference = model(filtered_batch.clone())
        changed = model(_corrupted_targets(filtered_batch))
    # (the kinematic step head starts as constant velocity: read the beliefs and the risk score)
    assert not torch.equal(reference.get(keys.BELIEF), changed.get(keys.BELIEF))
    assert not torch.equal(reference.get(keys.RISK_LOGIT), changed.get(keys.RISK_LOGIT))
    H, Z = filtered_cfg.horizon, filtered_cfg.state_dim
    assert reference.get(keys.STEP_POSTERIOR_MEAN).shape == (3, 5, H, Z)
    assert reference.get(keys.OVERSHOOT_PRIOR_STD).shape == (3, 5, H, filtered_cfg.overshooting - 1, Z)


def test_at_inference_a_filtered_model_is_the_papers_model(filtered_cfg, filtered_batch):
    """Its weights without the step posterior load into a "z0" model, which then gives the same outputs."""
    filtered = make_riskworld(filtered_cfg).eval()
    plain = make_riskworld(filtered_cfg.replace(prior_training="z0", overshooting=0)).eval()
    weights = {k: v for k, v in filtered.state_dict().items() if ".step_posterior." not in k}
    assert set(weights) == set(plain.state_dict())
    plain.load_state_dict(weights)
    expected, got = (
        _predictions(plain(filtered_batch.clone())),
        _predictions(filtered(filtered_batch.clone())),
    )
    for key, value in expected.items():
        torch.testing.assert_close(got[key], value, rtol=0, atol=0, equal_nan=True)


def test_z0_models_have_no_filter(cfg):
    model = make_riskworld(cfg)
    assert cfg.prior_training == "z0" and model.rollout.module.step_posterior is None
    assert not isinstance(model.rollout, FilteredRolloutStage)
    assert not any("step_posterior" in name for name in model.state_dict())


def test_z0_training_forward_reads_no_target(cfg, batch):
    """The paper's recipe: the training forward (sampled) is the same whatever the targets hold."""
    model, corrupted = make_riskworld(cfg).train(), _corrupted_targets(batch)
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(3)
        reference = _predictions(model(batch.clone()))
        torch.manual_seed(3)
        changed = _predictions(model(corrupted))
    for key, value in reference.items():
        torch.testing.assert_close(changed[key], value, rtol=0, atol=0, equal_nan=True)


def test_filter_steps_by_hand():
    """Under the means: z_k = q_k's mean where observed, p_k's where not; h_k = GRU(z_k, h_{k-1})."""
    rollout = _rollout().eval()
    token = torch.randn(2, 5)
    observation = torch.randn(2, 4, OBSERVATION_DIM)
    observed = torch.tensor([[True, True, False, True], [False, False, False, False]])
    out = rollout.filter(token, observation, observed)
    h, *_ = rollout.initial(token)
    for k in range(4):
        torch.testing.assert_close(out.belief_before[:, k], h)
        prior_mean, prior_std = rollout.prior(h)
        posterior_mean, posterior_std = rollout.step_posterior(h, observation[:, k])
        torch.testing.assert_close(out.step_prior_mean[:, k], prior_mean)
        torch.testing.assert_close(out.step_posterior_std[:, k], posterior_std)
        z = torch.where(observed[:, k, None], posterior_mean, prior_mean)
        h = rollout.cell(z, h)
        torch.testing.assert_close(out.state[:, k], z)
        torch.testing.assert_close(out.belief[:, k], h)
    # a row with nothing observed is the prior's rollout (the reference path)
    belief, state, *_ = rollout.roll(token)
    torch.testing.assert_close(out.belief[1], belief[1])
    torch.testing.assert_close(out.state[1], state[1])


def test_filter_draws_from_the_posterior_where_observed():
    rollout = _rollout().train()
    token, observation = torch.randn(64, 5), torch.randn(64, 4, OBSERVATION_DIM)
    observed = torch.ones(64, 4, dtype=torch.bool)
    torch.manual_seed(0)
    out = rollout.filter(token, observation, observed)
    torch.manual_seed(0)
    h, z0, *_ = rollout.initial(token)  # the same draws in the same order
    mean, std = rollout.step_posterior(h, observation[:, 0])
    torch.testing.assert_close(out.state[:, 0], mean + std * torch.randn_like(std))


def test_overshoot_is_the_prior_rolled_open_loop_from_each_filtered_belief():
    rollout = _rollout(horizon=5).eval()
    before = torch.randn(2, 5, 6)  # h_0..h_4
    mean, std = rollout.overshoot(before, 3)
    assert mean.shape == std.shape == (2, 5, 2, 3)
    for d in (2, 3):
        for k in range(1, 6):
            entry = (mean[:, k - 1, d - 2], std[:, k - 1, d - 2])
            if k < d:  # no start h_{k-d}
                assert torch.equal(entry[0], torch.zeros(2, 3)) and torch.equal(entry[1], torch.ones(2, 3))
                continue
            h = before[:, k - d]
            for _ in range(d - 1):  # the means, open-loop
                h = rollout.cell(rollout.prior(h)[0], h)
            expected_mean, expected_std = rollout.prior(h)
            torch.testing.assert_close(entry[0], expected_mean)
            torch.testing.assert_close(entry[1], expected_std)


def test_overshoot_reads_the_actions_of_its_steps():
    rollout = _rollout(horizon=4, action_dim=2).eval()
    before, action = torch.randn(1, 4, 6), torch.randn(1, 4, 2)
    mean, _ = rollout.overshoot(before, 2, action)
    h = before[:, 1]  # p(z_3 | h_1): transitions into steps 2 and 3 read a_1 and a_2 (indices 1, 2)
    h = rollout.cell(rollout.prior(h, action[:, 1])[0], h)
    torch.testing.assert_close(mean[:, 2, 0], rollout.prior(h, action[:, 2])[0])


def test_future_observation_is_zero_where_not_observed(filtered_cfg, filtered_batch):
    td = filtered_batch
    observed = td.get(keys.FUTURE_MASK) & td.get(keys.OBJECT_MASK).unsqueeze(-1)
    target = td.get(keys.TARGET_XY).masked_fill(~observed.unsqueeze(-1), float("nan"))
    kw = dict(position_scale=50.0, residual_scale=5.0, dt=0.05)
    o = future_observation(target, observed, td.get(keys.OBJECT_STATE), td.get(keys.EGO_STATE), **kw)
    assert torch.isfinite(o).all() and (o[~observed] == 0).all()
    track = kinematic_prior(
        td.get(keys.OBJECT_STATE), td.get(keys.EGO_STATE), horizon=filtered_cfg.horizon, dt=0.05
    )
    tau = torch.arange(1, filtered_cfg.horizon + 1) * 0.05
    expected = (td.get(keys.TARGET_XY) - track) / (5.0 * tau.unsqueeze(-1))
    torch.testing.assert_close(o[..., 2:][observed], expected[observed])
    torch.testing.assert_close(o[..., :2][observed], td.get(keys.TARGET_XY)[observed] / 50.0)


def test_filtered_training_gradients_reach_the_step_posterior_and_are_finite(filtered_cfg, filtered_batch):
    from torchrl_riskworld import RiskWorldLoss

    td = filtered_batch.clone()
    td.set(
        keys.TARGET_XY,
        td.get(keys.TARGET_XY).masked_fill(~td.get(keys.FUTURE_MASK).unsqueeze(-1), float("nan")),
    )
    model = make_riskworld(filtered_cfg)
    losses = RiskWorldLoss.from_config(model, filtered_cfg)(td)
    sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
    assert model.rollout.module.step_posterior.net.net[0].weight.grad.abs().sum() > 0


def test_filtered_training_refuses_the_dense_path(filtered_cfg, filtered_batch):
    model = make_riskworld(filtered_cfg).train().set_dense(True)
    with pytest.raises(ValueError, match="packed path"):
        model(filtered_batch.clone())
    model.eval()(filtered_batch.clone())  # inference on the dense path is the plain rollout's


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(prior_training="filtered", rollout="gru"), "needs rollout='rssm'"),
        (dict(overshooting=3), "set prior_training='filtered'"),
        (dict(prior_training="filtered", overshooting=1), "distance 1"),
        (dict(prior_training="filtered", overshooting=9), r"2\.\.horizon \(8\)"),
        (dict(prior_training="dreamer"), "'z0' or 'filtered'"),
    ],
)
def test_config_refuses_what_cannot_be_trained(overrides, message):
    with pytest.raises(ValueError, match=message):
        RiskWorldConfig.tiny(**overrides)
