import json

import pytest

from torchrl_riskworld import keys
from torchrl_riskworld.demo import main


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--clips-per-type", "1", "--workers", "1"]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert {"Random", "Range (5m)", "Range (10m)", "Kalman"} <= set(metrics)
    for method in metrics.values():
        assert set(keys.SCENARIO_TYPES) <= set(method) and "f1" in method["all"]
    assert "| Range (10m) |" in capsys.readouterr().out
