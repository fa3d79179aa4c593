import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

from torchrl_riskworld.testing import make_dummy_dataset

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "imagination_policy.py"


def load_script():
    spec = importlib.util.spec_from_file_location("imagination_policy", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("imagination_policy", module)
    spec.loader.exec_module(module)
    return module


def test_help_and_bad_arguments(tmp_path, capsys):
    script = load_script()
    with pytest.raises(SystemExit) as exit_info:
        script.parse_args(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(
        f"--{name}" in text for name in ("shield-checkpoint", "policy-steps", "candidates", "policies")
    )
    with pytest.raises(SystemExit):
        script.parse_args(["--top-k", "9", "--candidates", "4"])
    with pytest.raises(FileNotFoundError, match="no such dataset"):
        script.main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "out"), "--no-progress"])


@pytest.mark.slow
def test_trains_in_imagination_and_drives_every_policy(tmp_path):
    script = load_script()
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    out = tmp_path / "run"
    results = script.main(
        [
            "--data",
            str(data),
            "--out",
            str(out),
            "--epochs",
            "1",
            "--train-steps",
            "2",
            "--batch-size",
            "4",
            "--policy-steps",
            "2",
            "--policy-batch",
            "4",
            "--hidden-dim",
            "16",
            "--candidates",
            "6",
            "--top-k",
            "2",
            "--optim-steps",
            "1",
            "--scenarios",
            "collision",
            "--episodes",
            "1",
            "--max-steps",
            "8",
            "--no-progress",
        ]
    )
    assert (out / "model" / "best.pt").is_file() and (out / "shield_model" / "best.pt").is_file()
    assert (out / "policy.pt").is_file()
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(results))
    rows = results["summary"]["collision"]
    assert list(rows) == list(script.POLICIES)
    seeds = {name: results["episodes"]["collision"][name][0]["seed"] for name in rows}
    assert set(seeds.values()) == {0}  # every policy drives the same scene
    for row in rows.values():
        assert row["episodes"] == 1 and 0.0 <= row["collision_rate"] <= 1.0
        lo, hi = row["collision_rate_ci"]
        assert 0.0 <= lo <= row["collision_rate"] <= hi <= 1.0
        assert math.isfinite(row["mean_speed"]) and row["distance"] > 0
    assert rows["idm"]["override_rate"] == 0.0
    table = (out / "closed_loop.md").read_text().splitlines()
    assert table[0].startswith("| scenario | policy |") and len(table) == 2 + len(rows)


def test_data_is_required_no_run_on_a_guessed_path(capsys):
    with pytest.raises(SystemExit) as exit_info:
        load_script().parse_args(["--out", "runs/x"])
    assert exit_info.value.code == 2 and "required: --data" in capsys.readouterr().err
