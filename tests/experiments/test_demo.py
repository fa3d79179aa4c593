import json

import pytest

from torchrl_riskworld import keys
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
        "--steps-per-epoch",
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
    out = capsys.readouterr().out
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
