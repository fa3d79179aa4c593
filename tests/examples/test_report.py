import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, make_riskworld
from torchrl_riskworld.checkpoint import dataset_hash, save_checkpoint
from torchrl_riskworld.evaluation import analysis
from torchrl_riskworld.evaluation.__main__ import evaluate
from torchrl_riskworld.testing import make_dummy_dataset

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "report.py"


def load_script():
    spec = importlib.util.spec_from_file_location("report_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("report_example", module)
    spec.loader.exec_module(module)
    return module


def metrics(f1, fa):
    out = {t: {"f1": f1, "precision": f1, "recall": f1, "PIC": 2.0} for t in ("interactive", "collision", "obstacle")}
    return out | {"non-interactive": {"FA": fa}, "all": {"f1": f1}}


def test_tables_from_json_and_missing_inputs_named(tmp_path):
    script = load_script()
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "metrics.json").write_text(json.dumps({"RiskWorld": metrics(0.917, 0.013),
                                                                "Kalman": metrics(0.311, 0.2)}))  # fmt: skip
    (tmp_path / "abl").mkdir()
    ablations = {"settings": {"epochs": 3, "preset": "tiny"}, "variants": {"full": metrics(0.9, 0.01),
                 "no_relation_attention": metrics(0.8, 0.05)}, "skipped": {"no_world_features": "same config"}}  # fmt: skip
    (tmp_path / "abl" / "ablations.json").write_text(json.dumps(ablations))
    out = tmp_path / "results" / "README.md"
    script.main(["--eval", str(tmp_path / "eval"), "--ablations", str(tmp_path / "abl"), "--analysis",
                 str(tmp_path / "nowhere"), "--out", str(out)])  # fmt: skip
    page = out.read_text()
    assert "| RiskWorld | 91.7 | 91.7 | 2.0 |" in page  # Table 2, from metrics.json
    assert "91.7 vs Kalman 31.1 (+60.6) | met |" in page and "| Non-interactive FA ≤ 2 % | 1.3 | met |" in page
    assert "| w/o relation attention | 80.0 | 80.0 | 80.0 | 5.0 | 80.0 |" in page  # Table 3
    assert "| w/o world features (same config) |" in page and "epochs=3, preset=tiny" in page
    assert "nowhere/analysis.json` does not exist" in page
    with pytest.raises(SystemExit, match="no such file"):
        script.main(["--eval", str(tmp_path / "missing"), "--out", str(out)])


@pytest.mark.slow
def test_page_with_the_analysis_and_its_figures(tmp_path):
    script = load_script()
    data = make_dummy_dataset(tmp_path / "data", num_frames=20)
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    torch.manual_seed(0)
    checkpoint = save_checkpoint(tmp_path / "ckpt.pt", model=make_riskworld(cfg), optimizer=None, config=cfg, epoch=0,
                                 step=0, best_metric=None, threshold=0.5, data_hash=dataset_hash(data),
                                 extra={"args": {"features": "none"}})  # fmt: skip
    evaluate(checkpoint, data, split="test", out=tmp_path / "eval", baselines=("range5", "range10", "kalman"))
    result = analysis.analyse(checkpoint, data, out=tmp_path / "analysis", batch_size=64)
    out = tmp_path / "results" / "README.md"
    script.main(["--eval", str(tmp_path / "eval"), "--analysis", str(tmp_path / "analysis"), "--out", str(out)])
    page = out.read_text()
    for name in ("brier", "separation", "distance", "threshold"):
        assert f"](figures/{name}.png)" in page and (out.parent / "figures" / f"{name}.png").is_file()
    last = result["brier"]["all"]
    assert f"| 0.40 | {last['rollout'][-1]:.3f} | {last['persistence'][-1]:.3f} |" in page
    assert "Rollout Brier < persistence at 3 s" in page and "ablations not given" in page
