import importlib.util
import json
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "seed_table.py"


def load_script():
    spec = importlib.util.spec_from_file_location("seed_table_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("seed_table_example", module)
    spec.loader.exec_module(module)
    return module


def metrics(f1, fa):
    types = {t: {"f1": f1} for t in ("interactive", "collision", "obstacle")}
    return {"RiskWorld": {**types, "non-interactive": {"FA": fa}, "all": {"f1": f1}}}


def test_mean_and_interval_over_seeds(tmp_path, capsys):
    script = load_script()
    files = []
    for seed, f1 in enumerate((0.80, 0.84, 0.82)):
        path = tmp_path / f"s{seed}.json"
        # one file in the split layout, the others in the flat one-split layout (read as test)
        body = (
            {"splits": {"test": metrics(f1, 0.02), "test_novel": metrics(f1 - 0.1, 0.03)}}
            if seed == 0
            else metrics(f1, 0.02)
        )
        path.write_text(json.dumps(body))
        files.append(str(path))
    out = tmp_path / "table.md"
    assert script.main(["--row", "RiskWorld", "RiskWorld", *files, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    # mean 82.0, sd 2.0, t(2) = 4.303: half-width 4.303 * 2 / sqrt(3) = 5.0
    assert "| RiskWorld | 3 | 82.0 ± 5.0 | 82.0 ± 5.0 | 82.0 ± 5.0 | 2.0 ± 0.0 | 82.0 ± 5.0 |" in text
    numbers = json.loads(out.with_suffix(".json").read_text())
    with pytest.raises(ValueError, match="use --force"):  # an earlier table is never replaced without --force
        script.main(["--row", "RiskWorld", "RiskWorld", *files, "--out", str(out)])
    assert script.main(["--row", "RiskWorld", "RiskWorld", *files, "--out", str(out), "--force"]) == 0
    capsys.readouterr()
    assert "RiskWorld" not in numbers["test_novel"]  # two seeds have no test_novel: the row is left out there
    # One-split files of test_novel evaluations (examples/ablations.py --split test_novel) are read with
    # --as-split.
    assert (
        script.main(
            ["--row", "R", "RiskWorld", *files[1:], "--split", "test_novel", "--as-split", "test_novel"]
        )
        == 0
    )
    assert "| R | 2 | 83.0 ± 12.7 |" in capsys.readouterr().out
    with pytest.raises(ValueError, match="no such file"):
        script.main(["--row", "RiskWorld", "RiskWorld", str(tmp_path / "missing.json")])


def test_brier_against_persistence_over_seeds(tmp_path, capsys):
    script = load_script()
    files = []
    for seed, rollout in enumerate((0.20, 0.22, 0.24)):
        curve = {"rollout": [rollout] * 60, "persistence": [0.25] * 60}
        path = tmp_path / f"analysis{seed}.json"
        path.write_text(
            json.dumps({"frame_dt": 0.05, "brier": {"all": curve}, "brier_recalibrated": {"all": curve}})
        )
        files.append(str(path))
    assert script.main(["--analysis", *files]) == 0
    # mean 0.22, sd 0.02: half-width 4.303 * 0.02 / sqrt(3) = 0.050; 0.03 below persistence
    assert "| raw | 3 | 0.220 ± 0.050 | 0.250 ± 0.000 | -0.030 ± 0.050 |" in capsys.readouterr().out
    with pytest.raises(ValueError, match="nothing to tabulate"):
        script.main([])


def test_anticipation_columns(tmp_path, capsys):
    script = load_script()
    files = []
    for seed, lead in enumerate((0.5, 0.7)):
        body = metrics(0.8, 0.02)
        body["RiskWorld"]["interactive"].update(
            pre_reaction_recall=0.4, flagged_before_reaction=0.6, median_lead_s=lead
        )
        path = tmp_path / f"s{seed}.json"
        path.write_text(json.dumps(body))
        files.append(str(path))
    assert script.main(["--row", "R", "RiskWorld", *files, "--split", "test", "--anticipation"]) == 0
    text = capsys.readouterr().out
    assert "I R before | I flagged before | I lead [s] |" in text
    # leads 0.5, 0.7: mean 0.60, sd 0.1414, t(1) = 12.706: half-width 1.27 (seconds, not percent)
    assert "| 40.0 ± 0.0 | 60.0 ± 0.0 | 0.60 ± 1.27 |" in text


def _forecast(model_fde, cv_fde, low, high):
    # A forecast.json of one split with the model, constant velocity and the paired difference at one step.
    cell = lambda value, lo, hi: {"value": value, "low": lo, "high": hi, "rows": 10}  # noqa: E731
    metrics = ("fde@1", "fde@20", "fde@40", "fde@60", "ade@60", "min_dist")
    methods = {
        "riskworld": {m: cell(model_fde, model_fde - 0.5, model_fde + 0.5) for m in metrics},
        "cv": {m: cell(cv_fde, low, high) for m in metrics},
        "cv_ego_future": {m: cell(cv_fde, low, high) for m in metrics},
    }
    diff = {m: cell(model_fde - cv_fde, model_fde - cv_fde - 0.1, model_fde - cv_fde + 0.1) for m in metrics}
    subset = {"methods": methods, "differences": {"riskworld-cv": diff, "riskworld-cv_ego_future": diff}}
    return {
        "frame_dt": 0.05,
        "steps": [1, 20, 40, 60],  # as the forecast command writes them at H = 60
        "methods": [["riskworld", "RiskWorld"], ["cv", "Constant velocity"], ["cv_ego_future", "CV | ego"]],
        "splits": {"test": {"subsets": {"all": subset, "risk_actors": subset}}},
    }


def test_forecast_rows_over_seeds(tmp_path, capsys):
    script = load_script()
    files = []
    for seed, (fde, low) in enumerate(((2.0, 3.0), (3.0, 3.2), (4.0, 3.0))):  # the last is above CV's
        path = tmp_path / f"f{seed}.json"
        path.write_text(json.dumps(_forecast(fde, 3.5, low, 4.0)))
        files.append(str(path))
    assert script.main(["--forecast", *files, "--split", "test"]) == 0
    text = capsys.readouterr().out
    # model 2, 3, 4 m: mean 3.00, half-width 4.303 · 1 / √3 = 2.48; CV 3.5 on every seed: ± 0
    assert "| RiskWorld | 3.00 ± 2.48 |" in text and "| Constant velocity | 3.50 ± 0.00 |" in text
    assert "| RiskWorld − Constant velocity | -0.50 ± 2.48 |" in text
    # intervals apart: seed 0 (2.5 < 3.0) and seed 1 (3.5 < 3.2? no) -> 1 of 3; paired below 0: seeds 0, 1
    assert "| seeds whose intervals lie apart (model below CV) | 1 of 3 |" in text
    assert "| seeds whose paired difference from CV is below 0 | 2 of 3 |" in text
