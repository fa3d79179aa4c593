"""Checkpoints never hold non-finite weights, and a stored η or config that cannot be right is refused."""

import math

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, make_riskworld
from torchrl_riskworld.checkpoint import (
    CheckpointError,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
)


@pytest.fixture
def cfg():
    return RiskWorldConfig.tiny()


def _save(path, model, cfg, threshold=0.4, optimizer=None):
    return save_checkpoint(
        path,
        model=model,
        optimizer=optimizer,
        config=cfg,
        epoch=1,
        step=3,
        best_metric=0.5,
        threshold=threshold,
        data_hash="abc",
    )


def _edited(path, tmp_path, edit):
    payload = load_checkpoint(path)
    edit(payload)
    edited = tmp_path / "edited.pt"
    torch.save(payload, edited)
    return edited


def test_non_finite_weights_or_optimizer_state_are_not_written(tmp_path, cfg):
    model = make_riskworld(cfg)
    with torch.no_grad():
        model.heads.module.pool.net.net[-1].bias.fill_(math.nan)
    with pytest.raises(
        CheckpointError, match=r"ckpt.pt: not written, non-finite values in \['module.3.module.pool"
    ):
        _save(tmp_path / "ckpt.pt", model, cfg)
    assert not (tmp_path / "ckpt.pt").exists() and not list(tmp_path.iterdir())
    model = make_riskworld(cfg)
    optimizer = torch.optim.AdamW(model.parameters())
    optimizer.state[next(model.parameters())] = {"exp_avg": torch.tensor([math.inf])}
    with pytest.raises(CheckpointError, match=r"non-finite values in \['state.0.exp_avg'\]"):
        _save(tmp_path / "ckpt.pt", model, cfg, optimizer=optimizer)
    with pytest.raises(CheckpointError, match=r"threshold η=5.0 is not a finite number in \[0, 1\]"):
        _save(tmp_path / "ckpt.pt", make_riskworld(cfg), cfg, threshold=5.0)
    assert not (tmp_path / "ckpt.pt").exists()


@pytest.mark.parametrize("threshold", [5.0, -0.1, math.nan, math.inf, "0.5"])
def test_a_stored_threshold_outside_0_1_is_refused(tmp_path, cfg, threshold):
    path = _save(tmp_path / "ckpt.pt", make_riskworld(cfg), cfg)
    edited = _edited(path, tmp_path, lambda payload: payload.update(threshold=threshold))
    with pytest.raises(
        CheckpointError, match=r"edited.pt: threshold η=.* is not a finite number in \[0, 1\]"
    ):
        load_checkpoint(edited)
    assert model_from_checkpoint(path)[2] == 0.4  # the unedited one loads


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("horizon", 9, r"horizon=8 in the weights, 9 in this model"),
        ("max_objects", 16, r"max_objects=8 in the weights, 16 in this model"),
        ("history_len", 6, r"history_len=4 in the weights, 6 in this model"),
        (
            "hidden_dim",
            16,
            r"hidden_dim=32 in the weights, 16 in this model; .*\[32, 14\] in the weights, \[16, 14\]",
        ),
    ],
)
def test_a_config_that_does_not_fit_the_weights_is_refused(tmp_path, cfg, field, value, match):
    path = _save(tmp_path / "ckpt.pt", make_riskworld(cfg), cfg)
    edited = _edited(path, tmp_path, lambda payload: payload["config"].update({field: value}))
    with pytest.raises(
        CheckpointError, match=rf"edited.pt: the stored config does not fit the stored weights: {match}"
    ):
        model_from_checkpoint(edited)


def test_weights_of_other_sizes_do_not_load_into_a_model(cfg):
    with pytest.raises(
        RuntimeError, match="built for other sizes: horizon=8 in the weights, 12 in this model"
    ):
        make_riskworld(cfg.replace(horizon=12)).load_state_dict(make_riskworld(cfg).state_dict())
    legacy = {name: value for name, value in make_riskworld(cfg).state_dict().items() if name != "sizes"}
    make_riskworld(cfg).load_state_dict(legacy)  # written before the sizes were stored: loads unchecked
