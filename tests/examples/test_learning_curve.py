import importlib.util
import json
import sys
from pathlib import Path

import pytest

from torchrl_riskworld.testing import make_dummy_dataset

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "learning_curve.py"


def load_script():
    spec = importlib.util.spec_from_file_location("learning_curve_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("learning_curve_example", module)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dummy_dataset(tmp_path_factory.mktemp("curve") / "data", num_frames=24)


def test_one_point_per_epoch_scored_on_val(data, tmp_path):
    script = load_script()
    out = tmp_path / "curve"
    argv = [
        "--data",
        str(data),
        "--out",
        str(out),
        "--horizon",
        "8",
        "--epochs",
        "2",
        "--steps-per-epoch",
        "2",
    ]
    assert script.main([*argv, "--batch-size", "4", "--no-progress"]) == 0
    curve = json.loads((out / "curve.json").read_text())
    points = curve["points"]
    assert [p["epoch"] for p in points] == [1, 2] and [p["step"] for p in points] == [2, 4]
    for point in points:
        assert 0.0 <= point["val_f1"] <= 1.0
        # H = 8 frames: the first step and the horizon's end (0.4 s), for the model and constant velocity
        assert set(point["riskworld"]) == set(point["cv"]) >= {"fde@1", "fde@8", "ade@8", "min_dist"}
    assert sorted(p.name for p in (out / "train").glob("epoch*.pt")) == ["epoch1.pt", "epoch2.pt"]
    table = (out / "curve.md").read_text()
    assert table.count("\n| ") == 3  # header and two epochs
    with pytest.raises(FileExistsError):  # nothing is replaced without --force
        script.main(argv)


def test_a_test_split_is_refused(tmp_path):
    script = load_script()
    with pytest.raises(SystemExit):
        script.main(["--data", "D", "--out", str(tmp_path / "o"), "--split", "test"])
