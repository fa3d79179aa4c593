import dataclasses

import pytest

from torchrl_riskworld import ABLATIONS, RiskWorldConfig, keys


def test_paper_defaults():
    cfg = RiskWorldConfig.paper()
    assert (cfg.history_len, cfg.horizon, cfg.max_objects) == (16, 60, 64)
    assert (cfg.belief_dim, cfg.state_dim, cfg.num_heads) == (256, 64, 4)
    assert (cfg.lambda_obj, cfg.lambda_curve, cfg.lambda_xy, cfg.lambda_dist) == (1.0, 0.2, 0.05, 0.05)
    assert (cfg.lambda_min, cfg.beta_kl) == (0.02, 1e-3)
    assert (cfg.lr, cfg.batch_size, cfg.epochs, cfg.aux_warmup_epochs) == (1e-4, 64, 10, 2.0)
    assert cfg.frame_dt == 0.05 and cfg.threshold == 0.7
    assert cfg == RiskWorldConfig()


def test_feature_dims_match_schema():
    cfg = RiskWorldConfig()
    assert cfg.object_feature_dim == len(keys.OBJECT_STATE_FIELDS)
    assert cfg.ego_feature_dim == len(keys.EGO_STATE_FIELDS)


def test_tiny_is_small_and_overridable():
    tiny = RiskWorldConfig.tiny(horizon=5)
    assert tiny.horizon == 5 and tiny.hidden_dim <= 32 and tiny.max_objects <= 8


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        RiskWorldConfig().horizon = 3


@pytest.mark.parametrize(
    "field, value",
    [
        ("horizon", 0),
        ("hidden_dim", 30),
        ("rollout", "lstm"),
        ("ttr_threshold", 1.0),
        ("beta_kl", -1.0),
        ("frame_dt", 0.0),
        ("max_objects", 2.5),
    ],
)
def test_invalid_values_raise(field, value):
    with pytest.raises(ValueError, match=field if field != "hidden_dim" else "divisible"):
        RiskWorldConfig(**{field: value})


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablations(name):
    cfg = RiskWorldConfig.tiny().ablate(name)
    for field, value in ABLATIONS[name].items():
        assert getattr(cfg, field) == value


def test_six_ablations_of_the_paper():
    assert len([name for name in ABLATIONS if name != "full"]) == 6


def test_unknown_ablation():
    with pytest.raises(ValueError, match="unknown ablation"):
        RiskWorldConfig().ablate("no_such_thing")


def test_dict_round_trip():
    cfg = RiskWorldConfig.tiny(rollout="gru")
    assert RiskWorldConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        RiskWorldConfig.from_dict({**cfg.to_dict(), "bogus": 1})
