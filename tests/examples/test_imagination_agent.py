import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

from torchrl_riskworld.rl import ACTIONS, BRAKE, FOLLOW, KEEP_LANE
from torchrl_riskworld.testing import make_dummy_dataset

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "imagination_agent.py"


def load_script():
    spec = importlib.util.spec_from_file_location("imagination_agent", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("imagination_agent", module)
    spec.loader.exec_module(module)
    return module


def test_imagined_actions_per_command():
    script = load_script()
    ego_state = torch.tensor([20.0, -1.5, 0.05])  # speed, acceleration, yaw rate
    actions = script.imagined_actions(ego_state, brake_deceleration=6.0)
    assert actions.shape == (len(ACTIONS), 2)
    assert actions[FOLLOW].tolist() == pytest.approx([-1.5, 0.05])  # the IDM's latest decision, held
    assert actions[BRAKE].tolist() == [-6.0, 0.0]
    assert actions[KEEP_LANE].tolist() == pytest.approx([-1.5, 0.0])


def test_help_lists_every_option(capsys):
    script = load_script()
    with pytest.raises(SystemExit) as exit_info:
        script.parse_args(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(
        f"--{name}" in text for name in ("checkpoint", "risk-weight", "plan-steps", "scenarios", "episodes")
    )


def test_bad_arguments_are_refused(tmp_path, capsys):
    script = load_script()
    with pytest.raises(SystemExit):
        script.parse_args(["--episodes", "0"])
    assert "--episodes" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no such dataset"):
        script.main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "out"), "--no-progress"])


@pytest.mark.slow
def test_agent_trains_plans_and_drives_against_idm(tmp_path):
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
            "--scenarios",
            "collision",
            "--episodes",
            "1",
            "--max-steps",
            "12",
            "--no-progress",
        ]
    )
    assert (out / "model" / "best.pt").is_file()
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(results))
    idm, mpc = (results["policies"][p] for p in ("idm", "mpc"))
    for policy in (idm, mpc):
        row = policy["all"]
        assert row["episodes"] == 1 and 0.0 <= row["collision_rate"] <= 1.0
        assert row["mean_distance_m"] > 0 and math.isfinite(row["mean_distance_m"])
    assert idm["all"]["override_rate"] == 0.0  # plain IDM never overrides itself
    # the same scene: same seed, and the same start (both drive 12 frames unless one crashes)
    assert idm["episodes"]["collision"][0]["seed"] == mpc["episodes"]["collision"][0]["seed"]
    assert results["planning"]["plan_steps"] == 8 and results["planning"]["model"]["action_dim"] == 2
    # a checkpoint without an ego action is refused
    plain = script.train_riskworld(
        script.TrainArgs(
            data=str(data),
            out=str(tmp_path / "plain"),
            preset="tiny",
            epochs=1,
            steps_per_epoch=1,
            batch_size=4,
            progress=False,
        )
    )
    with pytest.raises(ValueError, match="reads no ego action"):
        script.main(["--checkpoint", str(plain), "--out", str(tmp_path / "refused"), "--no-progress"])


def test_without_data_or_checkpoint_nothing_is_trained(tmp_path):
    with pytest.raises(ValueError, match="pass --data DIR .* or --checkpoint"):
        load_script().main(["--out", str(tmp_path / "out"), "--no-progress"])
