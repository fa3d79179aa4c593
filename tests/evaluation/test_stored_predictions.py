"""Stored predictions read back as a method: flags, scores and listed pairs, and the decision-time analysis of
them."""

import json
import math

import pytest

from tests.evaluation.lookalike_clips import DECISION_FRAME, T, lookalike_dataset
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.evaluation.clip_scoring import load_clips
from torchrl_riskworld.evaluation.decision_time import main as decision_time_main
from torchrl_riskworld.evaluation.stored_predictions import StoredPredictions, load_scores, stored_methods


def _store(data, results, split="test"):
    # "seer" scores the decision actor 1 from t_d on in risky clips, 0.2 before and in negative clips; it
    # lists every actor but the parked actor of slot 2 at odd frames. "blind" stores flags only, never set.
    flags, scores, blind = {}, {}, {}
    for _, annotation in load_clips(data, split):
        actor = annotation.extra["decision_actor"]
        risky = annotation.extra["branch"] == "risky"
        frames_f, frames_s, frames_b = {}, {}, {}
        for frame in range(1, T + 1):
            listed = [a for a in range(3) if a == actor or frame % 2 == 0 or a != 2]
            value = {
                str(a): 1.0 if (a == actor and risky and frame >= DECISION_FRAME) else 0.2 for a in listed
            }
            frames_s[str(frame)] = value
            frames_f[str(frame)] = {a: v > 0.5 for a, v in value.items()}
            frames_b[str(frame)] = {a: False for a in value}
        for store, frames in ((flags, frames_f), (scores, frames_s), (blind, frames_b)):
            store.setdefault(annotation.scenario_type, {})[annotation.name] = frames
    for scenario_type in flags:
        write_json_atomic(results / split / "seer" / f"{scenario_type}.json", flags[scenario_type])
        write_json_atomic(
            results / split / "seer" / "scores" / f"{scenario_type}.json", scores[scenario_type]
        )
        write_json_atomic(results / split / "blind" / f"{scenario_type}.json", blind[scenario_type])


@pytest.fixture
def stored(tmp_path):
    data = lookalike_dataset(tmp_path / "data", per_split=3, recorded=True)
    results = tmp_path / "run"
    _store(data, results)
    return data, results


def test_stored_predictions_give_flags_scores_and_listed_pairs(stored):
    data, results = stored
    methods = stored_methods(results, "test")
    assert set(methods) == {"blind", "seer"} and methods["blind"].stored_scores is None
    clip, annotation = next((c, a) for c, a in load_clips(data, "test") if a.extra["branch"] == "risky")
    seer = methods["seer"]
    actor = annotation.extra["decision_actor"]
    scores, flags, listed = (
        seer.scores(clip, annotation),
        seer.flags(clip, annotation),
        seer.listed(clip, annotation),
    )
    row = DECISION_FRAME - 1
    assert scores[row, actor] == 1.0 and scores[row - 1, actor] == pytest.approx(0.2)
    assert flags[row:, actor].all() and not flags[:row].any()
    assert actor != 2  # the first test clip's decision actor is in slot 0; slot 2 is listed at even frames
    assert listed[1::2, 2].all() and not listed[0::2, 2].any()  # row r is frame r + 1
    assert math.isinf(float(scores[0, 2])) and float(scores[0, 2]) < 0
    assert listed[:, actor].all()
    assert methods["blind"].scores(clip, annotation)[row, actor] == 0.0  # flags as 0/1
    with pytest.raises(ValueError, match="no predictions for"):
        seer.flags(clip, annotation.__class__(name="elsewhere", scenario_type="non-interactive"))


def test_the_decision_time_of_stored_predictions(stored, tmp_path, capsys):
    data, results = stored
    out = tmp_path / "dt"
    argv = ["--data", str(data), "--results", str(results), "--resamples", "50", "--out", str(out)]
    assert decision_time_main(argv) == 0
    assert "Decision actor as the annotation records it." in capsys.readouterr().out
    report = json.loads((out / "decision_time.json").read_text())
    assert report["decision_actor_locator"] is None  # every clip records it: no locator is fitted
    seer = report["splits"]["test"]["methods"]["seer"]["drift_or_correct"]
    assert seer["before_decision"]["auroc"]["value"] == 0.5 and seer["before_decision"]["chance_holds"]
    after = [row for row in seer["bins"] if row["start"] >= 0.0 and row["frames_risky"]]
    assert after and all(row["auroc"]["value"] == 1.0 for row in after)
    blind = report["splits"]["test"]["methods"]["blind"]["drift_or_correct"]
    assert all(row["flag_rate_risky"]["value"] in (0.0, None) for row in blind["bins"])


def test_unreadable_scores_are_refused(tmp_path, capsys):
    for bad, match in (
        ({"s": {"1": {"7": float("nan")}}}, "not a finite score"),
        ({"s": {"1": {"7": True}}}, "not a finite score"),
        ({"s": {"x": {"7": 0.5}}}, "decimal key"),
        ([1], "JSON object"),
    ):
        path = tmp_path / "scores.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=match):
            load_scores(path)
    with pytest.raises(FileNotFoundError):
        load_scores(tmp_path / "missing.json")
    with pytest.raises(FileNotFoundError, match="no predictions"):
        StoredPredictions.read(tmp_path)
    data = lookalike_dataset(tmp_path / "data", per_split=1, recorded=True)
    with pytest.raises(SystemExit) as exited:
        run_main(decision_time_main, ["--data", str(data), "--results", str(tmp_path / "none")], prog="dt")
    err = capsys.readouterr().err
    assert exited.value.code == 2 and "no predictions" in err and err.count("\n") == 1
