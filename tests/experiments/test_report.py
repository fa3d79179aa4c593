import pytest

from torchrl_riskworld import ABLATIONS
from torchrl_riskworld.evaluation.tables import metrics_by_split, riskbench_table, riskbench_tables
from torchrl_riskworld.experiments.report import (
    ABLATION_LABELS,
    ablation_table,
    targets_table,
    threshold_table,
)


def metrics(f1, fa=0.01):
    out = {
        t: {"f1": f1, "precision": f1, "recall": f1, "PIC": 1.0}
        for t in ("interactive", "collision", "obstacle")
    }
    return out | {"non-interactive": {"FA": fa}, "all": {"f1": f1}}


def test_ablation_table_follows_the_paper_order_with_the_full_model_last():
    results = {name: metrics(0.1 * (i + 1)) for i, name in enumerate(ABLATIONS)}
    lines = ablation_table(results).splitlines()
    assert lines[0] == "| Variant | I | C | O | N (FA) | All |"
    names = [line.split(" | ")[0].lstrip("| ") for line in lines[2:]]
    assert names[-1] == "RiskWorld" and names[:-1] == [ABLATION_LABELS[n] for n in ABLATIONS if n != "full"]
    assert (
        lines[-1] == "| RiskWorld | 10.0 | 10.0 | 10.0 | 1.0 | 10.0 |"
    )  # "full" is the first of ABLATIONS: f1 0.1


def test_ablation_table_lists_skipped_variants_and_refuses_unknown_names():
    table = ablation_table({"full": metrics(0.5)}, {"no_world_features": "same config as RiskWorld"})
    assert "| w/o world features (same config as RiskWorld) | - | - | - | - | - |" in table
    with pytest.raises(ValueError, match="unknown ablation"):
        ablation_table({"no_such_variant": metrics(0.5)})


def test_riskbench_table_keeps_its_layout():
    table = riskbench_table({"RiskWorld": metrics(0.5) | {"threshold": 0.4}})
    assert (
        table.splitlines()[2]
        == "| RiskWorld | 50.0 | 50.0 | 1.0 | 50.0 | 50.0 | 1.0 | 50.0 | 50.0 | 1.0 | 1.0 | 50.0 |"
    )


def test_riskbench_tables_one_per_split_and_the_parameters_once():
    ttc = metrics(0.3) | {
        "parameters": {"tau": 2.5, "chosen_on": "val", "val_all_f1": 0.4, "grid": [1.0, 2.5]}
    }
    by_split = {"test": {"Kalman": metrics(0.2), "TTC rule": ttc}, "test_novel": {"TTC rule": ttc}}
    text = riskbench_tables(by_split)
    assert text.startswith("### test\n\n| Method |") and "\n### test_novel\n" in text
    assert text.count("- TTC rule: tau = 2.5 (chosen on val, where All F1 = 40.0 %)") == 1
    assert "| Kalman | 20.0 |" in text and "grid" not in text


def test_metrics_by_split_reads_both_layouts():
    one = {"Kalman": metrics(0.2)}
    assert metrics_by_split(one) == {"test": one}
    assert metrics_by_split({"splits": {"test_novel": one}}) == {"test_novel": one}


def test_threshold_table_plateau_is_the_contiguous_run_around_the_best():
    sweep = {
        "thresholds": [0.1, 0.2, 0.3, 0.4, 0.5],
        "all_f1": [0.795, 0.5, 0.79, 0.8, 0.792],
        "FA": [0.5, 0.4, 0.3, 0.2, 0.1],
        "best": {"threshold": 0.4, "all_f1": 0.8},
    }
    row = threshold_table({"val": sweep, "chosen": 0.4}).splitlines()[-1]
    assert row == "| val | 0.40 | 80.0 | 20.0 | 0.40 | 80.0 | 0.30–0.50 |"


def test_targets_table_states_what_is_met():
    table = targets_table(
        {"RiskWorld": metrics(0.55, 0.03), "Kalman": metrics(0.5), "Range (5m)": metrics(0.2)}
    )
    assert "| All F1 ≥ best rule baseline + 10 | 55.0 vs Kalman 50.0 (+5.0) | not met |" in table
    assert "| Non-interactive FA ≤ 2 % | 3.0 | not met |" in table
    at = {
        "seconds": 0.4,
        "step": 8,
        "requested_seconds": 3.0,
        "rollout": 0.1,
        "persistence": 0.2,
        "reduction": 0.5,
        "beats_persistence": True,
    }
    table = targets_table({"RiskWorld": metrics(0.9)}, {"brier": {"at": at}})
    assert "0.100 vs 0.200 at 0.4 s (the model's horizon; 3 s asked) | met at 0.4 s only |" in table
    worse = at | {"rollout": 0.3, "beats_persistence": False}
    table = targets_table(
        {"RiskWorld": metrics(0.9)},
        {"brier": {"at": worse}, "brier_recalibrated": {"at": at}, "calibration": {"fitted_on": "val"}},
    )
    assert "| 0.300 vs 0.200 at 0.4 s (the model's horizon; 3 s asked) | not met |" in table
    assert "| (same, curve recalibrated on val) | 0.100 vs 0.200 at 0.4 s | met at 0.4 s only |" in table
