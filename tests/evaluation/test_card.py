"""The Range rows of the dataset card against a dataset scored by hand (tests/data/card_clips.py)."""

import importlib.util

import pytest

from tests.data.card_clips import EXPECTED, range_card_dataset
from tests.evaluation.rule_clips import rule_dataset
from torchrl_riskworld.evaluation.card import audit_card, format_audit_card, format_range_card, range_card

#: The probes' rows are in the audit only with scikit-learn (the analysis extra); the card says why otherwise.
PROBES = ("probe", "history_probe") if importlib.util.find_spec("sklearn") is not None else ()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return range_card_dataset(tmp_path_factory.mktemp("card"))


def test_range_card_matches_the_hand_count(dataset):
    card = range_card(dataset)
    assert list(card) == ["train", "test"]  # val holds no clip
    for split, expected in EXPECTED.items():
        assert card[split]["clips"] == expected["clips"]
        for method in ("range5", "range10"):
            assert card[split][method]["f1"] == pytest.approx(expected[method]["f1"], abs=1e-4)
            assert card[split][method]["fa"] == expected[method]["fa"]
    assert card["test"]["range5"]["name"] == "Range (5m)" and card["test"]["range10"]["name"] == "Range (10m)"
    # Per type: interactive P 1/2, R 1 under both rules; the collision at 7 m is caught by 10 m only.
    per_type = card["test"]["range5"]["f1_per_type"]
    assert per_type["interactive"] == pytest.approx(2 / 3, abs=1e-4) and per_type["collision"] == 0.0
    assert card["test"]["range10"]["f1_per_type"]["collision"] == pytest.approx(1.0, abs=1e-4)


def test_one_split_and_one_method(dataset):
    card = range_card(dataset, splits=["test"], methods=["range10"])
    assert list(card) == ["test"] and set(card["test"]) == {"clips", "range10"}


def test_format_range_card(dataset):
    lines = format_range_card(range_card(dataset)).splitlines()
    assert lines[0] == "| split | clips | Range (5m) F1 | Range (5m) FA | Range (10m) F1 | Range (10m) FA |"
    assert lines[2] == "| train | 1 | 100.0 | - | 100.0 | - |"
    assert lines[3] == "| test | 3 | 40.0 | 0.0 | 66.7 | 100.0 |"


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no clips"):
        range_card(tmp_path)


@pytest.fixture(scope="module")
def audit(tmp_path_factory):
    return audit_card(rule_dataset(tmp_path_factory.mktemp("audit")))


def test_audit_matches_the_hand_count(audit):
    # tests/evaluation/rule_clips.py: τ = 3.25 s on val; on test one perceived positive pair, flagged.
    assert audit["parameters"]["ttc"]["tau"] == 3.25 and (audit["probe_missing"] is None) == bool(PROBES)
    test = audit["splits"]["test"]
    assert test["ttc"] == {"collision": {"positive_pairs": 1, "reproduced": 1.0, "precision": 1.0}}
    assert test["all_f1"]["ttc"] == pytest.approx(0.5, abs=1e-4)
    assert 0.0 <= test["all_f1"]["future"] <= 1.0 and all(0.0 <= test["all_f1"][m] <= 1.0 for m in PROBES)
    collision = test["types"]["collision"]
    # The risk actor is slot 1 (id 1, not the smallest), never the nearest perceived actor (the parked car at
    # 9.4 m is), and the camera sees it in 1 of the 2 frames of its window.
    assert (collision["smallest_id"], collision["slot0"], collision["nearest"], collision["perceived"]) == (
        0.0,
        0.0,
        0.0,
        0.5,
    )
    assert collision["risk_id"] == {"min": 1, "median": 1, "max": 1} and collision["families"] == {
        "braking_leader": 1
    }
    val = audit["splits"]["val"]["types"]["collision"]
    assert (val["smallest_id"], val["slot0"], val["nearest"], val["perceived"]) == (1.0, 1.0, 1.0, 1.0)
    assert val["families"] == {"cut_in": 1} and audit["splits"]["val"]["types"]["non-interactive"][
        "families"
    ] == {"unknown": 1}


def test_format_audit_card(audit):
    text = format_audit_card(audit)
    assert "TTC rule at τ = 3.25 s (chosen on val)" in text
    assert "| collision | test | 1 | 100.0 | 100.0 |" in text
    assert "| collision | test | 1 | 0.0 | 0.0 | 1 / 1 / 1 | 0.0 | 50.0 |" in text
    assert (
        "| collision | test | braking_leader 1 |" in text and "| non-interactive | test | unknown 1 |" in text
    )


def test_the_audit_of_a_lookalike_set_scores_each_family_over_its_decision_spans(tmp_path):
    from tests.evaluation.lookalike_clips import DECISION_FRAME, REACTION_FRAME, T, lookalike_dataset
    from torchrl_riskworld.evaluation.card import family_headroom
    from torchrl_riskworld.evaluation.clip_scoring import by_type, load_clips

    data = lookalike_dataset(tmp_path / "data", per_split=2, recorded=True)
    clips = load_clips(data, "test")

    def flagging_from(first):  # the decision actor of each risky clip, flagged from `first` on
        def frames(annotation):
            risk = annotation.extra["decision_actor"] if annotation.extra["branch"] == "risky" else None
            return {f: {str(a): a == risk and f >= first for a in range(3)} for f in range(1, T + 1)}

        return by_type((annotation, frames(annotation)) for _, annotation in clips)

    predictions = {"early": flagging_from(DECISION_FRAME), "late": flagging_from(REACTION_FRAME)}
    row = family_headroom(predictions, clips, data)["drift_or_correct"]
    assert row["decision_span"]["early"] == pytest.approx(1.0, abs=1e-4)
    assert row["decision_span"]["late"] == 0.0 < row["all_frames"]["late"]
    assert family_headroom(predictions, load_clips(rule_dataset(tmp_path / "rules"), "test"), data) == {}
    # Spans without a positive frame (here every risky ego reacts at t_d) have no F1: None, shown as "-".
    for _, annotation in clips:
        if "reaction" in annotation.extra:
            annotation.extra["reaction"] = [DECISION_FRAME, T]
    empty = family_headroom(predictions, clips, data)["drift_or_correct"]
    assert empty["decision_span"]["early"] is None and empty["all_frames"]["early"] > 0
    card = audit_card(data)
    families = card["splits"]["test"]["families"]["drift_or_correct"]
    assert set(families["decision_span"]) == {"reaction_future", "future", "ttc", *PROBES}
    assert "| test | drift_or_correct | decision_span |" in format_audit_card(card)
    placement = card["splits"]["test"]["decision_frames"]["drift_or_correct"]
    assert placement["risky"]["median"] == placement["negative"]["median"] == DECISION_FRAME
    assert (
        f"| test | drift_or_correct | risky | 2 | {DECISION_FRAME} / {DECISION_FRAME} / {DECISION_FRAME} |"
        in (format_audit_card(card))
    )


def test_the_audit_shows_where_t_d_sits_in_each_branch_clips():
    """A set whose risky clips start just before t_d (their history cut short) and whose negative ones do not
    shows it: the check that a clip's frame number does not tell the branch."""
    from tests.evaluation.lookalike_clips import lookalike_clips
    from torchrl_riskworld.evaluation.card import decision_placement

    clips = lookalike_clips("test", 4)
    for i, (_, annotation) in enumerate(clips):
        annotation.extra["decision_frame"] = 5 + i if annotation.extra["branch"] == "risky" else 40 + i
    placement = decision_placement(clips)["drift_or_correct"]
    assert placement["risky"] == {"clips": 4, "min": 5, "median": 8.0, "max": 11, "truncated": 1.0}
    assert placement["negative"] == {"clips": 4, "min": 41, "median": 44.0, "max": 47, "truncated": 0.0}
    # Frames 5 and 7 hold fewer than 8 frames up to t_d; frame 5 holds a full 5-frame history.
    assert decision_placement(clips, history_frames=8)["drift_or_correct"]["risky"]["truncated"] == 0.5
    assert decision_placement(clips, history_frames=5)["drift_or_correct"]["risky"]["truncated"] == 0.0
    for _, annotation in clips:
        del annotation.extra["decision_frame"]
    assert decision_placement(clips) == {}
