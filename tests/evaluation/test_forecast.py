"""The forecasting command (python -m torchrl_riskworld.evaluation.forecast) end to end on a tiny dataset."""

import json

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, make_riskworld
from torchrl_riskworld.checkpoint import dataset_hash, save_checkpoint
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.forecast import forecast_checkpoint, main
from torchrl_riskworld.testing import make_dummy_dataset


def _checkpoint(path, data, cfg):
    torch.manual_seed(0)
    return save_checkpoint(
        path,
        model=make_riskworld(cfg),
        optimizer=None,
        config=cfg,
        epoch=0,
        step=0,
        best_metric=None,
        threshold=0.5,
        data_hash=dataset_hash(data),
        extra={"args": {"features": "none", "preset": "tiny"}},
    )


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("forecast")
    data = make_dummy_dataset(root / "data", num_frames=24)
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    return _checkpoint(root / "ckpt.pt", data, cfg), data, cfg


def test_the_command_writes_every_number_and_the_tables(checkpoint, tmp_path, capsys):
    path, data, cfg = checkpoint
    out = tmp_path / "out"
    argv = ["--checkpoint", str(path), "--data", str(data), "--out", str(out), "--no-progress"]
    assert main([*argv, "--num-samples", "2", "--bootstrap", "100", "--batch-size", "32"]) == 0
    printed = capsys.readouterr().out
    assert "### test\n" in printed and "test_novel" not in printed  # test_novel has no clip here: skipped
    result = json.loads((out / "forecast.json").read_text())
    assert result["config"] == json.loads(json.dumps(cfg.to_dict())) and result["recipe"]["preset"] == "tiny"
    assert result["steps"] == [1, 8] and result["horizon"] == 8 and result["logged_actions"] is False
    assert result["bootstrap"] == {"resamples": 100, "seed": 0, "level": 0.95, "unit": "clip"}
    assert result["baselines"]["cv_kalman"]["chosen_on"] == "train"
    test = result["splits"]["test"]
    assert list(result["splits"]) == ["test"] and test["clips"] == 4 and test["rows"] > 0
    cell = test["subsets"]["all"]["methods"]["cv"]["fde@8"]
    assert set(cell) == {"value", "low", "high", "rows"} and cell["low"] <= cell["value"] <= cell["high"]
    assert "min_fde@8" in test["subsets"]["all"]["sampled"]
    page = (out / "forecast.md").read_text()
    assert (
        page.startswith("# Forecasting\n")
        and "| Constant velocity |" in page
        and "2 sampled rollouts" in page
    )
    # an earlier run is not replaced without --force, and is with it
    with pytest.raises(FileExistsError, match=r"out='.*out' is not empty: pass force=True"):
        main(argv)
    assert main([*argv, "--force", "--split", "val", "--bootstrap", "10"]) == 0
    assert list(json.loads((out / "forecast.json").read_text())["splits"]) == ["val"]


def test_an_action_conditioned_model_is_reported_as_given_the_logged_actions(checkpoint, tmp_path):
    _, data, _ = checkpoint
    cfg = RiskWorldConfig.tiny(use_world_features=False, action_dim=2)
    path = _checkpoint(tmp_path / "ckpt.pt", data, cfg)
    result = forecast_checkpoint(path, data, splits=["test"], resamples=10)
    assert result["logged_actions"] is True and result["action_conditioned"] is True
    assert dict(result["methods"])["riskworld"] == "RiskWorld (given the ego's logged actions)"
    assert "riskworld-cv_ego_future" in result["splits"]["test"]["subsets"]["all"]["differences"]


def test_user_errors_are_one_line_with_exit_status_2(checkpoint, tmp_path, capsys):
    path, data, _ = checkpoint
    runs = {
        "no such checkpoint": ["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(data)],
        "never fitted on a test split": [
            "--checkpoint",
            str(path),
            "--data",
            str(data),
            "--train-split",
            "test",
        ],
        "no clip in the splits ['test_novel']": [
            "--checkpoint",
            str(path),
            "--data",
            str(data),
            "--split",
            "test_novel",
        ],
    }
    for message, argv in runs.items():
        with pytest.raises(SystemExit) as exited:
            run_main(main, [*argv, "--out", str(tmp_path / "out"), "--no-progress"], prog="forecast")
        err = capsys.readouterr().err
        assert exited.value.code == 2 and err.count("\n") == 1, err
        assert err.startswith("forecast: error: ") and message in err, err
    assert not (tmp_path / "out" / "forecast.json").exists()
