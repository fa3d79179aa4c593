"""The object RSSM under TorchRL's signatures, and the object rollout on TorchRL's RSSM parts."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Unbounded
from torchrl.modules import RSSMPosterior, RSSMPrior, RSSMRollout

from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.modules.rssm import ObjectRSSMPosterior, ObjectRSSMPrior, ObjectRSSMRollout
from torchrl_riskworld.modules.rssm_interop import (
    TorchRLPartsRollout,
    TorchRLStylePosterior,
    TorchRLStylePrior,
    torchrl_posterior_module,
    torchrl_prior_module,
)
from torchrl_riskworld.objectives import RiskWorldLoss

D, D_h, Z, H = 5, 6, 3, 4


def object_rollout(action_dim=0):
    kw = dict(belief_dim=D_h, state_dim=Z, hidden_dim=8, min_std=0.1)
    torch.manual_seed(0)
    return ObjectRSSMRollout(
        prior=ObjectRSSMPrior(action_dim=action_dim, **kw),
        posterior=ObjectRSSMPosterior(token_dim=D, **kw),
        token_dim=D,
        hidden_dim=8,
        horizon=H,
    )


@pytest.mark.parametrize("action_dim", [0, 2])
def test_the_torchrl_style_prior_steps_as_the_native_rollout(action_dim):
    rollout = object_rollout(action_dim).eval()
    token = torch.randn(7, D)
    action = torch.randn(7, H, action_dim) if action_dim else None
    belief, state, *_ = rollout.roll(token, action)  # the fast path, means only
    prior = TorchRLStylePrior(rollout, sample=False)
    h, z = rollout.initial(token)[:2]
    for k in range(H):
        a = action[:, k] if action_dim else torch.zeros(7, 0)
        _, _, z, h = prior(z, h, a)
        torch.testing.assert_close(h, belief[:, k])
        torch.testing.assert_close(z, state[:, k])


def test_the_torchrl_style_prior_draws_as_the_native_step():
    rollout = object_rollout().train()
    h = torch.randn(4, D_h)
    torch.manual_seed(3)
    native = rollout.step(h)
    torch.manual_seed(3)
    _, _, z, h_next = TorchRLStylePrior(rollout)(torch.zeros(4, Z), h, torch.zeros(4, 0))
    torch.testing.assert_close((h_next, z), native)


def test_object_parts_run_inside_torchrl_rssm_rollout():
    rollout = object_rollout().eval()
    T = 5
    td = TensorDict(
        {
            "state": torch.zeros(3, T, Z),
            "belief": torch.randn(3, T, D_h),
            "action": torch.zeros(3, T, 0),
            ("next", "encoded_latents"): torch.randn(3, T, D),
        },
        batch_size=[3, T],
    )
    module = RSSMRollout(
        torchrl_prior_module(TorchRLStylePrior(rollout, sample=False)),
        torchrl_posterior_module(TorchRLStylePosterior(rollout.posterior, sample=False)),
    )
    out = module(td.clone())
    # The filtering recursion by hand: transition, then the posterior's correction from the observation.
    h = td["belief"][:, 0]
    for t in range(T):
        mean, _ = rollout.prior(h)
        h = rollout.cell(mean, h)
        z, _ = rollout.posterior(h, td["next", "encoded_latents"][:, t])
        torch.testing.assert_close(out["next", "belief"][:, t], h)
        torch.testing.assert_close(out["next", "state"][:, t], z)
    assert set(out["next"].keys()) >= {"prior_mean", "prior_std", "posterior_mean", "posterior_std"}


def test_deterministic_parts_are_refused():
    kw = dict(belief_dim=D_h, state_dim=Z, hidden_dim=8, min_std=0.1, stochastic=False)
    rollout = ObjectRSSMRollout(
        prior=ObjectRSSMPrior(**kw),
        posterior=ObjectRSSMPosterior(token_dim=D, **kw),
        token_dim=D,
        hidden_dim=8,
        horizon=H,
    )
    with pytest.raises(ValueError, match="deterministic"):
        TorchRLStylePrior(rollout)
    with pytest.raises(ValueError, match="deterministic"):
        TorchRLStylePosterior(rollout.posterior)


def torchrl_parts(cfg):
    prior = RSSMPrior(
        action_spec=Unbounded(shape=(cfg.action_dim,)),
        hidden_dim=cfg.hidden_dim,
        rnn_hidden_dim=cfg.belief_dim,
        state_dim=cfg.state_dim,
        action_dim=cfg.action_dim,
    )
    posterior = RSSMPosterior(
        hidden_dim=cfg.hidden_dim,
        state_dim=cfg.state_dim,
        rnn_hidden_dim=cfg.belief_dim,
        obs_embed_dim=cfg.hidden_dim,
    )
    return TorchRLPartsRollout(
        prior=prior,
        posterior=posterior,
        token_dim=cfg.hidden_dim,
        hidden_dim=cfg.hidden_dim,
        horizon=cfg.horizon,
        action_dim=cfg.action_dim,
    )


def test_torchrl_parts_roll_as_torchrl_prior_steps():
    cfg = RiskWorldConfig.tiny()
    parts = torchrl_parts(cfg).eval()
    token = torch.randn(5, cfg.hidden_dim)
    belief, state, prior_mean, _, post_mean, _ = parts.roll(token)
    h = torch.tanh(parts.init(token))
    torch.testing.assert_close(prior_mean, parts.prior.rnn_to_prior_projector(h)[0])
    z = parts.posterior(h, token)[0]
    torch.testing.assert_close(post_mean, z)
    for k in range(cfg.horizon):
        z, _, _, h = parts.prior(z, h, torch.zeros(5, 0))
        torch.testing.assert_close((belief[:, k], state[:, k]), (h, z))


def test_torchrl_parts_stand_in_for_the_object_rollout_in_the_model():
    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg)
    model.rollout.module = torchrl_parts(cfg)
    batch = make_dummy_batch(cfg, batch_size=[4], generator=torch.Generator().manual_seed(0))
    model.eval()
    first, second = model(batch.clone()), model(batch.clone())
    torch.testing.assert_close(first[keys.RISK_LOGIT], second[keys.RISK_LOGIT])  # means in eval mode
    assert first[keys.BELIEF].shape == (4, cfg.max_objects, cfg.horizon, cfg.belief_dim)
    padded = ~batch[keys.OBJECT_MASK]
    assert (first[keys.BELIEF][padded] == 0).all()
    model.train()
    loss = RiskWorldLoss(model)(batch.clone())
    total = sum(v for k, v in loss.items() if k.startswith("loss_"))
    total.backward()
    assert model.rollout.module.prior.rnn.weight_hh.grad is not None


def test_the_adapters_follow_exploration_types():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    rollout = object_rollout()
    prior, h = TorchRLStylePrior(rollout), torch.randn(4, D_h)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        first, second = prior(torch.zeros(4, Z), h), prior(torch.zeros(4, Z), h)
        torch.testing.assert_close(first[2], first[0])  # z' is the mean
        parts = torchrl_parts(RiskWorldConfig.tiny()).train()
        token = torch.randn(3, parts.token_dim)
        torch.testing.assert_close(parts.roll(token), parts.roll(token))
    torch.testing.assert_close(first, second)
    with set_exploration_type(ExplorationType.RANDOM):
        assert not torch.equal(TorchRLStylePrior(rollout, sample=False)(torch.zeros(4, Z), h)[2], first[2])
