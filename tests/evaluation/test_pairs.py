"""Scored pairs and the threshold sweep behind choose_threshold and the analysis' threshold figure."""

import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.evaluation import predict
from torchrl_riskworld.evaluation.metrics import ScenarioTruth, evaluate_type, precision_recall_f1
from torchrl_riskworld.evaluation.pairs import DEFAULT_GRID, Pairs, pairs, threshold_sweep
from torchrl_riskworld.evaluation.predict import choose_threshold, threshold_predictions
from torchrl_riskworld.experiments import analysis

NON_INTERACTIVE = ScenarioTruth(None, None, None, None)


def random_scores(generator):
    # Two scenarios per type, 6 frames, 3 actors ("7" is the risk actor where there is one).
    truth, scores = {}, {}
    for scenario_type in keys.SCENARIO_TYPES:
        truth[scenario_type], scores[scenario_type] = {}, {}
        for s in range(2):
            name = f"{scenario_type}-{s}"
            if scenario_type == "non-interactive":
                truth[scenario_type][name] = NON_INTERACTIVE
            else:
                window = None if scenario_type == "collision" else (2, 4)
                truth[scenario_type][name] = ScenarioTruth("7", 7, window, 4)
            scores[scenario_type][name] = {
                frame: {
                    actor: float(torch.rand((), generator=generator))
                    for actor in ("7", "8", "9")[: 1 + frame % 3]
                }
                for frame in range(1, 7)
            }
    return scores, truth


def test_threshold_sweep_equals_the_metrics_of_thresholded_predictions():
    scores, truth = random_scores(torch.Generator().manual_seed(0))
    grid = [0.1, 0.35, 0.5, 0.8]
    sweep = threshold_sweep(pairs(scores, truth=truth), grid)
    for i, eta in enumerate(grid):
        totals = [0, 0, 0]
        for scenario_type in keys.SCENARIO_TYPES:
            m = evaluate_type(
                threshold_predictions(scores[scenario_type], eta), scenario_type, truth[scenario_type]
            )
            assert sweep["f1"][scenario_type][i] == pytest.approx(m["f1"])
            totals = [totals[0] + m["TP"], totals[1] + m["FP"], totals[2] + m["FN"]]
            if scenario_type == "non-interactive":
                assert sweep["FA"][i] == pytest.approx(m["FA"])
        assert sweep["all_f1"][i] == pytest.approx(precision_recall_f1(*totals)[2])
    best = max(range(len(grid)), key=lambda i: (sweep["all_f1"][i], -i))
    assert sweep["best"] == {"threshold": grid[best], "all_f1": sweep["all_f1"][best]}


def test_pairs_refuse_unknown_scenarios_and_missing_distances():
    truth = {"collision": {"s": ScenarioTruth("7", 7, None, 2)}}
    with pytest.raises(ValueError, match="'t' is not in the metadata"):
        pairs({"collision": {"t": {1: {"7": 0.5}}}}, truth=truth)
    with pytest.raises(ValueError, match="no distance for actor 8"):
        pairs({"collision": {"s": {1: {"7": 0.5, "8": 0.1}}}}, truth=truth, distances={"s": {1: {"7": 3.0}}})
    with pytest.raises(ValueError, match="metadata_dir or truth"):
        pairs({"collision": {}})


def test_choose_threshold_is_the_sweeps_best(tmp_path, monkeypatch):
    scores, truth = random_scores(torch.Generator().manual_seed(1))
    monkeypatch.setattr("torchrl_riskworld.evaluation.pairs.load_metadata", lambda _dir, t: truth[t])
    grid = [0.2, 0.4, 0.6]
    best = threshold_sweep(pairs(scores, truth=truth), grid)["best"]
    assert choose_threshold(scores, tmp_path, grid=grid) == (best["threshold"], best["all_f1"])
    with pytest.raises(ValueError, match="at least one"):
        choose_threshold(scores, tmp_path, grid=[])


def test_names_stay_importable_where_they_were():
    assert analysis.Pairs is Pairs and analysis.pairs is pairs and analysis.threshold_sweep is threshold_sweep
    assert predict.DEFAULT_GRID is DEFAULT_GRID and DEFAULT_GRID[0] == 0.01 and DEFAULT_GRID[-1] == 0.99
