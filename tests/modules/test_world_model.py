import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import ABLATIONS, RiskWorldConfig, keys, make_dummy_batch, make_riskworld

PRED_SHAPES = {  # key -> trailing shape after [*B, N], with H/Z/D from the config
    keys.RISK_LOGIT: lambda c: (),
    keys.PRED_XY: lambda c: (c.horizon, 2),
    keys.PRED_DIST: lambda c: (c.horizon,),
    keys.CURVE_LOGIT: lambda c: (c.horizon,),
    keys.MIN_DIST: lambda c: (),
    keys.TTR: lambda c: (),
    keys.OBJECT_TOKEN: lambda c: (c.hidden_dim,),
    keys.BELIEF: lambda c: (c.horizon, c.belief_dim),
    keys.STATE: lambda c: (c.horizon, c.state_dim),
    keys.PRIOR_MEAN: lambda c: (c.state_dim,),
    keys.PRIOR_STD: lambda c: (c.state_dim,),
    keys.POSTERIOR_MEAN: lambda c: (c.state_dim,),
    keys.POSTERIOR_STD: lambda c: (c.state_dim,),
}
OUTPUT_KEYS = list(PRED_SHAPES)


def outputs(td):
    return {key: td.get(key) for key in OUTPUT_KEYS if key in td.keys(include_nested=True)}


@pytest.mark.parametrize("batch_size", [[3], [2, 3]])
def test_writes_every_key_with_documented_shape(cfg, batch_size, generator):
    td = make_dummy_batch(cfg, batch_size, num_objects=5, generator=generator)
    out = make_riskworld(cfg).eval()(td)
    for key, trailing in PRED_SHAPES.items():
        assert out.get(key).shape == (*batch_size, 5, *trailing(cfg)), key
    assert out.get(keys.OBJECT_MASK).shape == (*batch_size, 5)


def test_model_reads_no_target(cfg):
    for name in ABLATIONS:
        model = make_riskworld(cfg.ablate(name))
        assert not set(map(tuple, map(_as_tuple, model.in_keys))) & set(keys.TARGET_KEYS)
        assert all(_as_tuple(k)[0] != keys.TARGET for k in model.in_keys)


def _as_tuple(key):
    return key if isinstance(key, tuple) else (key,)


def test_causality_targets_change_nothing(cfg, batch):
    model = make_riskworld(cfg).eval()
    reference = outputs(model(batch.clone()))
    corrupted = batch.clone()
    for key in keys.TARGET_KEYS:
        value = corrupted.get(key)
        corrupted.set(
            key, torch.rand_like(value.float()).to(value.dtype) if value.dtype != torch.bool else ~value
        )
    changed = outputs(model(corrupted))
    stripped = outputs(model(batch.clone().exclude(keys.TARGET)))
    for key, value in reference.items():
        torch.testing.assert_close(changed[key], value, equal_nan=True)
        torch.testing.assert_close(stripped[key], value, equal_nan=True)


def _valid_outputs(td):
    mask = td.get(keys.OBJECT_MASK)
    return {key: value[mask] for key, value in outputs(td).items()}


def test_padded_values_change_no_valid_output(cfg, batch):
    model = make_riskworld(cfg).eval()
    reference = _valid_outputs(model(batch.clone()))
    garbage = batch.clone()
    pad = ~garbage.get(keys.OBJECT_MASK)
    for key in (keys.OBJECT_STATE, keys.OBJECT_HISTORY, keys.OBJECT_FEATURE, keys.OBJECT_BOX):
        value = garbage.get(key)
        value[pad] = float("nan")
        garbage.set(key, value)
    history_mask = garbage.get(keys.OBJECT_HISTORY_MASK)
    history_mask[pad] = True  # padded candidates claim observed frames: still ignored
    garbage.set(keys.OBJECT_HISTORY_MASK, history_mask)
    for key, value in _valid_outputs(model(garbage)).items():
        torch.testing.assert_close(value, reference[key], equal_nan=True)


def test_adding_padded_candidates_changes_nothing(cfg, generator):
    td = make_dummy_batch(cfg, [3], num_objects=5, generator=generator)
    model = make_riskworld(cfg).eval()
    reference = _valid_outputs(model(td.clone()))
    wide = TensorDict({}, batch_size=[3])
    for key in td.keys(include_nested=True, leaves_only=True):
        value = td.get(key)
        if value.ndim >= 2 and value.shape[1] == 5 and key[0] in (keys.OBJECTS, keys.FEATURES, keys.TARGET):
            padding = torch.randn(3, 3, *value.shape[2:]).to(value.dtype)
            if key == keys.OBJECT_MASK:
                padding = torch.zeros_like(padding)
            value = torch.cat((value, padding), dim=1)
        wide.set(key, value)
    for key, value in _valid_outputs(model(wide)).items():
        torch.testing.assert_close(value, reference[key], equal_nan=True)


def test_permuting_candidates_permutes_outputs(cfg, batch):
    torch.manual_seed(0)
    model = make_riskworld(cfg).eval()
    reference = outputs(model(batch.clone()))
    perm = torch.randperm(batch.get(keys.OBJECT_MASK).shape[-1])
    permuted = batch.clone()
    for key in permuted.keys(include_nested=True, leaves_only=True):
        value = permuted.get(key)
        if key[0] in (keys.OBJECTS, keys.TARGET) or key == keys.OBJECT_FEATURE:
            permuted.set(key, value[:, perm])
    for key, value in outputs(model(permuted)).items():
        torch.testing.assert_close(value, reference[key][:, perm], equal_nan=True, atol=1e-4, rtol=1e-4)


def test_eval_is_deterministic_train_samples(cfg, batch):
    model = make_riskworld(cfg)
    model.eval()
    a, b = outputs(model(batch.clone())), outputs(model(batch.clone()))
    for key in a:
        torch.testing.assert_close(a[key], b[key], equal_nan=True)
    model.train()
    a, b = outputs(model(batch.clone())), outputs(model(batch.clone()))
    assert not torch.allclose(a[keys.BELIEF], b[keys.BELIEF])
    torch.testing.assert_close(
        a[keys.POSTERIOR_MEAN], b[keys.POSTERIOR_MEAN]
    )  # k = 0 distribution: no sample


@pytest.mark.parametrize("mode", [ExplorationType.DETERMINISTIC, ExplorationType.MEAN])
def test_under_a_deterministic_exploration_type_two_forwards_are_identical(cfg, batch, mode):
    model = make_riskworld(cfg).train()  # training mode alone would sample
    with torch.no_grad(), set_exploration_type(mode):
        a, b = outputs(model(batch.clone())), outputs(model(batch.clone()))
    with torch.no_grad():
        reference = outputs(model.eval()(batch.clone()))
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True)
        torch.testing.assert_close(a[key], reference[key], equal_nan=True)


def test_under_random_exploration_the_future_is_sampled_even_in_eval_mode(cfg, batch):
    model = make_riskworld(cfg).eval()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        a, b = outputs(model(batch.clone())), outputs(model(batch.clone()))
    assert not torch.allclose(a[keys.BELIEF], b[keys.BELIEF])
    assert not torch.allclose(a[keys.RISK_LOGIT], b[keys.RISK_LOGIT])
    torch.testing.assert_close(a[keys.POSTERIOR_MEAN], b[keys.POSTERIOR_MEAN])


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_every_ablation_runs(cfg, batch, name):
    ablated = cfg.ablate(name)
    model = make_riskworld(ablated).eval()
    td = batch.clone()
    if not ablated.use_world_features:
        td = td.exclude(keys.FEATURES)  # not read, so not needed
    elif not ablated.use_object_visual_token:
        td = td.exclude(keys.OBJECT_FEATURE)
    out = model(td)
    assert out.get(keys.RISK_LOGIT).shape == batch.get(keys.OBJECT_MASK).shape
    wrote_distributions = keys.PRIOR_MEAN in out.keys(include_nested=True)
    assert wrote_distributions == (ablated.rollout == "rssm")


def test_visual_features_are_read_only_when_enabled(cfg, batch):
    model = make_riskworld(cfg).eval()
    changed = batch.clone()
    changed.set(keys.OBJECT_FEATURE, torch.randn_like(changed.get(keys.OBJECT_FEATURE)))
    assert not torch.allclose(model(batch.clone()).get(keys.RISK_LOGIT), model(changed).get(keys.RISK_LOGIT))
    blind = make_riskworld(cfg.ablate("no_object_visual_token")).eval()
    torch.testing.assert_close(blind(batch.clone()).get(keys.RISK_LOGIT), blind(changed).get(keys.RISK_LOGIT))
    assert keys.SCENE_FEATURE in blind.in_keys and keys.OBJECT_FEATURE not in blind.in_keys
    no_world = make_riskworld(cfg.ablate("no_world_features"))
    assert not any(_as_tuple(k)[0] == keys.FEATURES for k in no_world.in_keys)


def test_all_masked_batch_is_finite(cfg, batch):
    td = batch.clone()
    td.set(keys.OBJECT_MASK, torch.zeros_like(td.get(keys.OBJECT_MASK)))
    out = make_riskworld(cfg).eval()(td)
    for key, value in outputs(out).items():
        if key != keys.TTR:
            assert torch.isfinite(value).all(), key
    assert torch.isnan(out.get(keys.TTR)).all()


def test_the_risk_logit_reaches_every_weight_of_the_tiny_preset(cfg, generator):
    # A batch-4 forward/backward: the risk logit's gradient is finite and reaches every weight but the
    # per-step decoder's (StepHead: positions, distance and risk curve per rollout step; r does not read it).
    model = make_riskworld(cfg)
    out = model(make_dummy_batch(cfg, 4, generator=generator))
    out.get(keys.RISK_LOGIT).sum().backward()
    grads = {name: p.grad for name, p in model.named_parameters() if ".module.step." not in name}
    assert grads and all(
        g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads.values()
    )


# --- clear errors ----------------------------------------------------------------------------


def test_wrong_feature_width(cfg, batch):
    td = batch.clone()
    td.set(keys.OBJECT_STATE, torch.zeros(3, cfg.max_objects, 5))
    with pytest.raises(ValueError, match=r"'objects', 'state'.*expected"):
        make_riskworld(cfg)(td)


def test_mismatched_candidates_between_keys(cfg, batch):
    td = batch.clone()
    td.set(keys.OBJECT_HISTORY, td.get(keys.OBJECT_HISTORY)[:, :-1])
    with pytest.raises(ValueError, match="N=8 from"):
        make_riskworld(cfg)(td)


def test_wrong_history_length(cfg, batch):
    td = batch.clone()
    td.set(keys.EGO_HISTORY, td.get(keys.EGO_HISTORY)[:, 1:])
    with pytest.raises(ValueError, match=r"'ego', 'history'"):
        make_riskworld(cfg)(td)


def test_too_many_candidates(cfg, generator):
    td = make_dummy_batch(cfg, [2], num_objects=cfg.max_objects + 1, generator=generator)
    with pytest.raises(ValueError, match="exceeds the configured maximum"):
        make_riskworld(cfg)(td)


def test_nan_in_valid_input_raises_and_check_can_be_disabled(cfg, batch):
    td = batch.clone()
    state = td.get(keys.OBJECT_STATE)
    state[0, 0, 0] = math.nan  # candidate 0 is always valid
    with pytest.raises(ValueError, match="NaN"):
        make_riskworld(cfg)(td.clone())
    out = make_riskworld(cfg.replace(check_finite=False))(td.clone())
    assert torch.isnan(out.get(keys.RISK_LOGIT)[0]).any()


def test_nan_in_scene_feature_raises(cfg, batch):
    td = batch.clone()
    td.get(keys.SCENE_FEATURE)[1, 0] = math.inf
    with pytest.raises(ValueError, match="'features', 'scene'"):
        make_riskworld(cfg)(td)


def test_missing_key_and_wrong_mask_dtype(cfg, batch):
    with pytest.raises(KeyError, match="missing"):
        make_riskworld(cfg)(batch.clone().exclude(keys.EGO_HISTORY_MASK))
    td = batch.clone()
    td.set(keys.OBJECT_MASK, td.get(keys.OBJECT_MASK).float())
    with pytest.raises(TypeError, match="bool"):
        make_riskworld(cfg)(td)


def test_config_feature_dims_must_match_schema():
    with pytest.raises(ValueError, match="object_feature_dim"):
        make_riskworld(RiskWorldConfig.tiny(object_feature_dim=10))


def test_action_conditioned_model_reads_the_future_action():
    cfg = RiskWorldConfig.tiny(action_dim=2, use_world_features=False)
    model = make_riskworld(cfg).eval()
    assert keys.EGO_FUTURE_ACTION in model.in_keys
    td = make_dummy_batch(cfg, batch_size=[3], generator=torch.Generator().manual_seed(0))
    td.set(keys.EGO_FUTURE_ACTION, torch.zeros(3, cfg.horizon, 2))
    first = model(td.clone()).get(keys.PRED_DIST)
    td.set(keys.EGO_FUTURE_ACTION, torch.ones(3, cfg.horizon, 2))
    second = model(td.clone()).get(keys.PRED_DIST)
    mask = td.get(keys.OBJECT_MASK)
    assert not torch.allclose(first[mask], second[mask])
    with pytest.raises(ValueError, match="recurrent rollout"):
        RiskWorldConfig.tiny(action_dim=2, rollout="none")


def _parameter_count(module):
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("preset", ["tiny", "paper"])
@pytest.mark.parametrize("action_dim", [0, 2])
def test_deterministic_gru_is_parameter_matched(preset, action_dim):
    # Matched to 0.1 % (in fact within one unit of the prior/posterior hidden width: < 0.01 % here).
    cfg = getattr(RiskWorldConfig, preset)(action_dim=action_dim)
    full = _parameter_count(make_riskworld(cfg))
    gru = _parameter_count(make_riskworld(cfg.ablate("deterministic_gru")))
    assert abs(full - gru) <= 1e-3 * full, (full, gru)
    assert abs(full - gru) < 2 * cfg.belief_dim + cfg.hidden_dim + cfg.state_dim + cfg.action_dim, (full, gru)


def test_matched_hidden_dims_closed_form():
    from torchrl_riskworld.modules import MLP, matched_hidden_dims

    # tiny widths: stochastic prior 33 * 32 + 2 * 32 + 33 * 16 = 1648, posterior 2672 (4320 in all);
    # deterministic 43 w + 8 and 75 w + 8: (39, 35) gives 1685 + 2633 = 4318, the nearest total.
    assert matched_hidden_dims(in_dims=(32, 64), hidden_dim=32, state_dim=8) == (39, 35)
    stochastic = MLP(in_dim=32, hidden_dim=32, out_dim=16), MLP(in_dim=64, hidden_dim=32, out_dim=16)
    deterministic = MLP(in_dim=32, hidden_dim=39, out_dim=8), MLP(in_dim=64, hidden_dim=35, out_dim=8)
    assert sum(map(_parameter_count, stochastic)) - sum(map(_parameter_count, deterministic)) == 2


def test_deterministic_gru_trains_without_kl(cfg, batch):
    from torchrl_riskworld import RiskWorldLoss

    ablated = cfg.ablate("deterministic_gru")
    model = make_riskworld(ablated).train()
    loss_module = RiskWorldLoss.from_config(model, ablated)
    losses = loss_module(batch.clone())
    assert loss_module.beta_kl == 0 and float(losses["loss_kl"].detach()) == 0.0 and "kl" not in losses.keys()
    sum(value for name, value in losses.items() if name.startswith("loss_")).backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    prior = model.rollout.module.prior
    assert not prior.stochastic and prior.net.out_dim == ablated.state_dim


def without_candidates(td):
    """``td`` with N = 0: every ("objects", ...), ("target", ...) and ("features", "objects") entry cut to no
    candidate."""
    td = td.clone()
    B = list(td.batch_size)
    for group in (keys.OBJECTS, keys.TARGET):
        td.set(
            group,
            td.get(group).apply(
                lambda x: x[..., :0, *([slice(None)] * (x.ndim - len(B) - 1))], batch_size=[*B, 0]
            ),
        )
    if keys.OBJECT_FEATURE in td.keys(include_nested=True):
        td.set(keys.OBJECT_FEATURE, td.get(keys.OBJECT_FEATURE)[..., :0, :])
    return td


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_no_candidate_and_an_empty_batch_give_empty_outputs(cfg, generator, name):
    variant = cfg.ablate(name)
    model = make_riskworld(variant).eval()
    batch = make_dummy_batch(variant, [3], num_objects=2, generator=generator)
    for td, (B, N) in (
        (without_candidates(batch), (3, 0)),
        (batch[:0], (0, 2)),
        (without_candidates(batch)[:0], (0, 0)),
    ):
        out = model(td.clone())
        for key, value in outputs(out).items():
            assert value.shape == (B, N, *PRED_SHAPES[key](variant)), (key, value.shape)
            assert value.numel() == 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16])
def test_inputs_of_another_float_dtype_are_refused_naming_the_key(cfg, batch, dtype):
    cast = batch.apply(lambda x: x.to(dtype) if x.is_floating_point() else x)
    with pytest.raises(
        TypeError, match=rf"\('objects', 'state'\) is {dtype} but the model computes in torch.float32"
    ):
        make_riskworld(cfg)(cast)
    half = batch.clone()
    half.set(keys.EGO_HISTORY, half.get(keys.EGO_HISTORY).to(dtype))  # one key is enough
    with pytest.raises(TypeError, match=r"\('ego', 'history'\)"):
        make_riskworld(cfg)(half)
    if dtype == torch.float64:  # a model converted to float64 takes float64 inputs
        assert make_riskworld(cfg).double().eval()(cast).get(keys.RISK_LOGIT).dtype == torch.float64
