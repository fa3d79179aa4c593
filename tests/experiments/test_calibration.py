import json

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from torchrl_riskworld.experiments import calibration
from torchrl_riskworld.experiments.calibration import (
    calibration_analysis,
    checkpoint_temperature,
    expected_calibration_error,
    fit_temperature,
    reliability_bins,
    store_temperature,
)


def _synthetic(n=200_000, seed=0):
    g = torch.Generator().manual_seed(seed)
    prob = torch.rand(n, generator=g)
    return prob, torch.bernoulli(prob, generator=g).bool()


def test_ece_of_a_calibrated_score_is_about_zero_and_of_a_miscalibrated_one_is_not():
    prob, label = _synthetic()
    assert expected_calibration_error(prob, label) < 0.005
    # The same labels scored over-confidently (logit × 3) and under-confidently (logit / 3).
    logit = torch.logit(prob.clamp(1e-6, 1 - 1e-6))
    assert expected_calibration_error(torch.sigmoid(3 * logit), label) > 0.1
    assert expected_calibration_error(torch.sigmoid(logit / 3), label) > 0.1
    # A constant score of 0.8 on half positives: |0.5 - 0.8| = 0.3.
    assert expected_calibration_error(torch.full((10,), 0.8), torch.arange(10) % 2 == 0) == pytest.approx(0.3)


def test_reliability_bins_closed_form():
    prob = torch.tensor([0.0, 0.24, 0.26, 0.5, 0.99, 1.0])
    label = torch.tensor([0, 1, 0, 1, 1, 1])
    bins = reliability_bins(prob, label, num_bins=4)
    assert bins["edges"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert bins["count"] == [2, 1, 1, 2]  # 1.0 falls in the last, closed bin
    assert bins["confidence"] == pytest.approx([0.12, 0.26, 0.5, 0.995])
    assert bins["frequency"] == [0.5, 0.0, 1.0, 1.0]
    empty = reliability_bins(torch.tensor([0.1]), torch.tensor([1]), num_bins=3)
    assert empty["count"] == [1, 0, 0] and empty["confidence"][1:] == [None, None]
    with pytest.raises(ValueError, match="alike"):
        reliability_bins(prob, label[:3])
    with pytest.raises(ValueError, match="finite"):
        reliability_bins(torch.tensor([float("nan")]), torch.tensor([1]))


def test_temperature_fit():
    g = torch.Generator().manual_seed(1)
    z = 1.5 * torch.randn(50_000, generator=g)
    label = torch.bernoulli(torch.sigmoid(z), generator=g)
    assert fit_temperature(z, label) == pytest.approx(1.0, abs=0.05)  # calibrated: nothing to fix
    assert fit_temperature(0.5 * z, label) == pytest.approx(0.5, rel=0.05)  # under-confident: T < 1
    assert fit_temperature(torch.zeros(0), torch.zeros(0)) == 1.0


def test_analysis_per_type_and_after_temperature():
    prob, label = _synthetic(20_000)
    logit = 4 * torch.logit(prob.clamp(1e-6, 1 - 1e-6))  # over-confident
    type_index = torch.arange(len(prob)) % 2  # interactive, collision
    out = calibration_analysis(
        logit, label, type_index, temperature=fit_temperature(logit, label), num_bins=10
    )
    assert set(out["groups"]) == {"all", "interactive", "collision"}
    everything = out["groups"]["all"]
    assert everything["candidates"] == 20_000 and everything["positives"] == int(label.sum())
    assert everything["after"]["ece"] < 0.02 < 0.1 < everything["before"]["ece"]
    assert everything["after"]["brier"] < everything["before"]["brier"]
    assert out["temperature"] == pytest.approx(4.0, rel=0.1)
    assert "after" not in calibration_analysis(logit, label, type_index)["groups"]["all"]


def test_temperature_is_stored_in_the_checkpoint(tmp_path):
    cfg = RiskWorldConfig.tiny()
    path = save_checkpoint(
        tmp_path / "best.pt",
        model=make_riskworld(cfg),
        optimizer=None,
        config=cfg,
        epoch=1,
        step=3,
        best_metric=0.5,
        threshold=0.4,
        data_hash="abc",
        extra={"val": {"f1": 0.5}},
    )
    assert checkpoint_temperature(path) == 1.0
    before = load_checkpoint(path)
    store_temperature(path, 1.7, {"split": "val"})
    after = load_checkpoint(path)
    assert checkpoint_temperature(path) == 1.7 and after["extra"]["temperature_fit"] == {"split": "val"}
    assert after["extra"]["val"] == {"f1": 0.5} and after["threshold"] == 0.4  # the rest is kept
    for name, value in before["model"].items():
        assert torch.equal(after["model"][name], value)
    model_from_checkpoint(path)  # still loads
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.pt"]  # no temporary file left
    with pytest.raises(ValueError, match="> 0"):
        store_temperature(path, 0.0)


@pytest.mark.slow
def test_cli_on_a_trained_checkpoint(rendered_dataset, trained_checkpoint, tmp_path, capsys):
    import shutil

    checkpoint = shutil.copy(trained_checkpoint, tmp_path / "best.pt")  # the shared checkpoint stays as it is
    out = tmp_path / "calibration"
    assert (
        calibration.main(
            [
                "--checkpoint",
                str(checkpoint),
                "--data",
                str(rendered_dataset),
                "--out",
                str(out),
                "--write-temperature",
                "--num-samples",
                "2",
                "--bins",
                "5",
                "--no-progress",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "ECE (T = 1)" in printed and "AUROC (spread)" in printed and "stored in the checkpoint" in printed
    results = json.loads((out / "calibration.json").read_text())
    assert (out / "reliability.png").is_file() and results["figures"]["reliability"] == "reliability.png"
    fit = results["temperature_fit"]
    assert fit["temperature"] > 0 and fit["val_nll_after"] <= fit["val_nll_before"] + 1e-9
    assert checkpoint_temperature(checkpoint) == pytest.approx(fit["temperature"])
    groups = results["calibration"]["groups"]
    assert set(groups) == {"all", *keys.SCENARIO_TYPES}
    assert groups["all"]["candidates"] == sum(groups[t]["candidates"] for t in keys.SCENARIO_TYPES)
    assert len(groups["all"]["before"]["bins"]["count"]) == 5
    uncertainty = results["uncertainty"]["groups"]["all"]
    assert uncertainty["candidates"] == groups["all"]["candidates"]
    assert uncertainty["auroc_spread"] is None or 0.0 <= uncertainty["auroc_spread"] <= 1.0


def test_cli_refuses_bad_input(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        calibration.main(["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(tmp_path)])
