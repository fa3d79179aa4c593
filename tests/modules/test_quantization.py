"""modules.quantization: an int8 copy runs the whole model through module calls, close to the float model."""

import pytest
import torch
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import keys, make_riskworld
from torchrl_riskworld.modules.quantization import is_quantized, plain_float, quantize_int8
from torchrl_riskworld.modules.rssm import ObjectRSSMPosterior, ObjectRSSMPrior, ObjectRSSMRollout
from torchrl_riskworld.modules.tokenizer import MaskedGRU
from torchrl_riskworld.testing import randomize_residual


def _rollout(action_dim=0):
    prior = ObjectRSSMPrior(belief_dim=16, state_dim=4, hidden_dim=12, action_dim=action_dim, min_std=0.1)
    posterior = ObjectRSSMPosterior(belief_dim=16, token_dim=8, state_dim=4, hidden_dim=12, min_std=0.1)
    return ObjectRSSMRollout(prior=prior, posterior=posterior, token_dim=8, hidden_dim=12, horizon=5)


@pytest.mark.parametrize("gru", [True, False])
def test_every_linear_layer_is_quantized_and_the_original_left_alone(cfg, gru):
    model = make_riskworld(cfg).train()
    quantized = quantize_int8(model, gru=gru)
    assert not is_quantized(model) and model.training  # a copy: the model is unchanged
    assert is_quantized(quantized) and not quantized.training
    kinds = {type(m) for m in quantized.modules()}
    assert nn.Linear not in kinds  # every plain Linear was replaced
    assert (nn.GRUCell in kinds) is not gru


@pytest.mark.parametrize("gru", [True, False])
def test_quantized_model_is_close_to_the_float_model(cfg, batch, gru):
    torch.manual_seed(0)
    model = randomize_residual(make_riskworld(cfg).eval())  # so that the decoded positions read the rollout
    quantized = quantize_int8(model, gru=gru)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        reference = model(batch.clone())
        out = quantized(batch.clone())
    mask = reference.get(keys.OBJECT_MASK)
    for key in (keys.RISK_LOGIT, keys.PRED_XY, keys.BELIEF):
        expected, got = reference.get(key)[mask], out.get(key)[mask]
        assert got.shape == expected.shape and torch.isfinite(got).all(), key
        scale = expected.abs().max().clamp_min(1e-3)
        assert (got - expected).abs().max() <= 0.1 * scale, key  # int8: close, not equal
        assert not torch.equal(got, expected), key  # the int8 layers did run
    assert torch.all(out.get(keys.RISK_LOGIT)[~mask] == reference.get(keys.RISK_LOGIT)[~mask])


@pytest.mark.parametrize("action_dim", [0, 2])
def test_rollout_by_module_calls_equals_the_fast_loop(action_dim):
    # The path a quantised copy takes (H step() calls) is the reference the fast loop is held to.
    torch.manual_seed(0)
    rollout = _rollout(action_dim).eval()
    h = torch.randn(6, 16)
    action = torch.randn(6, 5, action_dim) if action_dim else None
    for sample in (False, True):
        rollout.sample = sample
        torch.manual_seed(1)
        fast = rollout._imagine(h, action, rollout._sampling())
        torch.manual_seed(1)
        steps = rollout._imagine_by_steps(h, action, rollout._sampling())
        for a, b in zip(fast, steps, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_quantized_rollout_and_gru_take_the_module_path():
    rollout, gru = _rollout(), MaskedGRU(input_dim=3, hidden_dim=8)
    assert plain_float(rollout.cell, rollout.prior.net.net[0], gru.cell)
    q_rollout, q_gru = quantize_int8(rollout), quantize_int8(gru)
    assert not plain_float(q_rollout.cell) and not plain_float(q_gru.cell)
    with torch.no_grad():
        belief, state, *_ = q_rollout.roll(torch.randn(4, 8))
        assert belief.shape == (4, 5, 16) and state.shape == (4, 5, 4)
        x, mask = torch.randn(4, 6, 3), torch.rand(4, 6) > 0.3
        torch.testing.assert_close(q_gru(x, mask), gru(x, mask), rtol=0.0, atol=0.05)


def test_quantize_refuses_what_it_cannot_quantize():
    with pytest.raises(ValueError, match="no .* layer to quantise"):
        quantize_int8(nn.Sequential(nn.ReLU()))
    with pytest.raises(ValueError, match="runs on a CPU"):
        quantize_int8(nn.Linear(2, 2, device="meta"))
