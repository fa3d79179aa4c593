import math

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import RiskWorldConfig, RiskWorldLoss, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.objectives.riskworld import balanced_bce_with_logits, gaussian_kl
from torchrl_riskworld.testing import randomize_residual

LOSS_KEYS = {"loss_obj", "loss_curve", "loss_xy", "loss_dist", "loss_min", "loss_kl"}
WEIGHTS = {
    "loss_obj": "lambda_obj",
    "loss_curve": "lambda_curve",
    "loss_xy": "lambda_xy",
    "loss_dist": "lambda_dist",
    "loss_min": "lambda_min",
    "loss_kl": "beta_kl",
}


def total(out):
    return sum(value for key, value in out.items() if key.startswith("loss_"))


def make_loss(cfg, **kwargs):
    torch.manual_seed(0)
    return RiskWorldLoss(make_riskworld(cfg), **kwargs)


def test_output_keys_and_finiteness(cfg, batch):
    out = make_loss(cfg)(batch)
    assert {k for k in out.keys() if k.startswith("loss_")} == LOSS_KEYS
    assert {"kl", "aux_scale", "xy_error", "positive_fraction", "num_objects"} <= set(out.keys())
    for key, value in out.items():
        assert value.shape == () and torch.isfinite(value), key
    for key in LOSS_KEYS:
        assert out[key] > 0, key
    assert out["num_objects"] == batch.get(keys.OBJECT_MASK).sum()


def test_loss_leaves_input_untouched(cfg, batch):
    before = set(batch.keys(include_nested=True, leaves_only=True))
    make_loss(cfg)(batch)
    assert set(batch.keys(include_nested=True, leaves_only=True)) == before


def test_terms_are_weighted(cfg, batch):
    unit = {name: 1.0 for name in WEIGHTS.values()}
    base = make_loss(cfg, **unit).eval()(batch)
    doubled = make_loss(cfg, **{name: 2.0 for name in WEIGHTS.values()}).eval()(batch)
    for key in LOSS_KEYS:
        torch.testing.assert_close(doubled[key], 2 * base[key])


@pytest.mark.parametrize("term", sorted(LOSS_KEYS))
def test_weight_zero_gives_zero_and_reads_nothing(cfg, batch, term):
    loss = make_loss(cfg, **{WEIGHTS[term]: 0.0})
    td = batch.clone()
    unread = {
        "loss_obj": [keys.TARGET_RISK],
        "loss_curve": [keys.TARGET_CURVE],
        "loss_xy": [keys.TARGET_XY],
        "loss_kl": [],
    }.get(term, [])
    for key in unread:
        del td[key]
    out = loss(td)
    assert out[term] == 0
    assert all(out[other] > 0 for other in LOSS_KEYS - {term})


def _grads(model, out, term):
    model.zero_grad()
    out[term].backward(retain_graph=True)
    return {name: p.grad for name, p in model.named_parameters()}


def test_gradients_reach_what_each_term_should(cfg, batch):
    model = make_riskworld(cfg)
    if cfg.position_decoding == "kinematic":
        # The residual rows start at zero: then the position terms train those rows only (their gradient
        # reaches no layer below); one step later they reach the whole network. Start from non-zero rows.
        last = model.heads.module.step.net.net[-1]
        out = RiskWorldLoss(model)(batch)
        out["loss_xy"].backward()
        assert last.weight.grad[:2].abs().sum() > 0
        model.zero_grad()
        randomize_residual(model)
    out = RiskWorldLoss(model)(batch)
    total(out).backward(retain_graph=True)
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name

    def reached(grads, prefix):
        return any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith(prefix))

    encoder, rollout, heads = "module.1.", "module.2.", "module.3."
    obj = _grads(model, out, "loss_obj")
    assert reached(obj, encoder) and reached(obj, rollout) and reached(obj, heads + "module.pool")
    assert not reached(obj, heads + "module.step")
    for term in ("loss_xy", "loss_dist", "loss_min", "loss_curve"):
        grads = _grads(model, out, term)
        assert reached(grads, heads + "module.step") and reached(grads, encoder), term
        assert not reached(grads, heads + "module.pool"), term
    kl = _grads(model, out, "loss_kl")
    assert reached(kl, rollout + "module.prior") and reached(kl, rollout + "module.posterior")
    assert reached(kl, encoder) and not reached(kl, heads)


def test_set_keys_renames(cfg, batch):
    loss = make_loss(cfg)
    reference = loss(batch)
    td = batch.clone()
    td.set(("labels", "y"), td.get(keys.TARGET_RISK))
    td.set(("labels", "valid_future"), td.get(keys.FUTURE_MASK))
    del td[keys.TARGET_RISK]
    del td[keys.FUTURE_MASK]
    with pytest.raises(KeyError):
        loss(td)
    loss.set_keys(target_risk=("labels", "y"), future_mask=("labels", "valid_future"))
    renamed = loss(td)
    for key in LOSS_KEYS - {"loss_kl"}:  # the KL term samples nothing but the model does in training
        assert torch.isfinite(renamed[key])
    loss.eval()
    torch.testing.assert_close(loss(td)["loss_obj"], make_loss(cfg).eval()(batch)["loss_obj"])
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(no_such_key="x")
    assert reference["loss_obj"] > 0


def test_aux_scale_and_warmup(cfg, batch):
    loss = make_loss(cfg).eval()
    full = loss(batch)
    loss.set_aux_scale(0.5)
    half = loss(batch)
    for key in ("loss_curve", "loss_xy", "loss_dist", "loss_min"):
        torch.testing.assert_close(half[key], 0.5 * full[key])
    for key in ("loss_obj", "loss_kl"):
        torch.testing.assert_close(half[key], full[key])
    assert half["aux_scale"] == 0.5
    with pytest.raises(ValueError):
        loss.set_aux_scale(1.5)
    assert [RiskWorldLoss.warmup_scale(s, 4) for s in (0, 2, 4, 9)] == [0.0, 0.5, 1.0, 1.0]
    assert RiskWorldLoss.warmup_scale(0, 0) == 1.0


def test_from_config_follows_ablations():
    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg)
    loss = RiskWorldLoss.from_config(model, cfg)
    assert loss.lambda_curve == pytest.approx(0.2) and loss.beta_kl == pytest.approx(1e-3)
    no_future = RiskWorldLoss.from_config(model, cfg.ablate("no_future_supervision"))
    assert no_future.lambda_xy == no_future.lambda_dist == no_future.lambda_min == no_future.lambda_curve == 0
    assert no_future.lambda_obj == 1
    for name in ("deterministic_gru", "no_future_rollout"):
        ablated = cfg.ablate(name)
        assert RiskWorldLoss.from_config(make_riskworld(ablated), ablated).beta_kl == 0


@pytest.mark.parametrize("name", ["deterministic_gru", "no_future_rollout", "no_future_supervision"])
def test_ablated_models_train(name, generator):
    cfg = RiskWorldConfig.tiny().ablate(name)
    model = make_riskworld(cfg)
    out = RiskWorldLoss.from_config(model, cfg)(make_dummy_batch(cfg, 4, generator=generator))
    total(out).backward()
    assert all(torch.isfinite(v) for v in out.values())


def test_all_masked_batch(cfg, batch):
    td = batch.clone()
    td.set(keys.OBJECT_MASK, torch.zeros_like(td.get(keys.OBJECT_MASK)))
    out = make_loss(cfg)(td)
    assert all(out[k] == 0 for k in LOSS_KEYS)
    total(out).backward()  # still differentiable


def test_no_candidate_and_an_empty_batch_give_zero_losses(cfg, generator):
    from tests.modules.test_world_model import without_candidates

    batch = make_dummy_batch(cfg, [3], num_objects=2, generator=generator)
    for td in (without_candidates(batch), batch[:0]):
        out = make_loss(cfg)(td)
        assert all(out[k] == 0 for k in LOSS_KEYS), {k: out[k] for k in LOSS_KEYS}


def test_negative_weight_rejected(cfg):
    with pytest.raises(ValueError, match="lambda_xy"):
        make_loss(cfg, lambda_xy=-1.0)


# --- the pieces, in closed form --------------------------------------------------------------


def test_balanced_bce_closed_form():
    logits = torch.tensor([2.0, -1.0, 0.5, 3.0, 9.0])
    targets = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0])
    mask = torch.tensor([True, True, True, True, False])
    pos = F.softplus(-logits[0])
    neg = (F.softplus(logits[1]) + F.softplus(logits[2]) + F.softplus(logits[3])) / 3
    torch.testing.assert_close(balanced_bce_with_logits(logits, targets, mask), 0.5 * pos + 0.5 * neg)


def test_balanced_bce_one_class_and_empty():
    logits = torch.tensor([0.3, -0.2])
    no_pos = balanced_bce_with_logits(logits, torch.zeros(2), torch.ones(2, dtype=torch.bool))
    torch.testing.assert_close(no_pos, F.softplus(logits).mean())
    empty = balanced_bce_with_logits(logits, torch.ones(2), torch.zeros(2, dtype=torch.bool))
    assert empty == 0


def test_balanced_bce_soft_targets():
    logits = torch.tensor([1.0, -1.0])
    targets = torch.tensor([0.25, 0.0])
    mask = torch.ones(2, dtype=torch.bool)
    pos = 0.25 * F.softplus(-logits[0]) / 0.25
    neg = (0.75 * F.softplus(logits[0]) + F.softplus(logits[1])) / 1.75
    torch.testing.assert_close(balanced_bce_with_logits(logits, targets, mask), 0.5 * pos + 0.5 * neg)


def test_gaussian_kl_matches_torch():
    mq, sq, mp, sp = torch.randn(4, 3), torch.rand(4, 3) + 0.1, torch.randn(4, 3), torch.rand(4, 3) + 0.1
    expected = torch.distributions.kl_divergence(
        torch.distributions.Normal(mq, sq), torch.distributions.Normal(mp, sp)
    )
    torch.testing.assert_close(gaussian_kl(mq, sq, mp, sp), expected.sum(-1))
    assert gaussian_kl(mq, sq, mq, sq).abs().max() < 1e-6


class _FixedDistributions(torch.nn.Module):
    # A stand-in model: the risk logit and a hand-built k = 0 prior and posterior, whatever the input.
    def __init__(self, posterior, prior):
        super().__init__()
        self.posterior, self.prior = posterior, prior

    def forward(self, td):
        B, N = td.get(keys.OBJECT_MASK).shape
        td.set(keys.RISK_LOGIT, torch.zeros(B, N))
        for key, value in zip(
            (keys.POSTERIOR_MEAN, keys.POSTERIOR_STD, keys.PRIOR_MEAN, keys.PRIOR_STD),
            (*self.posterior, *self.prior),
            strict=True,
        ):
            td.set(key, value.expand(B, N, -1))
        return td


def test_loss_kl_is_posterior_to_prior_on_a_hand_built_pair():
    # KL[q || p] is not symmetric: q = N(1, 0.5²), p = N(0, 2²) on one dimension, N(0, 1) against itself
    # on the other. Swapping prior and posterior gives another value, so the direction is pinned.
    q = (torch.tensor([1.0, 0.0]), torch.tensor([0.5, 1.0]))
    p = (torch.tensor([0.0, 0.0]), torch.tensor([2.0, 1.0]))
    loss = RiskWorldLoss(
        _FixedDistributions(q, p),
        lambda_obj=0.0,
        lambda_curve=0.0,
        lambda_xy=0.0,
        lambda_dist=0.0,
        lambda_min=0.0,
        beta_kl=1.0,
    )
    td = TensorDict({keys.OBJECT_MASK: torch.tensor([[True, True, False]])}, batch_size=[1])
    out = loss(td)
    Normal = torch.distributions.Normal
    expected = torch.distributions.kl_divergence(Normal(*q), Normal(*p)).sum()
    reverse = torch.distributions.kl_divergence(Normal(*p), Normal(*q)).sum()
    # closed form of the first dimension: log(2 / 0.5) + (0.25 + 1) / (2 · 4) - 1/2
    assert expected.item() == pytest.approx(math.log(4.0) + 1.25 / 8 - 0.5)
    assert abs(expected - reverse) > 1.0
    torch.testing.assert_close(out["kl"], expected)
    torch.testing.assert_close(out["loss_kl"], expected)


def test_min_distance_uses_valid_steps_only(cfg, batch):
    # Corrupting the target distance at invalid steps must not change any loss.
    loss = make_loss(cfg).eval()
    reference = loss(batch)
    td = batch.clone()
    dist = td.get(keys.TARGET_DIST)
    dist[~td.get(keys.FUTURE_MASK)] = -math.inf
    xy = td.get(keys.TARGET_XY)
    xy[~td.get(keys.FUTURE_MASK)] = math.nan
    out = loss(td)
    for key in LOSS_KEYS:
        torch.testing.assert_close(out[key], reference[key])
    total(out).backward()
    assert all(torch.isfinite(p.grad).all() for p in loss.model.parameters() if p.grad is not None)


# TorchRL's conventions: (losses, model tensordict) on request, declared in_keys / out_keys, exploration
# types.


def test_return_model_output_gives_the_losses_and_the_models_tensordict(cfg, batch):
    loss = make_loss(cfg).eval()
    plain = loss(batch)
    loss.return_model_output = True
    losses, model_td = loss(batch)
    assert isinstance(plain, TensorDict) and set(losses.keys()) == set(plain.keys())
    for key in plain.keys():
        torch.testing.assert_close(losses[key], plain[key])
    predicted = loss.model(batch.clone())
    for key in (keys.RISK_LOGIT, keys.PRED_XY, keys.CURVE_LOGIT, keys.BELIEF):
        torch.testing.assert_close(model_td[key], predicted[key])
    assert not model_td[keys.RISK_LOGIT].requires_grad  # detached, as DreamerModelLoss's `.data`
    assert (model_td[keys.TARGET_RISK] == batch[keys.TARGET_RISK]).all()  # the input rides along
    assert losses["loss_obj"].requires_grad


def test_in_keys_are_what_forward_reads(cfg, batch):
    loss = make_loss(cfg)
    assert set(loss.model.in_keys) <= set(loss.in_keys)
    targets = {keys.TARGET_RISK, keys.TARGET_CURVE, keys.TARGET_XY, keys.TARGET_DIST, keys.FUTURE_MASK}
    assert targets <= set(loss.in_keys)
    loss(batch.select(*loss.in_keys))  # nothing else is needed
    only_obj = make_loss(cfg, lambda_curve=0.0, lambda_xy=0.0, lambda_dist=0.0, lambda_min=0.0)
    assert not (targets - {keys.TARGET_RISK}) & set(only_obj.in_keys)
    only_obj(batch.select(*only_obj.in_keys))


def test_set_keys_renames_the_in_keys(cfg, batch):
    loss = make_loss(cfg)
    loss.set_keys(target_risk=("labels", "risk"))
    assert ("labels", "risk") in loss.in_keys and keys.TARGET_RISK not in loss.in_keys
    td = batch.clone()
    td["labels", "risk"] = td.pop(keys.TARGET_RISK)
    loss(td)


@pytest.mark.parametrize("weights", [{}, {"beta_kl": 0.0, "lambda_xy": 0.0, "lambda_obj": 0.0}])
def test_out_keys_are_the_keys_of_the_loss_tensordict(cfg, batch, weights):
    loss = make_loss(cfg, **weights)
    assert sorted(loss(batch).keys()) == sorted(loss.out_keys)


def test_training_mode_samples_and_eval_mode_does_not_whatever_the_surrounding_exploration_type(cfg, batch):
    loss = make_loss(cfg, lambda_obj=0.0, lambda_curve=0.0, lambda_dist=0.0, lambda_min=0.0, beta_kl=0.0)
    loss.return_model_output = True
    for outer in (None, ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
        with set_exploration_type(outer):
            loss.model.train()
            (_, a), (_, b) = loss(batch), loss(batch)
            assert not torch.allclose(a[keys.BELIEF], b[keys.BELIEF]), outer  # z sampled, as the paper trains
            loss.model.eval()
            (_, a), (_, b) = loss(batch), loss(batch)
            assert torch.equal(a[keys.BELIEF], b[keys.BELIEF]), outer


def test_the_loss_compiles_as_one_graph_on_the_dense_path(cfg, batch):
    # Which terms run is a Python decision made at construction: no branch on a weight buffer in forward.
    torch._dynamo.reset()
    try:
        loss = RiskWorldLoss.from_config(make_riskworld(cfg).set_dense(True), cfg)
        explanation = torch._dynamo.explain(loss)(batch.clone())
        assert explanation.graph_break_count == 0, [str(b.reason) for b in explanation.break_reasons]
        assert explanation.graph_count == 1
    finally:
        torch._dynamo.reset()


def test_terms_are_switched_at_construction(cfg, batch):
    loss = RiskWorldLoss(make_riskworld(cfg), lambda_xy=0.0)
    assert not loss.term_on("lambda_xy") and loss.term_on("lambda_obj")
    loss.lambda_obj.fill_(0.5)  # a later weight rescales its term, it does not switch terms
    out = loss(batch.clone())
    assert float(out["loss_xy"].detach()) == 0.0 and "xy_error" not in out.keys()
    assert loss.term_on("lambda_obj")


def test_make_value_estimator_says_this_loss_has_none(cfg):
    loss = RiskWorldLoss.from_config(make_riskworld(cfg), cfg)
    with pytest.raises(NotImplementedError, match="no value estimator"):
        loss.make_value_estimator()
    with pytest.raises(NotImplementedError, match="no value estimator"):
        _ = loss.value_estimator
