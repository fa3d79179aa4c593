"""The anticipation figures: recall before and during the ego's reaction, and the first flag's lead."""

import pytest

from torchrl_riskworld.data.clip_format import ClipAnnotation
from torchrl_riskworld.evaluation.anticipation import anticipation, clip_anticipation, reaction_phases


def _annotation(name, window, reaction, risk=7, scenario_type="interactive"):
    extra = {} if reaction is None else {"reaction": reaction}
    return ClipAnnotation(
        name=name,
        scenario_type=scenario_type,
        risk_actor_ids=[risk],
        behavior_window=window,
        critical_frame=window[1],
        extra=extra,
    )


def test_phases_come_from_the_annotations_that_record_a_reaction():
    phases = reaction_phases(
        [
            _annotation("a", [10, 30], [20, 30]),
            _annotation("b", [5, 9], None),
            _annotation("c", [1, 4], [1, 4], risk=3, scenario_type="obstacle"),
        ]
    )
    assert phases == {"interactive": {"a": (10, 20, 30, 7)}, "obstacle": {"c": (1, 1, 4, 3)}}


def test_an_early_flag_counts_before_the_reaction_and_leads_it():
    phases = {"a": (10, 20, 30, 7)}
    flags = {"a": {t: {"7": t >= 16, "8": True} for t in range(1, 40)}}  # the risk actor from frame 16 on
    row = clip_anticipation(flags, phases)
    assert row["pre_reaction_recall"] == pytest.approx(4 / 10)  # frames 16..19 of 10..19
    assert row["reaction_recall"] == 1.0
    assert row["flagged_before_reaction"] == 1.0
    assert row["median_lead_s"] == pytest.approx(4 / 20)


def test_a_late_flag_has_a_negative_lead_and_ids_match_modulo_65536():
    phases = {"a": (10, 20, 30, 7), "b": (10, 10, 30, 7)}  # b: no frame before the reaction
    flags = {"a": {25: {str(7 + 65536): True}}, "b": {}}
    row = clip_anticipation(flags, phases)
    assert row["anticipated"] == 1 and row["flagged_before_reaction"] == 0.0
    assert row["pre_reaction_recall"] == 0.0
    assert row["reaction_recall"] == pytest.approx(1 / 32)  # one of 11 + 21 reaction frames
    assert row["median_lead_s"] == pytest.approx(-5 / 20)  # b never flagged: not in the median


def test_nothing_flagged_and_nothing_to_anticipate():
    row = clip_anticipation({}, {"a": (10, 10, 12, 7)})
    assert row["pre_reaction_recall"] is None and row["flagged_before_reaction"] is None
    assert row["median_lead_s"] is None and row["reaction_recall"] == 0.0


def test_anticipation_skips_a_directory_without_clips(tmp_path):
    assert anticipation({"interactive": {"a": {}}}, tmp_path) == {}
    given = [_annotation("a", [10, 30], [20, 30])]
    out = anticipation({"interactive": {"a": {12: {"7": True}}}, "obstacle": {}}, tmp_path, annotations=given)
    assert set(out) == {"interactive"} and out["interactive"]["median_lead_s"] == pytest.approx(8 / 20)
