"""`python -m torchrl_riskworld.data.generate --stats DIR`: the data card and the Range rows per split."""

import json
import shutil

import pytest

from tests.data.card_clips import EXPECTED, range_card_dataset
from torchrl_riskworld import keys
from torchrl_riskworld.data.generate import main, stats, summary


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return range_card_dataset(tmp_path_factory.mktemp("card"))


def test_summary_counts_and_distances(dataset):
    numbers = summary(dataset)
    assert numbers["collision"]["splits"] == {"train": 1, "val": 0, "test": 1, "test_novel": 0}
    assert numbers["interactive"]["objects_per_frame"] == {"mean": 2.0, "min": 2.0, "max": 2.0}
    assert numbers["collision"]["risk_distance_m"] == pytest.approx({"mean": 5.0, "min": 3.0, "max": 7.0})
    assert (
        numbers["obstacle"]["frames_per_clip"] is None
        and numbers["non-interactive"]["risk_distance_m"] is None
    )
    # without camera detections, perceived = recorded; a collision clip has no behaviour window
    assert (
        "| collision | 1 | 0 | 1 | 0 | 4.0 (min 4.0, max 4.0) | 1.0 (min 1.0, max 1.0) | 1.0 (min 1.0, max "
        "1.0) | - "
        "| 5.0 (min 3.0, max 7.0) |"
    ) in (stats(dataset))


def test_stats_prints_the_range_rules_per_split(dataset, tmp_path, capsys):
    out = tmp_path / "card.json"
    assert main(["--stats", str(dataset), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    for scenario_type in keys.SCENARIO_TYPES:
        assert f"| {scenario_type} |" in printed
    assert "| test | 3 | 40.0 | 0.0 | 66.7 | 100.0 |" in printed
    assert "| train | 1 | 100.0 | - | 100.0 | - |" in printed
    card = json.loads(out.read_text())
    assert card["types"] == summary(dataset)
    for split, expected in EXPECTED.items():
        assert card["range"][split]["range10"]["f1"] == pytest.approx(expected["range10"]["f1"], abs=1e-4)
        assert card["range"][split]["range5"]["fa"] == expected["range5"]["fa"]


def test_stats_without_metadata_says_how_to_fix_it(dataset, tmp_path, capsys):
    copy = tmp_path / "no-metadata"
    shutil.copytree(dataset, copy)
    shutil.rmtree(copy / "GT_risk")
    assert main(["--stats", str(copy)]) == 2  # the user's input: exit status 2, the line names the command
    assert "generate: error: Range rules not scored" in capsys.readouterr().err
    assert main(["--stats", str(tmp_path / "nothing")]) == 2
    assert "generate: error: " in capsys.readouterr().err


def test_json_goes_with_stats_only(tmp_path):
    with pytest.raises(ValueError, match="--json goes with --stats"):  # one line, exit 2, on the command line
        main(["--check", str(tmp_path), "--json", str(tmp_path / "x.json")])
