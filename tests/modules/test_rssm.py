import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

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
            prior=ObjectRSSMPrior(**DIMS),
            posterior=ObjectRSSMPosterior(token_dim=5, stochastic=False, **DIMS),
            token_dim=5,
            hidden_dim=8,
            horizon=2,
        )
    with pytest.raises(ValueError, match="token_dim"):
        ObjectRSSMRollout(
            prior=ObjectRSSMPrior(**DIMS),
            posterior=ObjectRSSMPosterior(token_dim=5, **DIMS),
            token_dim=7,
            hidden_dim=8,
            horizon=2,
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
    for first, second in zip(dists, initial_dists, strict=True):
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


# Exploration types: set_exploration_type decides; outside it, `sample`, then the module's mode.

MEANS = [ExplorationType.DETERMINISTIC, ExplorationType.MEAN, ExplorationType.MODE, ExplorationType.MEDIAN]


def _two_forwards(rollout, token, mask):
    return rollout(token, mask), rollout(token, mask)


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("sample", [None, True, False])
@pytest.mark.parametrize("mode", MEANS)
def test_deterministic_exploration_types_use_the_means(mode, sample, training):
    torch.manual_seed(0)
    rollout = make_rollout(horizon=3).train(training)
    rollout.sample = sample  # the block wins over the attribute and the mode
    token, mask = torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)
    with torch.no_grad(), set_exploration_type(mode):
        first, second = _two_forwards(rollout, token, mask)
    for a, b in zip(first, second, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # identical, not merely close
    rollout.sample = None
    with torch.no_grad():
        reference = rollout.eval()(token, mask)  # the means: eval mode outside any block
    for a, b in zip(first, reference, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("sample", [None, True, False])
def test_random_exploration_samples(sample, training):
    torch.manual_seed(0)
    rollout = make_rollout(horizon=3).train(training)
    rollout.sample = sample
    token, mask = torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        (belief_a, state_a, *dists_a), (belief_b, state_b, *dists_b) = _two_forwards(rollout, token, mask)
    assert not torch.allclose(belief_a, belief_b) and not torch.allclose(state_a, state_b)
    for a, b in zip(dists_a, dists_b, strict=True):  # the k = 0 distributions are not sampled
        torch.testing.assert_close(a, b)


def test_outside_a_block_the_mode_decides_and_sample_overrides_it():
    torch.manual_seed(0)
    rollout = make_rollout(horizon=3)
    token, mask = torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)
    for training, sample, sampled in [
        (True, None, True),
        (False, None, False),
        (False, True, True),
        (True, False, False),
    ]:
        rollout.train(training)
        rollout.sample = sample
        first, second = _two_forwards(rollout, token, mask)
        assert torch.equal(first[0], second[0]) != sampled, (training, sample)


def test_a_deterministic_rollout_never_samples():
    rollout = make_rollout(horizon=3, stochastic=False)
    token, mask = torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)
    with set_exploration_type(ExplorationType.RANDOM):
        first, second = _two_forwards(rollout, token, mask)
    assert all(torch.equal(a, b) for a, b in zip(first, second, strict=True))


def test_step_by_step_follows_the_exploration_type():
    torch.manual_seed(0)
    rollout = make_rollout(horizon=3).eval()
    h = torch.randn(4, 6)
    with set_exploration_type(ExplorationType.RANDOM):
        assert not torch.equal(rollout.step(h)[1], rollout.step(h)[1])
    rollout.train()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        token = torch.randn(4, 5)
        assert torch.equal(rollout.step(h)[1], rollout.step(h)[1])
        assert torch.equal(rollout.initial(token)[1], rollout.initial(token)[1])


# The fast path (roll) against the reference path (initial + step, module calls one step at a time).


def reference_roll(rollout, token, action=None):
    """initial() then H calls of step(): the straightforward composition roll() must reproduce."""
    h, _, *dists = rollout.initial(token)
    beliefs, states = [], []
    for k in range(rollout.horizon):
        h, z = rollout.step(h, None if action is None else action[:, k])
        beliefs.append(h)
        states.append(z)
    return torch.stack(beliefs, dim=1), torch.stack(states, dim=1), *dists


def make_variant(action_dim, stochastic, horizon=5):
    return ObjectRSSMRollout(
        prior=ObjectRSSMPrior(action_dim=action_dim, stochastic=stochastic, **DIMS),
        posterior=ObjectRSSMPosterior(token_dim=5, stochastic=stochastic, **DIMS),
        token_dim=5,
        hidden_dim=8,
        horizon=horizon,
    )


@pytest.mark.parametrize("action_dim", [0, 2])
@pytest.mark.parametrize("stochastic", [True, False])
@pytest.mark.parametrize("mode", ["eval", "train", "eval_sampled"])
def test_roll_equals_initial_and_steps_with_gradients(action_dim, stochastic, mode):
    torch.manual_seed(0)
    rollout = make_variant(action_dim, stochastic)
    rollout.train(mode == "train")
    rollout.sample = True if mode == "eval_sampled" else None
    token = torch.randn(7, 5, requires_grad=True)
    action = torch.randn(7, 5, action_dim, requires_grad=True) if action_dim else None
    weights = [torch.randn(7, 5, 6), torch.randn(7, 5, 3)] + [torch.randn(7, 3)] * 4

    def run(fn):
        torch.manual_seed(123)  # the same noise for both paths: they must draw it in the same order
        outs = fn(rollout, token, action)
        rollout.zero_grad()
        inputs = [token] + ([action] if action_dim else [])
        for x in inputs:
            x.grad = None
        sum((w * o).sum() for w, o in zip(weights, outs, strict=True)).backward()
        grads = [x.grad.clone() for x in inputs] + [p.grad.clone() for p in rollout.parameters()]
        return [o.detach() for o in outs], grads

    fast_outs, fast_grads = run(ObjectRSSMRollout.roll)
    ref_outs, ref_grads = run(reference_roll)
    if mode != "eval" and stochastic:  # the noise really entered: another seed gives another rollout
        torch.manual_seed(7)
        assert not torch.allclose(rollout.roll(token, action)[0], fast_outs[0])
    with torch.no_grad():  # without autograd roll writes every step straight into its outputs
        torch.manual_seed(123)
        direct_outs = rollout.roll(token, action)
    for fast, direct, ref in zip(fast_outs, direct_outs, ref_outs, strict=True):
        torch.testing.assert_close(fast, ref)
        torch.testing.assert_close(direct, ref)
    for fast, ref in zip(fast_grads, ref_grads, strict=True):
        torch.testing.assert_close(fast, ref)


def test_roll_matches_reference_at_paper_widths():
    # Wide layers take other matmul kernels than the tiny ones above; H = 10 lets rounding accumulate.
    torch.manual_seed(0)
    kw = dict(belief_dim=256, state_dim=64, hidden_dim=256, min_std=0.1)
    rollout = ObjectRSSMRollout(
        prior=ObjectRSSMPrior(**kw),
        posterior=ObjectRSSMPosterior(token_dim=256, **kw),
        token_dim=256,
        hidden_dim=256,
        horizon=10,
    ).eval()
    token = torch.randn(16, 256)
    with torch.no_grad():
        for fast, ref in zip(rollout.roll(token), reference_roll(rollout, token), strict=True):
            torch.testing.assert_close(fast, ref)


def test_gru_update_is_the_gru_cell():
    from torchrl_riskworld.modules.rssm import _gru_update

    torch.manual_seed(0)
    cell = torch.nn.GRUCell(3, 4)
    x, h = torch.randn(5, 3), torch.randn(5, 4)
    with torch.no_grad():
        gates_x, gates_h = x @ cell.weight_ih.T + cell.bias_ih, h @ cell.weight_hh.T + cell.bias_hh
        # The GRU equations as torch documents them, written out.
        (x_r, x_u, x_n), (h_r, h_u, h_n) = gates_x.chunk(3, -1), gates_h.chunk(3, -1)
        r, u = torch.sigmoid(x_r + h_r), torch.sigmoid(x_u + h_u)
        n = torch.tanh(x_n + r * h_n)
        written_out = (1 - u) * n + u * h
        fast = _gru_update(gates_x.clone(), gates_h.clone(), h)
        torch.testing.assert_close(fast, cell(x, h))
        torch.testing.assert_close(fast, written_out)


@pytest.mark.parametrize("action_dim", [0, 2])
def test_prior_preactivation_tail_is_the_rest_of_the_forward(action_dim):
    torch.manual_seed(0)
    prior = ObjectRSSMPrior(action_dim=action_dim, **DIMS)
    belief, action = torch.randn(4, 6), torch.randn(4, action_dim)
    weight, bias = prior.input_layer()
    pre = torch.cat((belief, action), dim=-1) @ weight.T + bias
    mean, std = prior(belief, action if action_dim else None)
    fast_mean, fast_std = prior.preactivation_tail()(pre)
    torch.testing.assert_close(fast_mean, mean)
    torch.testing.assert_close(fast_std, std)
    only_mean, none = prior.preactivation_tail(with_std=False)(pre)
    torch.testing.assert_close(only_mean, mean)
    assert none is None


def test_state_dict_keys_are_those_of_the_separate_layers():
    # Checkpoints of earlier versions must load: the fast path adds no parameter or buffer.
    keys = set(make_action_rollout().state_dict())
    assert keys == {
        f"{part}.{layer}.{kind}"
        for part, layers in (
            ("prior.net.net", (0, 1, 3)),
            ("posterior.net.net", (0, 1, 3)),
            ("init.net", (0, 1, 3)),
        )
        for layer in layers
        for kind in ("weight", "bias")
    } | {f"cell.{kind}_{side}" for kind in ("weight", "bias") for side in ("ih", "hh")}


def test_bf16_autocast_runs_and_stays_close():
    torch.manual_seed(0)
    rollout = make_rollout(horizon=6).eval()
    token, mask = torch.randn(2, 4, 5), torch.ones(2, 4, dtype=torch.bool)
    with torch.no_grad():
        full = rollout(token, mask)[0]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            half = rollout(token, mask)[0]
    assert half.dtype == torch.bfloat16
    torch.testing.assert_close(half.float(), full, atol=0.05, rtol=0.05)  # bf16 keeps ~3 significant digits


def test_compiled_loop_matches_eager():
    torch.manual_seed(0)
    rollout = make_rollout(horizon=3).eval()
    token = torch.randn(4, 5)
    with torch.no_grad():
        eager = rollout.roll(token)
        rollout.compile_loop(backend="eager")  # dynamo tracing without a C++ toolchain: fast, same graph
        compiled = rollout.roll(token)
        rollout.compile_loop(disable=True)
        assert rollout._compiled_loop is None
    for a, b in zip(eager, compiled, strict=True):
        torch.testing.assert_close(a, b)


def test_roll_names_a_missing_or_unexpected_action():
    token = torch.randn(3, 5)
    with pytest.raises(ValueError, match="action_dim=2 but action is None"):
        make_action_rollout().roll(token)
    with pytest.raises(ValueError, match="action_dim=0 but action is given"):
        make_rollout().roll(token, torch.zeros(3, 4, 2))


def test_gru_step_with_folded_biases_is_the_gru_cell_with_gradients():
    from torchrl_riskworld.modules.rssm import _gru_step, _gru_weights

    torch.manual_seed(0)
    cell = torch.nn.GRUCell(3, 4)
    x, h = torch.randn(5, 3, requires_grad=True), torch.randn(5, 4, requires_grad=True)
    w_hh, b_hh, *input_side = _gru_weights(cell)
    fast = _gru_step(torch.nn.functional.linear(h, w_hh, b_hh), x, *input_side, h)
    reference = cell(x, h)
    torch.testing.assert_close(fast, reference)
    inputs = (x, h, *cell.parameters())
    weights = torch.randn(5, 4)
    for a, b in zip(
        torch.autograd.grad((fast * weights).sum(), inputs),
        torch.autograd.grad((reference * weights).sum(), inputs),
        strict=True,
    ):
        torch.testing.assert_close(a, b)


def test_valid_index_is_reused_for_the_same_mask_and_rebuilt_after_a_change():
    from torchrl_riskworld.modules.packing import scatter_rows, valid_index

    mask = torch.tensor([[True, False, True], [False, True, False]])
    index = valid_index(mask)
    assert index.tolist() == [0, 2, 4]
    assert valid_index(mask) is index  # the same mask: the same index, no second host sync
    mask[1, 2] = True  # in place: its version changes
    assert valid_index(mask).tolist() == [0, 2, 4, 5]
    assert valid_index(mask.clone()).tolist() == [0, 2, 4, 5]
    packed = torch.arange(4.0).unsqueeze(-1)
    assert scatter_rows(packed, valid_index(mask), 6).squeeze(-1).tolist() == [0, 0, 1, 0, 2, 3]
    with torch.inference_mode():  # inference tensors keep no version: built every time, no error
        assert valid_index(torch.tensor([False, True])).tolist() == [1]


@pytest.mark.parametrize("action_dim", [0, 2])
def test_packed_forward_equals_rolling_each_valid_candidate(action_dim):
    torch.manual_seed(0)
    kw = dict(belief_dim=6, state_dim=2, hidden_dim=8, min_std=0.1)
    rollout = ObjectRSSMRollout(
        prior=ObjectRSSMPrior(action_dim=action_dim, **kw),
        posterior=ObjectRSSMPosterior(token_dim=5, **kw),
        token_dim=5,
        hidden_dim=8,
        horizon=3,
    ).eval()
    token, mask = torch.randn(3, 4, 5), torch.rand(3, 4) > 0.5
    action = torch.randn(3, 3, action_dim) if action_dim else None
    belief, state, *_ = rollout(token, mask, action)
    for b, n in mask.nonzero().tolist():
        one = rollout.roll(token[b, n][None], None if action is None else action[b][None])
        torch.testing.assert_close(belief[b, n], one[0][0])
        torch.testing.assert_close(state[b, n], one[1][0])
    assert not belief[~mask].any() and not state[~mask].any()


def test_heads_decode_the_rollouts_packed_rows_and_take_them_off_the_output():
    from torchrl_riskworld.modules.packing import packed_rows, scatter_rows, valid_index

    mask = torch.tensor([[True, False, True], [False, True, False]])
    index = valid_index(mask)
    packed = torch.randn(3, 4)
    full = scatter_rows(packed, index, 6, (2, 3, 4))
    assert packed_rows(full, index, 2) is packed  # no gather
    assert not hasattr(full, "_riskworld_packed")  # taken: the output holds no second copy
    torch.testing.assert_close(packed_rows(full, index, 2), packed)  # a gather now, the same rows
    changed = scatter_rows(packed, index, 6, (2, 3, 4))
    changed[0, 0] += 1.0  # changed in place after the rollout: gathered, not the stale packed rows
    assert packed_rows(changed, index, 2)[0, 0] == packed[0, 0] + 1.0


@pytest.mark.parametrize("rows", [4, 64, 512])
def test_tanh_by_sigmoid_is_tanh_in_place(rows):
    # Large tensors without autograd take 2 σ(2x) − 1 (faster on a CPU), small ones and autograd tanh_.
    from torchrl_riskworld.modules.fused_gru import _tanh_

    x = torch.randn(rows, 256) * 4
    expected = torch.tanh(x)
    with torch.no_grad():
        y = x.clone()
        assert _tanh_(y) is y
    torch.testing.assert_close(y, expected, rtol=0.0, atol=3e-7)
    leaf = torch.randn(rows, 256, requires_grad=True)
    out = _tanh_(leaf * 1.0)
    out.sum().backward()
    torch.testing.assert_close(leaf.grad, 1 - torch.tanh(leaf.detach()) ** 2)
