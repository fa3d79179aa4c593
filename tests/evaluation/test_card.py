"""The Range rows of the dataset card against a dataset scored by hand (tests/data/card_clips.py)."""

import pytest

from tests.data.card_clips import EXPECTED, range_card_dataset
from torchrl_riskworld.evaluation.card import format_range_card, range_card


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
