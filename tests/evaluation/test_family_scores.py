"""RiskBench's metrics per behaviour family, from the predictions an evaluation command wrote."""

import json

import pytest

from tests.evaluation.lookalike_clips import (
    CUE_END_FRAME,
    DECISION_FRAME,
    REACTION_FRAME,
    T,
    lookalike_dataset,
)
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.evaluation.clip_scoring import load_clips
from torchrl_riskworld.evaluation.family_scores import (
    BRANCH_BLIND,
    EVERY_FAMILY,
    decision_span,
    family_scores,
    main,
    split_by_family,
    within_spans,
)


def _write_predictions(data, results, first=None):
    # Family "exact" flags its risk actor from `first` (default t_d: exactly its labelled frames) to the
    # end; family "blind" flags nothing.
    first = {"exact": DECISION_FRAME} if first is None else first
    predictions = {}
    for _, annotation in load_clips(data, "test"):
        start = first.get(annotation.extra["family"])
        risk = str(annotation.risk_actor_ids[0]) if annotation.risk_actor_ids else None
        frames = {
            frame: {str(i): start is not None and str(i) == risk and start <= frame <= T for i in range(3)}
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


def test_the_decision_span_scores_the_frames_from_t_d_until_the_cue_ends_or_the_ego_reacts(tmp_path, capsys):
    data = lookalike_dataset(tmp_path / "data", per_split=2, families=("early", "late"), recorded=True)
    results = tmp_path / "run"
    # "early" flags the risk actor from t_d, "late" only once the ego reacts (as a present-frame rule that
    # reads the ego's braking would): both are right over the whole window's later part.
    _write_predictions(data, results, first={"early": DECISION_FRAME, "late": REACTION_FRAME})
    every = family_scores(results, data)["test"]["m"]
    span = family_scores(results, data, "decision")["test"]["m"]
    assert every["late"]["all"]["f1"] > 0.75  # 20 of the window's 30 frames, no false alarm
    assert span["late"]["all"]["f1"] == 0.0 and span["late"]["all"]["FN"] > 0
    assert span["early"]["all"]["f1"] == pytest.approx(1.0, abs=1e-4)
    # A risky clip's span stops the frame before the reaction; a negative clip's runs to the cue's end.
    risky_frames = REACTION_FRAME - DECISION_FRAME
    assert span["early"]["interactive"]["TP"] == 2 * risky_frames
    assert main(["--data", str(data), "--results", str(results), "--frames", "decision"]) == 0
    table = capsys.readouterr().out
    assert "| m | 100.0 | 0.0 |" in table
    # The chance row: the decision actor flagged on every span frame. Precision is the risky clips' share
    # of span frames, 10 of 10 + 21 per pair of clips, recall 1.
    blind = family_scores(results, data, "decision")["test"][BRANCH_BLIND]["early"]["all"]
    precision = risky_frames / (risky_frames + CUE_END_FRAME - DECISION_FRAME + 1)
    assert blind["f1"] == pytest.approx(2 * precision / (1 + precision), abs=1e-4)
    assert f"| {BRANCH_BLIND} |" in table


def test_decision_span_rules():
    from tests.evaluation.lookalike_clips import lookalike_annotation

    risky = lookalike_annotation("risky", recorded=True)
    negative = lookalike_annotation("negative", recorded=True)
    assert decision_span(risky) == (DECISION_FRAME, REACTION_FRAME - 1)
    assert decision_span(negative) == (DECISION_FRAME, CUE_END_FRAME)
    assert decision_span(lookalike_annotation("negative")) is None  # a set made before the record
    kept = within_spans(
        {"interactive": {"a": {1: {}, DECISION_FRAME: {}, T: {}}}}, {"a": (DECISION_FRAME, 50)}
    )
    assert kept == {"interactive": {"a": {DECISION_FRAME: {}}}}
    with pytest.raises(ValueError, match="no decision span.*regenerate"):
        within_spans({"interactive": {"a": {}}}, {"a": None})
    with pytest.raises(ValueError, match="frames must be one of"):
        family_scores("x", "y", "some")


def test_a_family_without_a_positive_frame_shows_no_f1():
    from torchrl_riskworld.evaluation.family_scores import EVERY_FAMILY, family_table

    none = {"all": {"f1": 0.0, "TP": 0, "FP": 3, "FN": 0, "TN": 10}}
    some = {"all": {"f1": 0.5, "TP": 1, "FP": 1, "FN": 1, "TN": 10}}
    table = family_table("test_novel", {"rule": {"left_turn": none, "cut_in": some, EVERY_FAMILY: some}})
    assert "| rule | 50.0 | - | 50.0 |" in table  # families sorted: cut_in, left_turn, then all
