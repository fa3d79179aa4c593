import json

import pytest

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import load_checkpoint
from torchrl_riskworld.experiments import demo
from torchrl_riskworld.experiments.demo import main


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    argv = [
        "--out",
        str(tmp_path),
        "--clips-per-type",
        "5",
        "--workers",
        "2",
        "--epochs",
        "1",
        "--max-steps",
        "3",
        "--no-progress",
    ]
    assert main(argv) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert {"RiskWorld", "Random", "Range (5m)", "Range (10m)", "Kalman"} <= set(metrics)
    for method in metrics.values():
        assert set(keys.SCENARIO_TYPES) <= set(method) and "f1" in method["all"]
    assert 0.0 < metrics["RiskWorld"]["threshold"] < 1.0
    assert (tmp_path / "train" / "best.pt").is_file()
    assert (tmp_path / "eval" / "RiskWorld" / "collision.json").is_file()
    assert load_checkpoint(tmp_path / "train" / "last.pt")["step"] == 3
    out = capsys.readouterr().out
    assert "training budget: 1 epoch x 3 steps = 3 optimiser steps" in out
    assert "RiskWorld here is the tiny preset briefly trained (3 optimiser steps" in out
    assert "| Range (10m) |" in out and "| RiskWorld |" in out


def test_a_rerun_over_a_trained_demo_is_refused_before_generating(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "best.pt").write_bytes(b"the first demo's model")
    with pytest.raises(FileExistsError, match="holds an earlier run"):
        main(["--out", str(tmp_path), "--no-progress"])
    assert not (tmp_path / "data").exists()
    with pytest.raises(ValueError, match="--epochs must be >= 1"):  # bad counts, before anything runs
        main(["--out", str(tmp_path / "new"), "--epochs", "0"])
    assert not (tmp_path / "new").exists()


def test_the_demo_trains_a_fixed_budget_of_steps_whatever_the_data(tmp_path, monkeypatch, capsys):
    # 600 optimiser steps in 2 epochs of 300 by default, on one thread: the training time does not grow
    # with the set (on 12 clips per type an epoch of train frames / batch size was 412 steps, 5 of them
    # over an hour on a busy 2-core machine with torch's two threads).
    asked = []
    monkeypatch.setattr(demo, "generate", lambda *args, **kwargs: None)
    monkeypatch.setattr(demo, "stats", lambda data: "card")
    monkeypatch.setattr(demo, "train_riskworld", lambda args: asked.append(args) or tmp_path / "best.pt")
    monkeypatch.setattr(demo, "evaluate", lambda *args, **kwargs: {"RiskWorld": {}})
    monkeypatch.setattr(demo, "riskbench_table", lambda results: "table")
    for argv, budget in (([], (600, 2, 300)), (["--max-steps", "50", "--epochs", "3"], (50, 3, 17))):
        main(["--out", str(tmp_path / "run"), "--no-progress", *argv])
        args = asked.pop()
        assert (args.max_steps, args.epochs, args.steps_per_epoch) == budget
        assert (args.preset, args.threads) == ("tiny", 1)
    assert "briefly trained (50 optimiser steps" in capsys.readouterr().out
