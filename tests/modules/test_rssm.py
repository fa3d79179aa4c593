import pytest
import torch

from torchrl_riskworld.modules.rssm import ObjectRSSMPosterior, ObjectRSSMPrior, ObjectRSSMRollout

DIMS = dict(belief_dim=6, state_dim=3, hidden_dim=8, min_std=0.1)


def make_rollout(horizon=4, stochastic=True):
    return ObjectRSSMRollout(
        prior=ObjectRSSMPrior(stochastic=stochastic, **DIMS),
        posterior=ObjectRSSMPosterior(token_dim=5, stochastic=stochastic, **DIMS),
        token_dim=5,
        hidden_dim=8,
        horizon=horizon,
    )


@pytest.mark.parametrize("batch", [[3], [2, 3]])
def test_shapes(batch):
    rollout = make_rollout()
    outs = rollout(torch.randn(*batch, 4, 5), torch.ones(*batch, 4, dtype=torch.bool))
    belief, state, prior_mean, prior_std, post_mean, post_std = outs
    assert belief.shape == (*batch, 4, 4, 6) and state.shape == (*batch, 4, 4, 3)
    for dist in (prior_mean, prior_std, post_mean, post_std):
        assert dist.shape == (*batch, 4, 3)


def test_std_floor():
    prior = ObjectRSSMPrior(**DIMS)
    with torch.no_grad():
        prior.net.net[-1].bias.fill_(-100.0)
    _, std = prior(torch.randn(4, 6))
    assert (std >= 0.1).all() and torch.allclose(std, torch.full_like(std, 0.1))


def test_eval_uses_posterior_then_prior_means():
    torch.manual_seed(0)
    rollout = make_rollout(horizon=3).eval()
    token = torch.randn(2, 5)
    belief, state, *_ = rollout(token.unsqueeze(0), torch.ones(1, 2, dtype=torch.bool))
    # The reference, written out step by step.
    h_init = torch.tanh(rollout.init(token))
    z0, _ = rollout.posterior(h_init, token)
    h = rollout.cell(z0, h_init)
    for k in range(3):
        z, _ = rollout.prior(h)
        h = rollout.cell(z, h)
        torch.testing.assert_close(belief[0, :, k], h)
        torch.testing.assert_close(state[0, :, k], z)


def test_eval_deterministic_train_samples():
    rollout = make_rollout()
    token, mask = torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)
    rollout.eval()
    torch.testing.assert_close(rollout(token, mask)[0], rollout(token, mask)[0])
    rollout.train()
    assert not torch.allclose(rollout(token, mask)[0], rollout(token, mask)[0])


def test_padded_candidates_are_not_rolled_and_change_nothing():
    rollout = make_rollout().eval()
    token = torch.randn(2, 4, 5)
    mask = torch.tensor([[True, False, True, False], [False, False, False, True]])
    outs = rollout(token, mask)
    garbage = token.clone()
    garbage[~mask] = float("nan")
    for a, b in zip(outs, rollout(garbage, mask), strict=True):
        torch.testing.assert_close(a[mask], b[mask])
        assert (b[~mask] == 0).all()


def test_no_valid_candidate():
    rollout = make_rollout()
    outs = rollout(torch.randn(2, 4, 5), torch.zeros(2, 4, dtype=torch.bool))
    assert outs[0].shape == (2, 4, 4, 6) and all((o == 0).all() for o in outs)


def test_deterministic_variant():
    rollout = make_rollout(stochastic=False).train()
    token, mask = torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)
    outs = rollout(token, mask)
    assert len(outs) == 2  # no distributions
    torch.testing.assert_close(outs[0], rollout(token, mask)[0])  # no sampling, even in training


def test_mismatched_parts_rejected():
    with pytest.raises(ValueError, match="stochastic"):
        ObjectRSSMRollout(
            prior=ObjectRSSMPrior(**DIMS), posterior=ObjectRSSMPosterior(token_dim=5, stochastic=False, **DIMS),
            token_dim=5, hidden_dim=8, horizon=2,
        )
    with pytest.raises(ValueError, match="token_dim"):
        ObjectRSSMRollout(
            prior=ObjectRSSMPrior(**DIMS), posterior=ObjectRSSMPosterior(token_dim=5, **DIMS),
            token_dim=7, hidden_dim=8, horizon=2,
        )


def make_action_rollout(horizon=4, action_dim=2):
    return ObjectRSSMRollout(
        prior=ObjectRSSMPrior(action_dim=action_dim, **DIMS),
        posterior=ObjectRSSMPosterior(token_dim=5, **DIMS),
        token_dim=5,
        hidden_dim=8,
        horizon=horizon,
    )


def test_action_conditioned_rollout_reads_the_actions():
    torch.manual_seed(0)
    rollout = make_action_rollout().eval()
    token, mask = torch.randn(2, 3, 5), torch.tensor([[True, False, True], [True, True, False]])
    action = torch.randn(2, 4, 2)
    belief, *_ = rollout(token, mask, action)
    assert belief.shape == (2, 3, 4, 6)
    other = action.clone()
    other[:, 2:] += 1.0  # change the actions from step 3 on
    moved, *_ = rollout(token, mask, other)
    torch.testing.assert_close(moved[:, :, :2], belief[:, :, :2])  # the past of step 3 is unchanged
    assert not torch.allclose(moved[:, :, 2:][mask], belief[:, :, 2:][mask])
    assert (moved[~mask] == 0).all()


def test_action_is_required_exactly_when_conditioned():
    token, mask = torch.randn(1, 2, 5), torch.ones(1, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match="action-conditioned"):
        make_action_rollout()(token, mask)
    with pytest.raises(ValueError, match="takes no action"):
        make_rollout()(token, mask, torch.zeros(1, 4, 2))
    with pytest.raises(AssertionError):
        make_action_rollout()(token, mask, torch.zeros(1, 3, 2))  # H = 4 steps


def test_initial_and_step_compose_to_the_rollout():
    torch.manual_seed(0)
    rollout = make_action_rollout(horizon=3).eval()
    token, action = torch.randn(4, 5), torch.randn(4, 3, 2)
    belief, state, *dists = rollout.roll(token, action)
    h, _, *initial_dists = rollout.initial(token)
    for first, second in zip(dists, initial_dists):
        torch.testing.assert_close(first, second)
    for k in range(3):
        h, z = rollout.step(h, action[:, k])
        torch.testing.assert_close(belief[:, k], h)
        torch.testing.assert_close(state[:, k], z)


def test_sample_attribute_overrides_the_mode():
    rollout = make_rollout().eval()
    token, mask = torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)
    rollout.sample = True
    assert not torch.allclose(rollout(token, mask)[0], rollout(token, mask)[0])
    rollout.train()
    rollout.sample = False
    torch.testing.assert_close(rollout(token, mask)[0], rollout(token, mask)[0])
