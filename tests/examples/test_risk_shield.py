import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.rl import BRAKE, FOLLOW, KEEP_LANE

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "risk_shield.py"
SMOKE = ["--tiny", "--scenarios", "1", "--max-steps", "15", "--family", "intersection", "--no-progress"]


def load_script():
    spec = importlib.util.spec_from_file_location("risk_shield", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("risk_shield", module)
    spec.loader.exec_module(module)
    return module


def test_the_shield_brakes_for_urgent_objects_ahead_and_keeps_the_lane_for_others():
    shield = load_script().RiskShield(ttr_threshold=1.5)
    N, F = 2, len(keys.OBJECT_STATE_FIELDS)
    state = torch.zeros(5, N, F)
    state[:, 0, 0], state[:, 1, 0] = 10.0, -6.0  # object 0 ahead, object 1 behind [m]
    flag = torch.tensor([[True, False], [False, True], [True, True], [True, False], [False, False]])
    ttr = torch.tensor([[1.0, 1.0], [1.0, 1.0], [math.inf, 0.5], [2.0, 0.1], [0.1, 0.1]])
    td = TensorDict(
        {
            "action": torch.full((5,), FOLLOW),
            keys.MONITOR_FLAG: flag,
            keys.MONITOR_TTR: ttr,
            keys.OBJECT_STATE: state,
        },
        batch_size=[5],
    )
    assert shield(td.clone()).get("action").tolist() == [BRAKE, KEEP_LANE, KEEP_LANE, FOLLOW, FOLLOW]
    # triggered by the curve alone, an unflagged object with a short time-to-risk is urgent too
    curve = load_script().RiskShield(ttr_threshold=1.5, trigger="curve")
    assert curve(td).get("action").tolist() == [BRAKE, BRAKE, KEEP_LANE, KEEP_LANE, BRAKE]
    with pytest.raises(ValueError, match="trigger"):
        load_script().RiskShield(ttr_threshold=1.5, trigger="sound")


def test_arguments_are_checked(tmp_path):
    script = load_script()
    with pytest.raises(SystemExit):
        script.parse_args([])  # neither --checkpoint nor --tiny
    with pytest.raises(SystemExit):
        script.parse_args(["--checkpoint", str(tmp_path / "missing.pt")])
    args = script.parse_args(["--tiny", "--types", "collision", "--ttr-threshold", "2"])
    assert (args.types, args.ttr_threshold, args.split) == (["collision"], 2.0, "test")


def test_script_help_runs():
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--help"], capture_output=True, text=True, check=True
    )
    assert "--ttr-threshold" in result.stdout and "--tiny" in result.stdout


def test_smoke_run_reports_both_policies_on_held_out_scenes(tmp_path, capsys):
    out = tmp_path / "shield.json"
    report = load_script().main([*SMOKE, "--out", str(out)])
    printed = capsys.readouterr().out
    assert "UNTRAINED tiny RiskWorld" in printed and "| collision | shielded |" in printed
    assert json.loads(out.read_text())["results"] == json.loads(json.dumps(report["results"]))
    for scenario in ("collision", "interactive"):
        for policy in ("base", "shielded"):
            row = report["results"][scenario][policy]
            assert row["episodes"] == 1 and 0.0 <= row["collision_rate"] <= 1.0 and row["mean_speed"] > 0
            (episode,) = row["per_episode"]
            assert episode["frames"] == 15 or episode["crashed"]
    # the same scene with and without the shield: identical while the shield does not act
    base, shielded = (report["results"]["collision"][p]["per_episode"][0] for p in ("base", "shielded"))
    if shielded["overrides"] == 0:
        assert base == {**shielded, "overrides": 0}


def test_a_user_policy_replaces_the_idm(capsys):
    def always_brake(td):
        return td.set("action", torch.full(td.batch_size, BRAKE, dtype=torch.int64))

    script = load_script()
    braking = script.main([*SMOKE, "--types", "collision"], base_policy=always_brake)
    following = script.main([*SMOKE, "--types", "collision"])
    capsys.readouterr()
    assert (
        braking["results"]["collision"]["base"]["mean_speed"]
        < following["results"]["collision"]["base"]["mean_speed"]
    )
