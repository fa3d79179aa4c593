"""The dense path and ``torch.compile``: same outputs as the packed eager path, one graph, no host sync."""

import copy

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import (
    ABLATIONS,
    RiskWorldConfig,
    RiskWorldLoss,
    keys,
    make_dummy_batch,
    make_riskworld,
)
from torchrl_riskworld.modules.checks import NonFiniteInputError

PRED = (keys.RISK_LOGIT, keys.PRED_XY, keys.PRED_DIST, keys.CURVE_LOGIT, keys.MIN_DIST, keys.TTR)
RSSM = (keys.BELIEF, keys.STATE, keys.PRIOR_MEAN, keys.PRIOR_STD, keys.POSTERIOR_MEAN, keys.POSTERIOR_STD)
OUTPUTS = (keys.OBJECT_TOKEN, *RSSM, *PRED)
DETERMINISTIC = ExplorationType.DETERMINISTIC


@pytest.fixture(autouse=True)
def fresh_dynamo():
    # Every test compiles new models of one class: start each from an empty cache (no recompile limit).
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


def _variant(name: str) -> RiskWorldConfig:
    if name == "action_conditioned":
        return RiskWorldConfig.tiny(action_dim=2, use_world_features=False)
    return RiskWorldConfig.tiny().ablate(name)


def _batch(cfg, batch_size=(3,), seed=0):
    td = make_dummy_batch(cfg, list(batch_size), generator=torch.Generator().manual_seed(seed))
    if cfg.action_dim:
        td.set(keys.EGO_FUTURE_ACTION, torch.randn(*batch_size, cfg.horizon, cfg.action_dim))
    return td


def _with_nan_padding(td):
    # Padding may hold anything: NaN in every padded candidate's floating inputs.
    td = td.clone()
    pad = ~td.get(keys.OBJECT_MASK)
    for key in (keys.OBJECT_STATE, keys.OBJECT_HISTORY, keys.OBJECT_FEATURE):
        if key in td.keys(include_nested=True):
            value = td.get(key)
            value[pad] = float("nan")
    history_mask = td.get(keys.OBJECT_HISTORY_MASK)
    history_mask[pad] = True  # padded candidates claim observed frames: still ignored
    return td


def _outputs(td):
    return {key: td.get(key) for key in OUTPUTS if key in td.keys(include_nested=True)}


def _assert_outputs_close(actual, expected, **tolerance):
    assert actual.keys() == expected.keys()
    for key, value in expected.items():
        torch.testing.assert_close(
            actual[key], value, equal_nan=True, msg=lambda m, key=key: f"{key}: {m}", **tolerance
        )


def _dense_copy(model):
    dense = copy.deepcopy(model).set_dense(True)
    dense.check.check_finite = False  # nothing is compiled here: only the dense layout is under test
    return dense


@pytest.mark.parametrize("name", [*ABLATIONS, "action_conditioned"])
def test_dense_path_equals_packed_path_with_nan_padding(name):
    cfg = _variant(name)
    model = make_riskworld(cfg).eval()
    assert not model.dense
    dense = _dense_copy(model)
    assert dense.dense
    td = _with_nan_padding(_batch(cfg))
    model.check.check_finite = False  # NaN only in padding, which the check ignores anyway
    with torch.no_grad():
        expected = _outputs(model(td.clone()))
        actual = _outputs(dense(td.clone()))
    for value in actual.values():  # padding is zero (NaN for time-to-risk), never NaN from the inputs
        pad = ~td.get(keys.OBJECT_MASK)
        assert not value[pad].isnan().any() or value is actual[keys.TTR]
    _assert_outputs_close(actual, expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", ["full", "deterministic_gru", "no_future_rollout", "action_conditioned"])
def test_dense_path_has_the_packed_paths_gradients(name):
    cfg = _variant(name)
    model = make_riskworld(cfg).train()
    dense = _dense_copy(model)
    td = _with_nan_padding(_batch(cfg))
    model.check.check_finite = False
    grads = []
    for net in (model, dense):
        with set_exploration_type(DETERMINISTIC):  # the means: the same arithmetic on both paths
            out = net(td.clone())
        mask = out.get(keys.OBJECT_MASK)
        total = sum(out.get(key)[mask].nan_to_num().sum() for key in PRED if key != keys.TTR)
        net.zero_grad(set_to_none=True)
        total.backward()
        grads.append({n: p.grad for n, p in net.named_parameters()})
    packed, dense_grads = grads
    for name_, grad in packed.items():
        if grad is None:  # unused by the packed path: zero (or unused) on the dense one
            assert dense_grads[name_] is None or not dense_grads[name_].any(), name_
            continue
        assert dense_grads[name_].isfinite().all(), name_
        torch.testing.assert_close(
            dense_grads[name_], grad, atol=1e-4, rtol=1e-3, msg=lambda m, n=name_: f"{n}: {m}"
        )


def test_dense_path_on_empty_batches():
    cfg = RiskWorldConfig.tiny()
    dense = _dense_copy(make_riskworld(cfg).eval())
    td = _batch(cfg, (2,))
    for empty, (B, N) in ((td[:0], (0, cfg.max_objects)),):
        out = dense(empty.clone())
        assert out.get(keys.RISK_LOGIT).shape == (B, N)
        assert out.get(keys.BELIEF).shape == (B, N, cfg.horizon, cfg.belief_dim)


def test_input_check_can_be_disabled():
    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg).eval()
    td = _batch(cfg)
    td.get(keys.EGO_STATE)[0, 0] = float("nan")
    with pytest.raises(NonFiniteInputError):
        model(td.clone())
    model.check.enabled = False
    model(td.clone())  # no check at all: NaN flows to the outputs, nothing raises


@pytest.mark.parametrize("name", ["full", "deterministic_gru", "no_future_rollout", "no_relation_attention"])
def test_dense_forward_traces_as_one_graph(name):
    # fullgraph=True raises on any graph break; the "eager" backend only traces (seconds, no codegen).
    cfg = _variant(name)
    model = make_riskworld(cfg).eval()
    compiled = copy.deepcopy(model)
    compiled.compile(backend="eager")
    assert compiled.dense and compiled.check.check_finite
    assert list(compiled.state_dict()) == list(model.state_dict())  # in place: checkpoints load as before
    td = _with_nan_padding(_batch(cfg))
    model.check.check_finite = False
    with torch.no_grad(), set_exploration_type(DETERMINISTIC):
        expected = _outputs(model(td.clone()))
        actual = _outputs(compiled(td.clone()))
    _assert_outputs_close(actual, expected, atol=1e-5, rtol=1e-5)


def test_compiled_model_refuses_bad_inputs_with_the_checks_messages():
    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg).eval()
    model.compile(backend="eager")
    with torch.no_grad(), set_exploration_type(DETERMINISTIC):
        assert model(_batch(cfg)).get(keys.RISK_LOGIT).shape == (3, cfg.max_objects)
        wrong = _batch(cfg)
        wrong.set(keys.OBJECT_STATE, wrong.get(keys.OBJECT_STATE)[:, :5])
        with pytest.raises(ValueError, match=r"\('objects', 'history'\) has shape \(3, 8, 4, 14\) but N=5"):
            model(wrong)  # the eager check before the graph: its usual message
        nan = _batch(cfg)
        nan.get(keys.EGO_STATE)[1, 0] = float("nan")
        with pytest.raises(NonFiniteInputError, match=r"\('ego', 'state'\)"):
            model(nan)
        model.check.check_finite = False  # then the NaN reaches the outputs (the graph holds no such test)
        out = model(nan)
        assert out.get(keys.RISK_LOGIT)[1][out.get(keys.OBJECT_MASK)[1]].isnan().all()


@pytest.mark.slow
def test_compiled_model_takes_other_batch_sizes():
    # A second shape recompiles once, with a dynamic batch dimension that later sizes reuse.
    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg).eval()
    model.compile(backend="eager")
    with torch.no_grad(), set_exploration_type(DETERMINISTIC):
        for batch_size in ((3,), (2,), (5,), (2, 3)):
            out = model(_batch(cfg, batch_size))
            assert out.get(keys.RISK_LOGIT).shape == (*batch_size, cfg.max_objects)


@pytest.mark.slow
def test_inductor_compiled_forward_equals_eager():
    # The real compiler (inductor: generated C++ kernels); about a minute or two to compile on a CPU.
    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg).eval()
    compiled = copy.deepcopy(model)
    compiled.compile()
    td = _with_nan_padding(_batch(cfg))
    model.check.check_finite = False
    with torch.no_grad(), set_exploration_type(DETERMINISTIC):
        expected = _outputs(model(td.clone()))
        actual = _outputs(compiled(td.clone()))
        again = _outputs(compiled(_with_nan_padding(_batch(cfg, seed=1))))
        reference = _outputs(model(_with_nan_padding(_batch(cfg, seed=1))))
    _assert_outputs_close(actual, expected, atol=1e-4, rtol=1e-4)
    _assert_outputs_close(again, reference, atol=1e-4, rtol=1e-4)


@pytest.mark.slow
def test_compiled_train_step_has_eager_gradients():
    # AOTAutograd's joint forward/backward graph (aot_eager: no codegen, to keep the test short). Eval
    # mode: the loss then runs the model on the means (in training mode it samples), with gradients.
    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg).eval()
    compiled = copy.deepcopy(model)
    compiled.compile(backend="aot_eager")
    td = _batch(cfg)
    grads = []
    for net in (model, compiled):
        out = RiskWorldLoss.from_config(net, cfg)(td.clone())
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        grads.append({n: p.grad for n, p in net.named_parameters()})
    for name, grad in grads[0].items():
        other = grads[1][name]
        if grad is None:
            assert other is None or not other.any(), name
        else:
            torch.testing.assert_close(other, grad, atol=1e-5, rtol=1e-4)
