"""RiskBench metrics: the published DSA / RRL numbers, a naive re-implementation, closed forms, CLI,
errors."""

import json
import math
import random
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.metrics import (
    ScenarioTruth,
    brier_score,
    evaluate_directory,
    evaluate_type,
    load_metadata,
    load_predictions,
    main,
    persistence_forecast,
    precision_recall_f1,
    same_actor,
    split_scenario_key,
)

FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "riskbench"
TYPES = ("interactive", "collision", "obstacle", "non-interactive")


def write_json(path: Path, data) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def write_metadata(root: Path, risk: dict, critical: dict, behavior: dict) -> Path:
    """``risk``/``critical``: {type: {key: ...}}; ``behavior``: {type: {basic: {variant: [a, b]}}}."""
    for scenario_type, entries in risk.items():
        write_json(root / "GT_risk" / f"{scenario_type}.json", entries)
    for scenario_type, entries in critical.items():
        write_json(root / "GT_critical_point" / f"{scenario_type}.json", entries)
    for scenario_type, entries in behavior.items():
        write_json(root / "behavior" / f"{scenario_type}.json", entries)
    return root


# --- the published numbers -------------------------------------------------------------------------


def percent(value: float) -> str:
    return f"{100 * value:.2f}%"


@pytest.fixture(scope="module")
def riskbench():
    if not FIXTURES.is_dir():
        pytest.skip(f"RiskBench fixtures not found at {FIXTURES}")
    return FIXTURES


@pytest.fixture(scope="module")
def interactive_truth(riskbench):
    return load_metadata(riskbench / "metadata", "interactive")


@pytest.mark.parametrize("method", ["DSA", "RRL"])
def test_reproduces_published_interactive_numbers(method, riskbench, interactive_truth):
    predictions = load_predictions(riskbench / "predictions" / method / "interactive.json")
    expected = json.loads((riskbench / "expected" / method / "interactive.json").read_text())
    got = evaluate_type(predictions, "interactive", interactive_truth)

    assert {k: got[k] for k in ("TP", "FN", "FP", "TN")} == expected["confusion matrix"]
    assert percent(got["recall"]) == expected["recall"]
    assert percent(got["precision"]) == expected["precision"]
    assert percent(got["accuracy"]) == expected["accuracy"]
    assert percent(got["f1"]) == expected["f1-Score"]
    assert got["PIC"] == pytest.approx(float(expected["PIC"]), abs=0.05 + 1e-9)
    assert f"{got['PIC']:.1f}" == expected["PIC"]
    for seconds in (1, 2, 3):
        assert percent(got[f"consistency_{seconds}s"]) == expected[f"Consistency_{seconds}s"]
    assert "FA" not in got


def test_published_directory_all_equals_interactive(riskbench, tmp_path):
    # Only interactive predictions exist: "all" pools that one type.
    out = tmp_path / "out.json"
    assert (
        main(
            [
                "--predictions",
                str(riskbench / "predictions" / "DSA"),
                "--metadata",
                str(riskbench / "metadata"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    result = json.loads(out.read_text())
    assert set(result) == {"interactive", "all"}
    assert result["all"]["TP"] == 3349 and percent(result["all"]["f1"]) == "28.97%"


# --- an independent, deliberately naive implementation -------------------------------------------------


def naive_metrics(pred_files: dict, meta_root: Path) -> dict:
    """Straight from the definitions in docs/metrics.md, re-reading the raw JSON files."""

    def read(*parts):
        with open(meta_root.joinpath(*parts)) as f:
            return json.load(f)

    def matches(actor, gt):
        a = int(actor) % 65536
        return a == gt or a + 65536 == gt

    def f1_of(tp, fp, fn):
        p = tp / (tp + fp + 0.00001)
        r = tp / (tp + fn + 0.00001)
        return 2 * p * r / (p + r + 0.00001)

    result = {}
    totals = [0, 0, 0, 0]
    for scenario_type, preds in pred_files.items():
        gt_risk = read("GT_risk", scenario_type + ".json")
        if scenario_type != "non-interactive":
            gt_crit = read("GT_critical_point", scenario_type + ".json")
        if scenario_type in ("interactive", "obstacle"):
            beh = read("behavior", scenario_type + ".json")
        TP = FP = FN = TN = 0
        pic_total = 0.0
        cons = {1: 1, 2: 1, 3: 1}
        frames_with_actors = 0
        frames_alarm = 0
        for key in preds:
            risk = gt_risk[key][0]
            if scenario_type == "interactive" or scenario_type == "obstacle":
                pieces = key.split("_")
                lo, hi = beh["_".join(pieces[:-3])]["_".join(pieces[-3:])]
            else:
                lo, hi = -(10**9), 10**9
            for frame in preds[key]:
                t = int(frame)
                tp = fp = fn = 0
                for actor in preds[key][frame]:
                    flag = preds[key][frame][actor]
                    truth = risk is not None and matches(actor, int(risk)) and lo <= t and t <= hi
                    if truth and flag:
                        tp = tp + 1
                    if truth and not flag:
                        fn = fn + 1
                    if not truth and flag:
                        fp = fp + 1
                    if not truth and not flag:
                        TN = TN + 1
                TP, FP, FN = TP + tp, FP + fp, FN + fn
                if len(preds[key][frame]) > 0:
                    frames_with_actors += 1
                    if True in preds[key][frame].values():
                        frames_alarm += 1
                    if scenario_type != "non-interactive" and t <= gt_crit[key]:
                        weight = math.exp(-(gt_crit[key] - t))
                        pic_total = pic_total - weight * math.log(f1_of(tp, fp, fn) + 0.00000001)
            if scenario_type != "non-interactive":
                T = gt_crit[key]
                for sec in (1, 2, 3):
                    ok = True
                    for back in range(20 * sec):
                        frame_preds = preds[key].get(str(T - back))
                        if frame_preds is not None and risk in frame_preds and frame_preds[risk] is False:
                            ok = False
                    if ok:
                        cons[sec] += 1
        p = TP / (TP + FP + 0.00001)
        r = TP / (TP + FN + 0.00001)
        entry = {
            "TP": TP,
            "FP": FP,
            "FN": FN,
            "TN": TN,
            "precision": p,
            "recall": r,
            "f1": f1_of(TP, FP, FN),
            "accuracy": (TP + TN) / (TP + TN + FP + FN + 0.00001),
        }
        if scenario_type == "non-interactive":
            entry["PIC"] = None
            entry["FA"] = frames_alarm / frames_with_actors if frames_with_actors else 0.0
            for sec in (1, 2, 3):
                entry[f"consistency_{sec}s"] = None
        else:
            entry["PIC"] = pic_total / len(preds)
            for sec in (1, 2, 3):
                entry[f"consistency_{sec}s"] = cons[sec] / (len(preds) + 1)
        result[scenario_type] = entry
        totals = [totals[0] + TP, totals[1] + FP, totals[2] + FN, totals[3] + TN]
    result["all"] = {
        "f1": f1_of(totals[0], totals[1], totals[2]),
        "TP": totals[0],
        "FP": totals[1],
        "FN": totals[2],
        "TN": totals[3],
    }
    return result


def random_benchmark(rng: random.Random, root: Path, n_scenarios: int = 7):
    """Random metadata and predictions for all four types under ``root``; returns the predictions."""
    risk, critical, behavior, preds = {}, {}, {}, {}
    weathers = ["ClearNoon_low_", "HardRainNoon_mid_", "CloudySunset_high_"]
    for scenario_type in TYPES:
        risk[scenario_type], critical[scenario_type], preds[scenario_type] = {}, {}, {}
        if scenario_type in ("interactive", "obstacle"):
            behavior[scenario_type] = {}
        for s in range(n_scenarios):
            basic = f"{rng.choice(['10', 'A6', 'B3'])}_i-1_{s}_c_f"
            weather = rng.choice(weathers)
            key = f"{basic}_{weather}"
            length = rng.randint(30, 90)
            base_id = rng.randint(1, 65535)
            gt_id = base_id + rng.choice([0, 0, 65536])  # GT ids ≥ 65536 exercise the modulo rule
            if scenario_type == "non-interactive":
                risk[scenario_type][key] = [None]
                critical[scenario_type][key] = [None]
            else:
                extra = [str(rng.randint(1, 65535)) for _ in range(rng.choice([0, 0, 3]))]
                risk[scenario_type][key] = [str(gt_id), *extra]
                critical[scenario_type][key] = rng.randint(1, length + 10)
            if scenario_type in ("interactive", "obstacle"):
                a = rng.randint(0, length)
                b = rng.randint(a, length + 5)
                behavior[scenario_type].setdefault(basic, {})[weather] = [a, b]
            # actors: the risk actor under one or two spellings (±65536), distractors, a ≥ 65536 distractor
            risk_spellings = [str(base_id), str(base_id + 65536)]
            others = [str(rng.randint(1, 65535)) for _ in range(rng.randint(1, 4))] + [
                str(rng.randint(65536, 10**6))
            ]
            actors = rng.sample(risk_spellings, rng.randint(1, 2)) + others
            p_true = rng.random()
            frames = {}
            for t in range(1, length + 1):
                u = rng.random()
                if u < 0.1:
                    frames[str(t)] = {}
                elif u < 0.15:
                    continue  # frame missing altogether
                else:
                    listed = [x for x in actors if rng.random() < 0.8]
                    frames[str(t)] = {x: rng.random() < p_true for x in listed}
            preds[scenario_type][key] = frames
    write_metadata(root, risk, critical, behavior)
    return preds


def assert_results_close(got: dict, want: dict):
    assert set(got) == set(want)
    for scenario_type, entry in want.items():
        assert set(got[scenario_type]) == set(entry), scenario_type
        for name, value in entry.items():
            if value is None or isinstance(value, int):
                assert got[scenario_type][name] == value, (scenario_type, name)
            else:
                assert got[scenario_type][name] == pytest.approx(value, abs=1e-6), (scenario_type, name)


@pytest.mark.parametrize("seed", range(6))
def test_matches_naive_reimplementation(seed, tmp_path):
    rng = random.Random(seed)
    preds = random_benchmark(rng, tmp_path / "metadata")
    for scenario_type, data in preds.items():
        write_json(tmp_path / "predictions" / f"{scenario_type}.json", data)
    got = evaluate_directory(tmp_path / "predictions", tmp_path / "metadata")
    assert_results_close(got, naive_metrics(preds, tmp_path / "metadata"))


def test_random_benchmark_exercises_the_rules(tmp_path):
    # The generator must hit positives, ids ≥ 65536 and empty frames, or the comparison above is weak.
    preds = random_benchmark(random.Random(0), tmp_path / "metadata")
    results = {t: evaluate_type(preds[t], t, tmp_path / "metadata") for t in TYPES}
    assert all(results[t]["TP"] > 0 for t in ("interactive", "collision", "obstacle"))
    assert results["non-interactive"]["FP"] > 0 and results["non-interactive"]["TP"] == 0
    flat = [
        (f, a) for t in TYPES for s in preds[t].values() for f, acts in s.items() for a in (acts or {"": 0})
    ]
    assert any(a and int(a) >= 65536 for _, a in flat)
    assert any(not acts for t in TYPES for s in preds[t].values() for acts in s.values())


def test_a_subset_of_types_pools_only_those(tmp_path):
    preds = random_benchmark(random.Random(7), tmp_path / "metadata", n_scenarios=3)
    for scenario_type in ("collision", "non-interactive"):
        write_json(tmp_path / "predictions" / f"{scenario_type}.json", preds[scenario_type])
    got = evaluate_directory(tmp_path / "predictions", tmp_path / "metadata")
    assert set(got) == {"collision", "non-interactive", "all"}
    assert got["all"]["FP"] == got["collision"]["FP"] + got["non-interactive"]["FP"]
    assert_results_close(
        got, naive_metrics({t: preds[t] for t in ("collision", "non-interactive")}, tmp_path / "metadata")
    )


# --- closed forms ---------------------------------------------------------------------------------


def test_confusion_counts_by_hand():
    # Interactive, risk "5", window [2, 3]. Frame 1 is outside the window: flagging 5 there is an FP.
    truth = {"s": ScenarioTruth("5", 5, (2, 3), 3)}
    preds = {
        "s": {
            "1": {"5": True, "6": False},  # FP, TN
            "2": {"5": True, "6": True},  # TP, FP
            "3": {"5": False, "6": False},  # FN, TN
            "4": {"5": False},  # TN (after the window)
            "5": {},  # nothing
        }
    }
    out = evaluate_type(preds, "interactive", truth)
    assert (out["TP"], out["FP"], out["FN"], out["TN"]) == (1, 2, 1, 3)
    assert out["precision"] == pytest.approx(1 / 3, abs=1e-4)
    assert out["recall"] == pytest.approx(1 / 2, abs=1e-4)
    assert out["f1"] == pytest.approx(0.4, abs=1e-4)
    assert out["accuracy"] == pytest.approx(4 / 7, abs=1e-4)


def test_modulo_id_rule_and_first_obstacle_id(tmp_path):
    assert same_actor("70000", 4464) and same_actor("4464", 70000) and same_actor(4464, 4464)
    assert not same_actor("4465", 4464)
    assert not same_actor("131072", 131072)  # RiskBench's rule, kept: GT ids ≥ 131072 never match
    meta = write_metadata(
        tmp_path,
        risk={"obstacle": {"b_1_W_low_": ["70000", "9", "10"]}},
        critical={"obstacle": {"b_1_W_low_": 5}},
        behavior={"obstacle": {"b_1": {"W_low_": [0, 10]}}},
    )
    # 4464 ≡ 70000 (mod 65536) counts; the second and third obstacle ids do not.
    out = evaluate_type({"b_1_W_low_": {"1": {"4464": True, "9": True, "10": False}}}, "obstacle", meta)
    assert (out["TP"], out["FP"], out["FN"], out["TN"]) == (1, 1, 0, 1)


def test_collision_window_is_the_whole_clip():
    truth = {"c": ScenarioTruth("3", 3, None, 50)}
    out = evaluate_type(
        {"c": {"1": {"3": True}, "500": {"3": False}, "1500": {"3": True}}}, "collision", truth
    )
    assert (out["TP"], out["FN"], out["FP"]) == (2, 1, 0)


def test_pic_by_hand():
    # T = 3. Frame 1: risk flagged and a false alarm (tp 1, fp 1); frame 2: empty, skipped;
    # frame 3: risk missed (tp 0, fn 1, F1 = 0); frame 4 is after T, excluded.
    truth = {"c": ScenarioTruth("7", 7, None, 3), "d": ScenarioTruth("1", 1, None, 1)}
    preds = {
        "c": {"1": {"7": True, "8": True}, "2": {}, "3": {"7": False}, "4": {"7": True}},
        "d": {"1": {"1": True}},  # tp 1: F1 ≈ 1
    }
    p1, r1 = 1 / 2.00001, 1 / 1.00001
    f1_frame1 = 2 * p1 * r1 / (p1 + r1 + 1e-5)  # ≈ 0.66666
    p2 = r2 = 1 / 1.00001
    f1_d = 2 * p2 * r2 / (p2 + r2 + 1e-5)
    pic_c = -math.exp(-2) * math.log(f1_frame1 + 1e-8) - math.exp(0) * math.log(0 + 1e-8)
    pic_d = -math.log(f1_d + 1e-8)
    expected = (pic_c + pic_d) / 2
    assert expected == pytest.approx((0.1353353 * 0.4054801 + 18.4206807 + 1.5e-5) / 2, abs=1e-5)
    assert evaluate_type(preds, "collision", truth)["PIC"] == pytest.approx(expected, abs=1e-9)


def test_false_alarm_rate_by_hand(tmp_path):
    meta = write_metadata(
        tmp_path, risk={"non-interactive": {"a_W_low_": [None], "b_W_low_": [None]}}, critical={}, behavior={}
    )
    preds = {
        "a_W_low_": {"1": {"4": False, "5": True}, "2": {"4": False}, "3": {}},
        "b_W_low_": {"1": {"6": False}, "2": {"6": True, "7": True}},
    }
    out = evaluate_type(preds, "non-interactive", meta)
    assert out["FA"] == pytest.approx(2 / 4)  # 4 frames list actors (the empty one is not counted), 2 alarm
    assert (out["TP"], out["FP"], out["FN"], out["TN"]) == (0, 3, 0, 3)
    assert out["PIC"] is None and out["consistency_1s"] is None
    assert out["f1"] == 0.0 and out["accuracy"] == pytest.approx(0.5, abs=1e-4)


def test_consistency_by_hand():
    # T = 100. "a": False 25 frames before T (frame 75) → consistent over 1 s only.
    # "b": always True → consistent everywhere. "c": False at T itself → never consistent.
    # "d": no entry for the risk id at all → consistent (missing entries are allowed).
    # "e": False only after T and 60+ frames before it → consistent.
    truth = {k: ScenarioTruth("9", 9, None, 100) for k in "abcde"}
    full = {str(t): {"9": True} for t in range(1, 121)}
    preds = {
        "a": {**full, "75": {"9": False}},
        "b": full,
        "c": {**full, "100": {"9": False}},
        "d": {str(t): {"8": False} for t in range(1, 121)},
        "e": {**full, "101": {"9": False}, "40": {"9": False}},
    }
    out = evaluate_type(preds, "collision", truth)
    assert out["consistency_1s"] == pytest.approx((1 + 4) / 6)
    assert out["consistency_2s"] == pytest.approx((1 + 3) / 6)
    assert out["consistency_3s"] == pytest.approx((1 + 3) / 6)
    # The consistency looks the exact key up: the same actor spelt +65536 is "missing", not False.
    alias = evaluate_type({"c": {"100": {str(9 + 65536): False}}}, "collision", {"c": truth["c"]})
    assert alias["consistency_1s"] == 1.0 and alias["FN"] == 1


def test_helpers():
    assert split_scenario_key("10_i-1_1_c_f_f_1_rl_ClearSunset_low_") == (
        "10_i-1_1_c_f_f_1_rl",
        "ClearSunset_low_",
    )
    assert precision_recall_f1(0, 5, 5) == (0.0, 0.0, 0.0)


# --- Brier score --------------------------------------------------------------------------------


def test_brier_score_matches_a_loop():
    g = torch.Generator().manual_seed(0)
    prob = torch.rand(3, 4, 5, generator=g)
    target = (torch.rand(3, 4, 5, generator=g) > 0.5).float()
    mask = torch.rand(3, 4, 5, generator=g) > 0.3
    mask[..., 4] = False
    got = brier_score(prob, target, mask)
    assert got.shape == (5,)
    for k in range(4):
        errors = [(prob[b, n, k] - target[b, n, k]) ** 2 for b in range(3) for n in range(4) if mask[b, n, k]]
        assert got[k].item() == pytest.approx(sum(errors).item() / len(errors), abs=1e-6)
    assert torch.isnan(got[4])
    torch.testing.assert_close(brier_score(prob, target), (prob - target).square().mean(dim=(0, 1)))
    with pytest.raises(ValueError):
        brier_score(prob, target[..., :2])


def test_persistence_forecast():
    current = torch.tensor([[0.1, 0.7]])
    forecast = persistence_forecast(current, 4)
    assert forecast.shape == (1, 2, 4)
    torch.testing.assert_close(forecast[0, 1], torch.full((4,), 0.7))
    forecast[0, 0, 0] = 1.0  # a copy, not a view
    assert current[0, 0] == pytest.approx(0.1)
    target = torch.tensor([[[0.0, 0.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]]])
    torch.testing.assert_close(
        brier_score(persistence_forecast(current, 4), target), torch.tensor([0.05, 0.05, 0.45, 0.45])
    )
    with pytest.raises(ValueError):
        persistence_forecast(current, 0)


# --- CLI -------------------------------------------------------------------------------------------


@pytest.fixture
def tiny_benchmark(tmp_path):
    meta = write_metadata(
        tmp_path / "meta",
        risk={"interactive": {"b_1_W_low_": ["5"]}, "non-interactive": {"n_1_W_low_": [None]}},
        critical={"interactive": {"b_1_W_low_": 2}, "non-interactive": {"n_1_W_low_": [None]}},
        behavior={"interactive": {"b_1": {"W_low_": [1, 2]}}},
    )
    preds = tmp_path / "preds"
    write_json(preds / "interactive.json", {"b_1_W_low_": {"1": {"5": True, "6": False}, "2": {"5": True}}})
    write_json(preds / "non-interactive.json", {"n_1_W_low_": {"1": {"3": True}, "2": {"3": False}}})
    return preds, meta


def test_cli_end_to_end(tiny_benchmark, tmp_path, capsys):
    preds, meta = tiny_benchmark
    out = tmp_path / "results" / "metrics.json"
    assert main(["--predictions", str(preds), "--metadata", str(meta), "--out", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written == json.loads(capsys.readouterr().out)
    assert set(written) == {"interactive", "non-interactive", "all"}
    inter = written["interactive"]
    assert list(inter) == [
        "TP",
        "FP",
        "FN",
        "TN",
        "precision",
        "recall",
        "f1",
        "accuracy",
        "PIC",
        "consistency_1s",
        "consistency_2s",
        "consistency_3s",
    ]
    assert (inter["TP"], inter["FP"], inter["FN"], inter["TN"]) == (2, 0, 0, 1)
    assert inter["consistency_1s"] == 1.0
    non = written["non-interactive"]
    assert non["FA"] == 0.5 and non["PIC"] is None and non["FP"] == 1
    assert written["all"] == {
        "f1": pytest.approx(precision_recall_f1(2, 1, 0)[2]),
        "TP": 2,
        "FP": 1,
        "FN": 0,
        "TN": 2,
    }
    assert [p.name for p in out.parent.iterdir()] == ["metrics.json"]  # no temp file left behind


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--predictions" in text and "--metadata" in text and "--out" in text


def test_cli_errors_exit_with_a_message(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # as `python -m torchrl_riskworld.evaluation.metrics` runs it
        run_main(main, ["--predictions", str(tmp_path / "nope"), "--metadata", str(tmp_path)])
    assert exc.value.code == 2
    assert str(tmp_path / "nope") in capsys.readouterr().err


def test_cli_as_a_module(tiny_benchmark):
    preds, meta = tiny_benchmark
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "torchrl_riskworld.evaluation.metrics",
            "--predictions",
            str(preds),
            "--metadata",
            str(meta),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(result.stdout)["interactive"]["TP"] == 2


# --- errors -------------------------------------------------------------------------------------


def test_missing_metadata_file_names_the_path(tiny_benchmark):
    preds, meta = tiny_benchmark
    (meta / "behavior" / "interactive.json").unlink()
    with pytest.raises(FileNotFoundError, match="behavior"):
        evaluate_directory(preds, meta)
    with pytest.raises(FileNotFoundError, match="GT_risk"):
        load_metadata(meta, "collision")
    with pytest.raises(FileNotFoundError, match="no-such-dir"):
        load_metadata(meta / "no-such-dir", "collision")


def test_missing_or_empty_predictions_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing-dir"):
        evaluate_directory(tmp_path / "missing-dir", tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty"):
        evaluate_directory(tmp_path / "empty", tmp_path)


def test_malformed_json_names_the_file(tiny_benchmark):
    preds, meta = tiny_benchmark
    (preds / "interactive.json").write_text('{"b_1_W_low_": {"1": ')
    with pytest.raises(ValueError, match="interactive.json"):
        evaluate_directory(preds, meta)
    (meta / "GT_risk" / "non-interactive.json").write_text("not json")
    with pytest.raises(ValueError, match="GT_risk"):
        load_metadata(meta, "non-interactive")
    (meta / "GT_risk" / "non-interactive.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="GT_risk"):
        load_metadata(meta, "non-interactive")


def test_malformed_predictions_structure(tiny_benchmark):
    _, meta = tiny_benchmark
    with pytest.raises(ValueError, match="frame"):
        evaluate_type({"b_1_W_low_": {"one": {"5": True}}}, "interactive", meta)
    with pytest.raises(ValueError, match="b_1_W_low_"):
        evaluate_type({"b_1_W_low_": [1, 2]}, "interactive", meta)
    with pytest.raises(ValueError, match="scenario type"):
        evaluate_type({}, "highway", meta)


def test_unknown_scenario_is_named(tiny_benchmark):
    _, meta = tiny_benchmark
    with pytest.raises(ValueError, match="ghost_W_low_"):
        evaluate_type({"ghost_W_low_": {"1": {"5": True}}}, "interactive", meta)


def test_scenario_without_behaviour_window_is_named(tiny_benchmark):
    _, meta = tiny_benchmark
    write_json(meta / "GT_risk" / "interactive.json", {"b_1_W_low_": ["5"], "b_2_W_low_": ["5"]})
    write_json(meta / "GT_critical_point" / "interactive.json", {"b_1_W_low_": 2, "b_2_W_low_": 2})
    with pytest.raises(ValueError, match="b_2_W_low_"):
        evaluate_type({"b_2_W_low_": {"1": {"5": True}}}, "interactive", meta)


# --- strict input ------------------------------------------------------------------------------------


@pytest.mark.parametrize("flag", ["NaN", '"false"', "0.01", "1", "0", "null", "[true]"])
def test_only_json_booleans_are_flags(tiny_benchmark, flag):
    preds, meta = tiny_benchmark
    (preds / "interactive.json").write_text('{"b_1_W_low_": {"1": {"5": true, "6": ' + flag + "}}}")
    with pytest.raises(
        ValueError,
        match=r"scenario 'b_1_W_low_', frame '1', actor '6': the flag .* is not a JSON "
        r"boolean",
    ):
        evaluate_directory(preds, meta)
    with pytest.raises(ValueError, match="not a JSON boolean"):  # in memory as well
        evaluate_type({"b_1_W_low_": {"1": {"5": 0.01}}}, "interactive", meta)


@pytest.mark.parametrize(
    "frames, match",
    [
        ('"1": {"5": true}, "0001": {"5": false}', r"lists frame 1 twice \(as '1' and '0001'\)"),
        ('"1": {"5": true}, "1": {"5": false}', r"lists frame 1 twice \(as '1' and '1'\)"),
        ('"1": {"5": true, "05": false}', r"frame '1' lists actor 5 twice \(as '5' and '05'\)"),
        ('"1.0": {"5": true}', r"frame key '1.0' that is not a non-negative decimal integer"),
        ('"-1": {"5": true}', r"frame key '-1'"),
    ],
)
def test_a_key_given_twice_is_an_error_not_the_later_one_winning(tiny_benchmark, frames, match):
    preds, meta = tiny_benchmark
    (preds / "interactive.json").write_text('{"b_1_W_low_": {' + frames + "}}")
    with pytest.raises(ValueError, match=match):
        load_predictions(preds / "interactive.json")


def test_a_scenario_given_twice_is_an_error(tiny_benchmark):
    preds, _ = tiny_benchmark
    (preds / "interactive.json").write_text('{"b_1_W_low_": {"1": {}}, "b_1_W_low_": {"2": {}}}')
    with pytest.raises(ValueError, match="scenario 'b_1_W_low_' is listed twice"):
        load_predictions(preds / "interactive.json")


def test_riskbench_predictions_still_load_exactly(riskbench):
    predictions = load_predictions(riskbench / "predictions" / "DSA" / "interactive.json")
    raw = json.loads((riskbench / "predictions" / "DSA" / "interactive.json").read_text())
    assert predictions == {s: {int(t): a for t, a in frames.items()} for s, frames in raw.items()}


# --- --data: the predictions against the dataset they were made for ---------------------------------


@pytest.fixture
def dataset_predictions(tmp_path):
    """A dummy dataset (clips of frames 1..6) and predictions listing every frame of every test clip."""
    from torchrl_riskworld.evaluation.coverage import clip_spans
    from torchrl_riskworld.testing import make_dummy_dataset

    data = make_dummy_dataset(tmp_path / "data", num_frames=6)
    preds = tmp_path / "preds"
    for scenario_type, clips in clip_spans(data).items():
        tests = {
            name: {str(t): {} for t in range(span.first, span.last + 1)}
            for name, span in clips.items()
            if span.split == "test"
        }
        write_json(preds / f"{scenario_type}.json", tests)
    return data, preds


def _metrics(argv, capsys) -> tuple[dict, str]:
    assert main(argv) == 0
    captured = capsys.readouterr()
    return json.loads(captured.out), captured.err


def test_data_checks_a_complete_prediction_set_quietly(dataset_predictions, capsys):
    data, preds = dataset_predictions
    results, err = _metrics(["--predictions", str(preds), "--data", str(data)], capsys)  # --metadata: --data
    assert err == "" and results["coverage"] == {
        "splits": ["test"],
        "missing_scenarios": {},
        "missing_frames": {},
    }
    without, _ = _metrics(["--predictions", str(preds), "--metadata", str(data)], capsys)
    assert "coverage" not in without and without["all"] == results["all"]


def test_data_refuses_frames_past_a_clips_end(dataset_predictions):
    data, preds = dataset_predictions
    path = preds / "interactive.json"
    predictions = json.loads(path.read_text())
    name = next(iter(predictions))
    predictions[name]["7"] = {}  # the clip ends at frame 6
    write_json(path, predictions)
    main(["--predictions", str(preds), "--metadata", str(data)])  # RiskBench's rules alone count it
    with pytest.raises(
        ValueError,
        match=rf"interactive scenario '{name}': frame 7 is outside its clip's frames "
        r"\[1, 6\]",
    ):
        main(["--predictions", str(preds), "--data", str(data)])


def test_data_reports_missing_frames_and_scenarios(dataset_predictions, capsys):
    data, preds = dataset_predictions
    (preds / "collision.json").unlink()
    path = preds / "interactive.json"
    predictions = json.loads(path.read_text())
    name = next(iter(predictions))
    del predictions[name]["3"], predictions[name]["4"]
    write_json(path, predictions)
    results, err = _metrics(["--predictions", str(preds), "--data", str(data)], capsys)
    assert results["coverage"]["missing_scenarios"] == {"collision": ["dummy-9_00000_s9_clear_"]}
    assert results["coverage"]["missing_frames"] == {"interactive": {name: 2}}
    assert "collision: 1 scenario(s) of test not predicted" in err and "interactive: 2 frame(s)" in err
    # predictions of the test split checked against val: the test scenarios are no val clips
    with pytest.raises(
        ValueError,
        match=r"is a clip of type interactive in split test: not among the interactive "
        r"clips of the splits \['val'\]",
    ):
        main(["--predictions", str(preds), "--data", str(data), "--split", "val"])


def test_the_split_modules_names_are_importable_from_metrics_and_the_face():
    import torchrl_riskworld.evaluation as face
    from torchrl_riskworld.evaluation import ground_truth, metrics, prediction_files, risk_curve

    for name in metrics.__all__:
        assert hasattr(metrics, name), name
    for module in (ground_truth, prediction_files, risk_curve):
        for name in set(module.__all__) & set(metrics.__all__):
            assert getattr(metrics, name) is getattr(module, name), name
    for name in ("brier_score", "evaluate_type", "load_metadata", "load_predictions", "persistence_forecast"):
        assert getattr(face, name) is getattr(metrics, name), name
