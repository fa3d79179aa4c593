import importlib.util
import json
import sys
from pathlib import Path

import pytest

from torchrl_riskworld import ABLATIONS
from torchrl_riskworld.checkpoint import load_checkpoint
from torchrl_riskworld.experiments import make_config
from torchrl_riskworld.testing import make_dummy_dataset

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "ablations.py"


def load_script():
    spec = importlib.util.spec_from_file_location("ablations_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("ablations_example", module)
    spec.loader.exec_module(module)
    return module


def test_every_variant_gets_the_same_settings_and_its_own_ablation():
    script = load_script()
    args = script.parse_args(["--data", "D", "--out", "O", "--epochs", "3", "--seed", "7"])
    assert args.variants == list(ABLATIONS) and args.preset == "tiny"
    configs = {}
    for name in args.variants:
        options = script.train_args(args, name)
        assert (
            options.ablation == name and options.out == str(Path("O") / name / "train") and options.seed == 7
        )
        configs[name] = script.effective_config(make_config(options))
        assert configs[name].epochs == 3
    assert configs["deterministic_gru"] == configs["full"].replace(rollout="gru")
    # Without world features the two visual switches change nothing.
    assert configs["no_world_features"] == configs["no_object_visual_token"] == configs["full"]
    with pytest.raises(SystemExit):
        script.parse_args(["--variants", "no_such_variant"])


@pytest.mark.slow
def test_trains_evaluates_skips_duplicates_and_resumes(tmp_path, monkeypatch):
    script = load_script()
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    out = tmp_path / "abl"
    argv = [
        "--data",
        str(data),
        "--out",
        str(out),
        "--epochs",
        "1",
        "--steps-per-epoch",
        "2",
        "--batch-size",
        "4",
        # full not first
        "--variants",
        "no_world_features",
        "full",
        "deterministic_gru",
        "--no-progress",
    ]
    summary_path = script.main(argv)
    summary = json.loads(summary_path.read_text())
    assert set(summary["variants"]) == {"full", "deterministic_gru"}
    assert "RiskWorld" in summary["skipped"]["no_world_features"]
    for name, metrics in summary["variants"].items():
        assert 0.0 <= metrics["all"]["f1"] <= 1.0 and "FA" in metrics["non-interactive"]
        assert load_checkpoint(out / name / "train" / "best.pt")["config"]["rollout"] == ABLATIONS[name].get(
            "rollout", "rssm"
        )
        assert (out / name / "eval" / "metrics.json").is_file()
    table = (out / "table3.md").read_text().splitlines()
    assert table[0] == "| Variant | I | C | O | N (FA) | All |" and table[-1].startswith("| RiskWorld | ")
    assert any(line.startswith("| Deterministic GRU | ") for line in table)

    # A rerun trains nothing: every variant is finished.
    def refuse(options):
        raise AssertionError(f"trained again: {options}")

    monkeypatch.setattr(script, "train_riskworld", refuse)
    assert json.loads(script.main(argv).read_text())["variants"] == summary["variants"]
    # Other settings into the same OUT are refused.
    with pytest.raises(ValueError, match="other settings"):
        script.main([*argv, "--seed", "1"])


def test_data_is_required_no_run_on_a_guessed_path(capsys):
    with pytest.raises(SystemExit) as exit_info:
        load_script().parse_args(["--out", "runs/x"])
    assert exit_info.value.code == 2 and "required: --data" in capsys.readouterr().err
