"""Locating a look-alike clip's decision actor from frames ≤ t_d, the same way in both branches."""

import pytest
import torch

from tests.evaluation.lookalike_clips import (
    DECISION_ROW,
    lookalike_annotation,
    lookalike_clip,
    lookalike_clips,
)
from torchrl_riskworld import keys
from torchrl_riskworld.evaluation.decision_actor import (
    DecisionActorLocator,
    decision_actor,
    decision_index,
    recorded_decision_actor,
    records_decision_actors,
    risk_slot,
)


@pytest.fixture(scope="module")
def locator():
    pytest.importorskip("sklearn.ensemble", reason="the locator needs scikit-learn (the analysis extra)")
    return DecisionActorLocator.fit(lookalike_clips("train", 12))


def test_it_finds_the_manoeuvring_actor_in_either_branch(locator):
    for slot, seed in ((0, 7), (1, 8), (2, 9)):
        for branch in ("risky", "negative"):
            clip = lookalike_clip(branch, slot=slot, speed=1.3, seed=seed)
            assert locator.locate(clip, lookalike_annotation(branch, slot=slot)) == slot
    agreement = locator.agreement(lookalike_clips("test", 6, first_seed=50))
    assert agreement == {"risky_clips": 6, "agreement": 1.0}
    assert locator.parameters["risky_clips"] == 12 and locator.parameters["trained_on"] == "train"


def test_it_reads_no_frame_after_the_decision(locator):
    clip = lookalike_clip("risky", slot=1, seed=3)
    annotation = lookalike_annotation("risky", slot=1)
    changed = clip.clone()
    xy = changed.get(keys.CLIP_ACTOR_XY)
    xy[DECISION_ROW + 1 :, 2] = torch.tensor(
        [20.0, 0.0]
    )  # a parked actor jumps into the ego's lane after t_d
    changed.set(keys.CLIP_ACTOR_XY, xy)
    assert locator.locate(changed, annotation) == locator.locate(clip, annotation) == 1


def test_decision_row_and_risk_slot():
    clip = lookalike_clip("risky", slot=2)
    annotation = lookalike_annotation("risky", slot=2)
    assert decision_index(clip, annotation) == DECISION_ROW
    assert risk_slot(clip, annotation, DECISION_ROW) == 2
    negative = lookalike_annotation("negative", slot=2)
    assert risk_slot(clip, negative, DECISION_ROW) is None
    plain = lookalike_annotation("risky").__class__(name="plain", scenario_type="non-interactive")
    assert decision_index(clip, plain) is None


def test_fit_reads_only_its_split():
    with pytest.raises(ValueError, match="chosen on 'train' only"):
        DecisionActorLocator.fit(lookalike_clips("test", 2))


def test_a_recorded_decision_actor_is_read_from_the_annotation(locator):
    for branch in ("risky", "negative"):
        clip = lookalike_clip(branch, slot=2, seed=4)
        recorded = lookalike_annotation(branch, slot=2, recorded=True)
        assert recorded_decision_actor(clip, recorded) == 2
        assert decision_actor(None)(clip, recorded) == 2
        # The record wins over the locator; without a record the locator picks.
        assert decision_actor(locator)(clip, recorded) == 2
        assert recorded_decision_actor(clip, lookalike_annotation(branch, slot=2)) is None
        assert decision_actor(locator)(clip, lookalike_annotation(branch, slot=2)) == 2
    assert records_decision_actors(lookalike_clips("test", 2, recorded=True))
    assert not records_decision_actors(lookalike_clips("test", 2))
