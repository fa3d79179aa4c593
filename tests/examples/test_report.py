import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, make_riskworld
from torchrl_riskworld.checkpoint import dataset_hash, save_checkpoint
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.__main__ import evaluate
from torchrl_riskworld.experiments import analysis
from torchrl_riskworld.testing import make_dummy_dataset

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "report.py"


def load_script():
    spec = importlib.util.spec_from_file_location("report_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("report_example", module)
    spec.loader.exec_module(module)
    return module


def metrics(f1, fa):
    out = {
        t: {"f1": f1, "precision": f1, "recall": f1, "PIC": 2.0}
        for t in ("interactive", "collision", "obstacle")
    }
    return out | {"non-interactive": {"FA": fa}, "all": {"f1": f1}}


def test_tables_from_json_and_missing_inputs_named(tmp_path, capsys):
    script = load_script()
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "metrics.json").write_text(
        json.dumps({"RiskWorld": metrics(0.917, 0.013), "Kalman": metrics(0.311, 0.2)})
    )
    (tmp_path / "abl").mkdir()
    ablations = {
        "settings": {"epochs": 3, "preset": "tiny"},
        "variants": {"full": metrics(0.9, 0.01), "no_relation_attention": metrics(0.8, 0.05)},
        "skipped": {"no_world_features": "same config"},
    }
    (tmp_path / "abl" / "ablations.json").write_text(json.dumps(ablations))
    out = tmp_path / "results" / "README.md"
    script.main(
        [
            "--eval",
            str(tmp_path / "eval"),
            "--ablations",
            str(tmp_path / "abl"),
            "--analysis",
            str(tmp_path / "nowhere"),
            "--out",
            str(out),
        ]
    )
    page = out.read_text()
    assert "| RiskWorld | 91.7 | 91.7 | 2.0 |" in page  # Table 2, from metrics.json
    assert (
        "91.7 vs Kalman 31.1 (+60.6) | met |" in page and "| Non-interactive FA ≤ 2 % | 1.3 | met |" in page
    )
    assert "| w/o relation attention | 80.0 | 80.0 | 80.0 | 5.0 | 80.0 |" in page  # Table 3
    assert "| w/o world features (same config) |" in page and "epochs=3, preset=tiny" in page
    assert "nowhere/analysis.json` does not exist" in page
    with pytest.raises(FileNotFoundError, match="no such file"):
        script.main(["--eval", str(tmp_path / "missing"), "--out", str(out)])
    # as a command: one line naming the program, exit status 2
    with pytest.raises(SystemExit) as exit_info:
        run_main(script.main, ["--eval", str(tmp_path / "missing"), "--out", str(out)], prog="report.py")
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().startswith("report.py: error: ")


def test_table_2_per_test_split_with_the_chosen_parameters(tmp_path):
    script = load_script()
    (tmp_path / "eval").mkdir()
    ttc = metrics(0.4, 0.1) | {"parameters": {"tau": 2.75, "chosen_on": "val", "val_all_f1": 0.5}}
    splits = {
        "test": {"RiskWorld": metrics(0.8, 0.01), "TTC rule": ttc},
        "test_novel": {"RiskWorld": metrics(0.6, 0.02), "TTC rule": ttc},
    }
    (tmp_path / "eval" / "metrics.json").write_text(json.dumps({"splits": splits}))
    out = tmp_path / "README.md"
    script.main(["--eval", str(tmp_path / "eval"), "--out", str(out)])
    page = out.read_text()
    assert "### test\n" in page and "### test_novel\n" in page and "| RiskWorld | 60.0 |" in page
    assert "- TTC rule: tau = 2.75 (chosen on val, where All F1 = 50.0 %)" in page
    assert "80.0 vs TTC rule 40.0 (+40.0) | met |" in page  # the targets read the test split


def test_calibration_decision_space_and_planning_sections(tmp_path):
    script = load_script()
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "metrics.json").write_text(json.dumps({"RiskWorld": metrics(0.9, 0.01)}))
    group = {
        "candidates": 100,
        "positives": 7,
        "before": {"ece": 0.25, "brier": 0.125},
        "after": {"ece": 0.0625, "brier": 0.1},
    }
    spread = {
        "candidates": 100,
        "wrong": 9,
        "auroc_spread": 0.75,
        "auroc_margin": 0.875,
        "spread_wrong": 0.05,
        "spread_right": 0.0125,
    }
    calibration = {
        "split": "test",
        "temperature_fit": {"split": "val"},
        "figures": {"reliability": "reliability.png"},
        "calibration": {"num_bins": 15, "temperature": 1.25, "groups": {"all": group}},
        "uncertainty": {"num_samples": 8, "threshold": 0.9, "groups": {"all": spread}},
    }
    (tmp_path / "calib").mkdir()
    (tmp_path / "calib" / "calibration.json").write_text(json.dumps(calibration))
    (tmp_path / "calib" / "reliability.png").write_bytes(b"png")
    decision = {
        "points": 1500,
        "sources": 750,
        "non_risk": 750,
        "split": "test",
        "silhouette_tsne": 0.5,
        "silhouette_state": 0.375,
        "figure": "decision_space.png",
    }
    (tmp_path / "dec").mkdir()
    (tmp_path / "dec" / "decision_space.json").write_text(json.dumps(decision))
    row = {
        "label": "Full observation",
        "interactive": {"IR": 0.0, "CR": 0.0},
        "obstacle": {"IR": 0.0, "CR": 0.0},
    }
    (tmp_path / "plan").mkdir()
    (tmp_path / "plan" / "planning.json").write_text(
        json.dumps({"settings": {"scenarios": 20}, "summary": {"full": row}})
    )
    out = tmp_path / "results" / "README.md"
    script.main(
        [
            "--eval",
            str(tmp_path / "eval"),
            "--calibration",
            str(tmp_path / "calib"),
            "--decision-space",
            str(tmp_path / "dec"),
            "--planning",
            str(tmp_path / "plan"),
            "--out",
            str(out),
        ]
    )
    page = out.read_text()
    assert "| all | 100 | 7 | 0.250 | 0.062 | 0.125 | 0.100 |" in page and "ECE (T = 1.25)" in page
    assert "| all | 100 | 9 | 0.750 | 0.875 | 0.050 | 0.013 |" in page
    assert "](figures/reliability.png)" in page and (out.parent / "figures" / "reliability.png").is_file()
    assert "silhouette 0.500 on the embedding, 0.375 on the states" in page
    assert "*(figure `decision_space` not drawn" in page  # its PNG is missing
    assert "| Full observation | 0.00 | 0.0 | 0.00 | 0.0 |" in page and "scenarios=20" in page


@pytest.mark.slow
def test_page_with_the_analysis_and_its_figures(tmp_path):
    script = load_script()
    data = make_dummy_dataset(tmp_path / "data", num_frames=20)
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    torch.manual_seed(0)
    checkpoint = save_checkpoint(
        tmp_path / "ckpt.pt",
        model=make_riskworld(cfg),
        optimizer=None,
        config=cfg,
        epoch=0,
        step=0,
        best_metric=None,
        threshold=0.5,
        data_hash=dataset_hash(data),
        extra={"args": {"features": "none"}},
    )
    evaluate(checkpoint, data, split="test", out=tmp_path / "eval", baselines=("range5", "range10", "kalman"))
    result = analysis.analyse(checkpoint, data, out=tmp_path / "analysis", batch_size=64)
    out = tmp_path / "results" / "README.md"
    script.main(
        ["--eval", str(tmp_path / "eval"), "--analysis", str(tmp_path / "analysis"), "--out", str(out)]
    )
    page = out.read_text()
    for name in ("brier", "separation", "distance", "threshold"):
        assert f"](figures/{name}.png)" in page and (out.parent / "figures" / f"{name}.png").is_file()
    last = result["brier"]["all"]
    assert f"| 0.40 | {last['rollout'][-1]:.3f} | {last['persistence'][-1]:.3f} |" in page
    assert "Rollout Brier < persistence at 3 s" in page and "ablations not given" in page


def test_the_forecasting_section_comes_first(tmp_path):
    script = load_script()
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "metrics.json").write_text(json.dumps({"RiskWorld": metrics(0.9, 0.01)}))
    cell = {"value": 9.5, "low": 9.0, "high": 10.0, "rows": 5}
    scores = {name: cell for name in ("ade@1", "fde@1", "ade@20", "fde@20", "min_dist")}
    subset = {
        "rows": 5,
        "methods": {"riskworld": scores, "cv": scores},
        "differences": {"riskworld-cv": scores},
    }
    forecast = {
        "frame_dt": 0.05,
        "horizon": 20,
        "steps": [1, 20],
        "config": {"history_len": 4},
        "recipe": {"preset": "tiny", "epochs": 4},
        "methods": [["riskworld", "RiskWorld"], ["cv", "Constant velocity"]],
        "num_samples": 0,
        "bootstrap": {"resamples": 10, "level": 0.95},
        "baselines": {
            "split": "train",
            "cv_kalman": {"process_noise": 0.1},
            "ca_kalman": {"process_noise": 1.0, "initial_std": [20.0, 0.5]},
        },
        "splits": {"test": {"rows": 5, "clips": 2, "subsets": {"all": subset, "risk_actors": subset}}},
    }
    (tmp_path / "fc").mkdir()
    (tmp_path / "fc" / "forecast.json").write_text(json.dumps(forecast))
    out = tmp_path / "README.md"
    script.main(["--eval", str(tmp_path / "eval"), "--forecast", str(tmp_path / "fc"), "--out", str(out)])
    page = out.read_text()
    assert page.index("## Forecasting") < page.index("## Targets") < page.index("## Table 2")
    assert "| RiskWorld | 9.50 [9.00, 10.00] | 9.50 [9.00, 10.00] |" in page
    assert "| RiskWorld − Constant velocity |" in page and "Recipe: preset=tiny, epochs=4" in page
    script.main(["--eval", str(tmp_path / "eval"), "--out", str(out)])
    page = out.read_text()
    assert "## Forecasting" not in page and "forecasting not given" in page
