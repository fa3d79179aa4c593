import json
import math

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.checkpoint import dataset_hash, save_checkpoint
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.clip_format import load_clip
from torchrl_riskworld.evaluation.metrics import ScenarioTruth
from torchrl_riskworld.evaluation.pairs import Pairs, pairs
from torchrl_riskworld.evaluation.predict import choose_threshold, predict_clips
from torchrl_riskworld.experiments import analysis
from torchrl_riskworld.experiments.analysis import (
    actor_distances,
    collect_risk_curves,
    distance_bins,
    horizon_brier,
    temporal_separation,
)
from torchrl_riskworld.testing import make_dummy_dataset


def test_distance_bins_need_distances():
    truth = {"collision": {"s": ScenarioTruth("7", 7, None, 2)}}
    with pytest.raises(ValueError, match="no distances"):
        table = pairs({"collision": {"s": {1: {"7": 0.5}}}}, truth=truth)
        distance_bins(table, table.score > 0)


def test_distance_bins_closed_form():
    # Pairs at 0, 4.99, 5 (lower edge of 5-10), 15, 25 m; positives at 4.99 and 15.
    dist = torch.tensor([0.0, 4.99, 5.0, 15.0, 25.0], dtype=torch.float64)
    positive = torch.tensor([False, True, False, True, False])
    table = Pairs(
        score=torch.zeros(5, dtype=torch.float64),
        positive=positive,
        type_index=torch.zeros(5, dtype=torch.long),
        frame=torch.zeros(5, dtype=torch.long),
        frame_type=torch.zeros(1, dtype=torch.long),
        distance=dist,
    )
    flagged = torch.tensor([True, True, True, False, False])
    out = distance_bins(table, flagged)
    assert out["positives"] == [1, 0, 1, 0] and out["negatives"] == [1, 1, 0, 1]
    assert out["recall"] == [1.0, None, 0.0, None]
    assert out["fpr"] == [1.0, 1.0, None, 0.0]


def test_actor_distances_list_present_actors_with_centre_distance(tmp_path):
    data = make_dummy_dataset(tmp_path, num_frames=12)
    distances = actor_distances(data, "test")
    assert len(distances) == len(keys.SCENARIO_TYPES)
    name = next(iter(distances))
    clip, _ = load_clip(next((tmp_path / "clips").glob(f"*/{name}")))
    t, m = 5, 0  # slot 0 is present throughout
    actor = str(int(clip.get(keys.CLIP_ACTOR_ID)[t, m]))
    gap = clip.get(keys.CLIP_ACTOR_XY)[t, m] - clip.get(keys.CLIP_EGO_XY)[t]
    frame = int(clip.get(keys.CLIP_FRAME)[t])
    assert distances[name][frame][actor] == pytest.approx(math.hypot(*gap.tolist()), rel=1e-6)
    present = clip.get(keys.CLIP_ACTOR_PRESENT)[t]
    assert len(distances[name][frame]) == int(present.sum())


def test_temporal_separation_means_and_confidence_interval():
    truth = {
        "interactive": {"a": ScenarioTruth("7", 7, (0, 20), 10), "b": ScenarioTruth("7", 7, (0, 20), 10)}
    }
    scores = {
        "interactive": {
            "a": {9: {"7": 0.2, "8": 0.5}, 10: {"7": 0.6, "8": 0.1, "9": 0.3}},
            "b": {
                "9": {"8": 0.9},
                "10": {"65543": 0.8},
            },  # b, frame 9: source absent; id 65543 is 7 modulo 65536
        }
    }
    out = temporal_separation(scores, truth=truth, seconds=0.05, fps=20)["interactive"]
    assert out["offsets_s"] == [-0.05, 0.0] and out["scenarios"] == 2
    assert out["source"]["n"] == [1, 2] and out["source"]["mean"][0] == pytest.approx(0.2)
    assert out["source"]["low"][0] is None  # one scenario: no interval
    half = 1.959964 * (math.sqrt(0.02) / math.sqrt(2))  # std of (0.6, 0.8) is sqrt(0.02)
    assert out["source"]["mean"][1] == pytest.approx(0.7)
    assert (out["source"]["low"][1], out["source"]["high"][1]) == (
        pytest.approx(0.7 - half),
        pytest.approx(0.7 + half),
    )
    assert out["distractor"]["mean"] == [
        pytest.approx(0.5),
        pytest.approx(0.15),
    ]  # (0.3 + 0 with no distractor) / 2
    assert out["outranks_at_critical"] == 1.0
    assert "collision" not in temporal_separation(scores, truth=truth)


def _curves(
    prob, target, mask=None, *, score=None, current=None, type_index=None, frame=None, event=(100, 100)
):
    R, H = prob.shape
    return {
        "prob": prob,
        "target": target,
        "mask": torch.ones(R, H, dtype=torch.bool) if mask is None else mask,
        "score": torch.zeros(R) if score is None else score,
        "current_target": torch.zeros(R) if current is None else current,
        "type_index": torch.ones(R, dtype=torch.long) if type_index is None else type_index,
        "frame": torch.full((R,), 90) if frame is None else frame,
        "event_start": torch.full((R,), event[0]),
        "event_end": torch.full((R,), event[1]),
    }


def test_horizon_brier_closed_form_and_reference_step():
    # A perfect rollout of a ramp over 3 s (H = 60): persistence of its first step errs by (k - 1) / 59.
    H = 60
    ramp = torch.linspace(0.0, 1.0, H).unsqueeze(0)
    out = horizon_brier(_curves(ramp, ramp, current=torch.tensor([0.5])), frame_dt=0.05)
    assert out["horizon_s"][0] == 0.05 and out["horizon_s"][-1] == 3.0
    assert out["all"]["rollout"] == [0.0] * H
    assert out["all"]["persistence"][-1] == pytest.approx(1.0)
    assert out["all"]["persistence_oracle"][0] == pytest.approx(0.25)
    assert out["at"] == {
        "seconds": 3.0,
        "step": 60,
        "requested_seconds": 3.0,
        "rollout": 0.0,
        "persistence": pytest.approx(1.0),
        "reduction": 1.0,
        "beats_persistence": True,
    }
    assert out["all"]["by_type"]["collision"]["windows"] == 1 and out["near_event"]["windows"] == 1
    assert out["before_event"]["windows"] == out["after_event"]["windows"] == 0
    assert sum(out["reliability"]["count"]) == H and out["reliability"]["frequency"][-1] == pytest.approx(
        out["reliability"]["confidence"][-1]
    )  # a perfect forecast is calibrated


def test_calibration_fitted_on_one_set_maps_another():
    prob = torch.tensor([0.92, 0.97, 0.95, 0.1])
    target = torch.tensor([0.0, 1.0, 0.5, 0.0])
    table = analysis.fit_calibration(prob, target, bins=10)
    assert (
        table[9] == pytest.approx(0.5) and table[1] == 0.0 and table[5] == pytest.approx(0.55)
    )  # empty: centre
    out = analysis.apply_calibration(table, torch.tensor([[0.99, 0.12], [0.5, 1.0]]))
    assert out.tolist() == [[pytest.approx(0.5), 0.0], [pytest.approx(0.55), pytest.approx(0.5)]]


def test_horizon_brier_masks_and_subsets():
    prob = torch.tensor([[0.5, 0.5], [0.2, 0.9]])
    target = torch.tensor([[0.0, 0.0], [0.0, 1.0]])
    mask = torch.tensor([[True, True], [True, False]])  # the last step of row 1 is not logged
    # Event [10, 12], H = 2: frame 5 is before it (5 + 2 < 10 - 2), frame 12 after it.
    curves = _curves(
        prob, target, mask, type_index=torch.tensor([0, 3]), frame=torch.tensor([5, 12]), event=(10, 12)
    )
    out = horizon_brier(curves, frame_dt=0.05)
    assert out["all"]["rollout"] == [pytest.approx((0.25 + 0.04) / 2), pytest.approx(0.25)]
    assert out["near_event"]["windows"] == 0 and out["near_event"]["rollout"] == [None, None]
    assert out["before_event"]["windows"] == out["after_event"]["windows"] == 1
    assert out["after_event"]["rollout"] == [pytest.approx(0.04), None]
    assert set(out["all"]["by_type"]) == {"interactive", "non-interactive"}
    assert out["at"]["step"] == 2 and out["at"]["seconds"] == 0.1  # the model's horizon is shorter than 3 s


@pytest.fixture(scope="module")
def trained_setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis")
    data = make_dummy_dataset(root / "data", num_frames=24)
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    torch.manual_seed(0)
    model = make_riskworld(cfg)
    path = save_checkpoint(
        root / "ckpt.pt",
        model=model,
        optimizer=None,
        config=cfg,
        epoch=0,
        step=0,
        best_metric=None,
        threshold=0.5,
        data_hash=dataset_hash(data),
        extra={"args": {"features": "none"}},
    )
    return root, data, path, model, cfg


def test_collect_risk_curves_rows_and_targets(trained_setup):
    _, data, _, model, cfg = trained_setup
    dataset = ClipDataset.from_config(data, cfg, split="test", progress=False)
    curves = collect_risk_curves(model, dataset, batch_size=7)
    R = curves["prob"].shape[0]
    assert curves["prob"].shape == curves["target"].shape == curves["mask"].shape == (R, cfg.horizon)
    assert model.training  # mode restored
    # One row per window of a clip with a risk actor in which that actor is a candidate.
    expected = 0
    for window in dataset.iterate_windows(64):
        risk = torch.tensor(
            [
                (dataset.annotations[c].risk_actor_ids or [-1])[0]
                for c in window.get(keys.WINDOW_CLIP).tolist()
            ]
        )
        expected += int(
            ((window.get(keys.OBJECT_ID) == risk.unsqueeze(-1)) & window.get(keys.OBJECT_MASK)).any(-1).sum()
        )
    assert R == expected > 0
    assert set(curves["type_index"].tolist()) <= {0, 1, 2}
    # R*_t in closed form from the annotation: exp(-(a - t)+ / T) for a - H <= t <= b, else 0.
    for i in range(R):
        annotation = dataset.annotations[int(curves["clip"][i])]
        a, b = annotation.event_interval
        t = int(curves["frame"][i])
        value = math.exp(-max(a - t, 0) / cfg.curve_decay) if a - cfg.horizon <= t <= b else 0.0
        assert float(curves["current_target"][i]) == pytest.approx(value, abs=1e-6)
    # The target rows are the windows' own targets: ≤ 1 and zero where the future is not logged.
    assert float(curves["target"].max()) <= 1.0 and not bool((curves["target"][~curves["mask"]] != 0).any())


@pytest.mark.slow
def test_cli_writes_analysis_and_figures(trained_setup, tmp_path, capsys):
    root, data, path, model, cfg = trained_setup
    out = tmp_path / "out"
    assert (
        analysis.main(["--checkpoint", str(path), "--data", str(data), "--out", str(out), "--no-progress"])
        == 0
    )
    printed = capsys.readouterr().out
    assert "Horizon-wise Brier" in printed and "| Range (10m) | recall |" in printed
    result = json.loads((out / "analysis.json").read_text())
    assert set(result) >= {
        "brier",
        "brier_recalibrated",
        "calibration",
        "separation",
        "distance",
        "threshold_sweep",
        "figures",
        "threshold",
    }
    assert result["calibration"]["fitted_on"] == "val" and len(result["calibration"]["table"]) == 20
    assert result["threshold"] == 0.5 and result["split"] == "test" and result["horizon"] == cfg.horizon
    assert set(result["distance"]) == {"RiskWorld", "Range (5m)", "Range (10m)"}
    assert set(result["separation"]) == {"interactive", "collision", "obstacle"}
    # The validation sweep chooses what the trainer's rule chooses.
    val = ClipDataset.from_config(data, cfg, split="val", progress=False)
    eta, f1 = choose_threshold(predict_clips(model, val, 64), data)
    assert result["threshold_sweep"]["val"]["best"] == {"threshold": eta, "all_f1": pytest.approx(f1)}
    assert result["threshold_sweep"]["chosen"] == 0.5
    for name in ("brier", "separation", "distance", "threshold"):
        png = out / result["figures"][name]
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_errors(trained_setup, tmp_path, capsys):
    _, data, _, _, _ = trained_setup
    with pytest.raises(FileNotFoundError, match="missing.pt: no such checkpoint"):
        analysis.main(
            ["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(data), "--out", str(tmp_path)]
        )
