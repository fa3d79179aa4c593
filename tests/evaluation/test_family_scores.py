"""RiskBench's metrics per behaviour family, from the predictions an evaluation command wrote."""

import json

import pytest

from tests.evaluation.lookalike_clips import DECISION_FRAME, T, lookalike_dataset
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.evaluation.clip_scoring import load_clips
from torchrl_riskworld.evaluation.family_scores import EVERY_FAMILY, family_scores, main, split_by_family


def _write_predictions(data, results):
    # Family "exact" flags its risk actor in exactly its labelled frames; family "blind" flags nothing.
    predictions = {}
    for _, annotation in load_clips(data, "test"):
        exact = annotation.extra["family"] == "exact"
        risk = str(annotation.risk_actor_ids[0]) if annotation.risk_actor_ids else None
        frames = {
            frame: {str(i): exact and str(i) == risk and DECISION_FRAME <= frame <= T for i in range(3)}
            for frame in range(1, T + 1)
        }
        predictions.setdefault(annotation.scenario_type, {})[annotation.name] = frames
    for scenario_type, scenarios in predictions.items():
        write_json_atomic(results / "test" / "m" / f"{scenario_type}.json", scenarios)


def test_each_family_is_scored_on_its_own_clips(tmp_path, capsys):
    data = lookalike_dataset(tmp_path / "data", per_split=2, families=("exact", "blind"))
    results = tmp_path / "run"
    _write_predictions(data, results)
    scores = family_scores(results, data)["test"]["m"]
    assert scores["exact"]["all"]["f1"] == pytest.approx(1.0, abs=1e-4)
    # Flagged from t_d, half a second before the ego reacts: read back from the files, frames are ints.
    assert scores["exact"]["interactive"]["pre_reaction_recall"] == 1.0
    assert scores["blind"]["all"]["f1"] == 0.0 and scores["blind"]["all"]["FN"] > 0
    assert scores["exact"]["all"]["TP"] == scores[EVERY_FAMILY]["all"]["TP"]  # the whole split together
    assert 0.0 < scores[EVERY_FAMILY]["all"]["f1"] < 1.0
    out = tmp_path / "families.json"
    assert main(["--data", str(data), "--results", str(results), "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| m | 0.0 | 100.0 |" in table and "(all families) All-F1" in table
    assert json.loads(out.read_text())["test"]["m"]["exact"]["all"]["f1"] == pytest.approx(1.0, abs=1e-4)


def test_a_prediction_of_another_dataset_is_refused():
    with pytest.raises(ValueError, match="'elsewhere' .* is not a clip of the dataset"):
        split_by_family({"interactive": {"elsewhere": {}}}, {"here": "f"})


def test_no_predictions_is_an_error(tmp_path):
    data = lookalike_dataset(tmp_path / "data", per_split=1)
    with pytest.raises(FileNotFoundError, match="no predictions"):
        family_scores(tmp_path / "empty", data)
