"""Fault injection on the readers: hostile JSON and out-of-layout RiskBench copies are refused by name.

Each test reproduces a finding of issue 25 that the code before it let through: a RiskBench variant whose
frame numbers span a huge range was first materialised in memory (finding 5); a 5,000-digit number, deep
nesting or an integer beyond int64 escaped the documented errors (finding 9); links out of the root,
Unicode digits in frame names, an ego that is no listed vehicle and a window outside the recorded frames
were accepted (finding 10).
"""

import json
import os
import re
import shutil
import tracemalloc
from pathlib import Path

import pytest

from tests.data.test_riskbench import INTERACTIVE, make_riskbench, scenario_dir, write
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.clip_format import CorruptClipError, load_annotation, read_split_file
from torchrl_riskworld.data.dataset_check import check
from torchrl_riskworld.data.export_riskbench import ExportError, export_riskbench
from torchrl_riskworld.data.feature_cache import CorruptFeatureCacheError, read_feature_meta
from torchrl_riskworld.data.integrity import verify_digests
from torchrl_riskworld.data.json_io import MAX_JSON_DEPTH, JSONFileError, nesting_depth, read_json
from torchrl_riskworld.data.riskbench import (
    RiskBenchMetadata,
    list_riskbench_scenarios,
    load_riskbench_scenario,
)
from torchrl_riskworld.data.safe_io import check_memmap_tree
from torchrl_riskworld.evaluation.ground_truth import load_json
from torchrl_riskworld.evaluation.metrics import load_predictions
from torchrl_riskworld.evaluation.metrics import main as metrics_main
from torchrl_riskworld.testing import make_dummy_dataset

#: JSON texts every reader must refuse with its documented error, naming the file.
HOSTILE = {
    "5000 digits": "[" + "7" * 5000 + "]",
    "50000 deep": "[" * 50_000 + "]" * 50_000,
    "above int64": '{"a": 9223372036854775808}',
    "float overflow": '{"a": 1' + "0" * 400 + ".5}",
}


@pytest.fixture
def riskbench(tmp_path):
    return make_riskbench(tmp_path)


def _load_interactive(root, meta):
    return load_riskbench_scenario(scenario_dir(root, INTERACTIVE), "interactive", meta)


# --- finding 9: one bounded JSON reader --------------------------------------------------------------


def _reader_cases(tmp_path):
    # (what, the file the hostile text goes to, a call that reads it, the error it must raise)
    dataset = make_dummy_dataset(tmp_path / "data", per_split=1, num_frames=6, num_actors=2)
    clip = sorted((dataset / "clips" / "interactive").iterdir())[0]
    root, meta = make_riskbench(tmp_path / "rb")
    bbox = scenario_dir(root, INTERACTIVE) / "bbox.json"
    cache, memmap = tmp_path / "cache", tmp_path / "memmap"
    cache.mkdir()
    memmap.mkdir()
    return [
        ("predictions", tmp_path / "p.json", lambda p: load_predictions(p), ValueError),
        ("metadata (metrics)", tmp_path / "m.json", lambda p: load_json(p), ValueError),
        ("annotation", clip / "annotation.json", lambda p: load_annotation(p.parent), CorruptClipError),
        ("split file", dataset / "split.json", lambda p: read_split_file(p), CorruptClipError),
        (
            "digests",
            clip / "digests.json",
            lambda p: verify_digests(p.parent, CorruptClipError),
            CorruptClipError,
        ),
        (
            "RiskBench metadata",
            meta / "GT_risk" / "interactive.json",
            lambda p: RiskBenchMetadata(meta).table("GT_risk", "interactive"),
            CorruptClipError,
        ),
        ("RiskBench bbox.json", bbox, lambda p: _load_interactive(root, meta), CorruptClipError),
        (
            "feature cache meta.json",
            cache / "meta.json",
            lambda p: read_feature_meta(p.parent),
            CorruptFeatureCacheError,
        ),
        (
            "memory-mapped meta.json",
            memmap / "meta.json",
            lambda p: check_memmap_tree(memmap, ["a"], CorruptClipError),
            CorruptClipError,
        ),
        (
            "export metadata",
            dataset / "GT_risk" / "collision.json",
            lambda p: export_riskbench(dataset, tmp_path / "out", progress=False),
            ExportError,
        ),
    ]


@pytest.mark.parametrize("hostile", sorted(HOSTILE))
def test_hostile_json_is_the_documented_error_naming_the_file(tmp_path, hostile):
    for what, path, read, error in _reader_cases(tmp_path):
        original = path.read_bytes() if path.exists() else None
        path.write_text(HOSTILE[hostile])
        with pytest.raises(error) as caught:
            read(path)
        assert str(path) in str(caught.value), (what, str(caught.value)[:300])
        assert len(str(caught.value)) < 1000, what  # the message shows the number, not all of it
        if original is not None:
            path.write_bytes(original)


@pytest.mark.parametrize("hostile", ["5000 digits", "50000 deep"])
def test_the_metrics_command_reports_hostile_json_in_one_line(tmp_path, capsys, hostile):
    preds, meta = tmp_path / "preds", tmp_path / "meta"
    write(meta / "GT_risk" / "interactive.json", {"b_1_W_low_": ["5"]})
    write(meta / "GT_critical_point" / "interactive.json", {"b_1_W_low_": 2})
    write(meta / "behavior" / "interactive.json", {"b_1": {"W_low_": [1, 2]}})
    preds.mkdir()
    (preds / "interactive.json").write_text(HOSTILE[hostile])
    with pytest.raises(SystemExit) as exit_info:
        run_main(metrics_main, ["--predictions", str(preds), "--metadata", str(meta)], prog="metrics")
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert (
        err.startswith("metrics: error: ") and err.count("\n") == 1 and str(preds / "interactive.json") in err
    )


def test_dataset_check_names_a_hostile_manifest(tmp_path):
    dataset = make_dummy_dataset(tmp_path / "data", per_split=1, num_frames=6, num_actors=2)
    (dataset / "manifest.json").write_text(HOSTILE["50000 deep"])
    problems = check(dataset)  # a list of problems, never a RecursionError
    assert any(str(dataset / "manifest.json") in problem and "nested" in problem for problem in problems)


def test_the_reader_bounds_size_and_depth(tmp_path):
    path = tmp_path / "x.json"
    path.write_text(json.dumps({"a": [1, 2, {"b": "[[[{{{"}]}))
    assert read_json(path) == {"a": [1, 2, {"b": "[[[{{{"}]}
    assert nesting_depth(path.read_bytes()) == 3  # brackets inside strings do not count
    path.write_text(json.dumps({"escaped": '\\"[[[', "quote": '"{'}))
    assert nesting_depth(path.read_bytes()) == 1
    size = path.stat().st_size
    with pytest.raises(JSONFileError, match=re.escape(f"{path}: {size} bytes, more than the {size - 1}")):
        read_json(path, max_bytes=size - 1)
    path.write_text("[" * (MAX_JSON_DEPTH + 1) + "]" * (MAX_JSON_DEPTH + 1))
    with pytest.raises(JSONFileError, match=rf"nested {MAX_JSON_DEPTH + 1} levels deep"):
        read_json(path)
    path.write_text("[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH)
    assert read_json(path) is not None
    path.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(JSONFileError, match="not UTF-8"):
        read_json(path)


def test_a_riskbench_frame_number_above_int64_is_refused_by_name(tmp_path):
    root, meta = make_riskbench(tmp_path)
    d = scenario_dir(root, INTERACTIVE)
    for folder in ("ego_data", "actors_data"):  # one frame, 99999999999999999999 (above 2**63)
        for file in (d / folder).iterdir():
            if file.name == "00000001.json":
                file.rename(d / folder / ("9" * 20 + ".json"))
            else:
                file.unlink()
    with pytest.raises(CorruptClipError, match=r"99999999999999999999\.json: not a frame file name"):
        _load_interactive(root, meta)


def test_a_riskbench_metadata_frame_above_int64_is_refused_by_name(riskbench):
    root, meta = riskbench
    path = meta / "GT_critical_point" / "interactive.json"
    path.write_text(json.dumps({f"{INTERACTIVE[1]}_{INTERACTIVE[2]}": 2**70}))
    with pytest.raises(
        CorruptClipError, match=re.escape(f"{path}: the integer {2**70} is outside the 64-bit")
    ):
        _load_interactive(root, meta)


# --- finding 5: frames from the files present ---------------------------------------------------------


def test_frames_far_apart_are_refused_without_building_the_range(riskbench):
    root, meta = riskbench
    d = scenario_dir(root, INTERACTIVE)
    far = 2_000_000  # the loader before: a set of 2 million frame numbers (over 100 MB) before the error
    for folder in ("ego_data", "actors_data"):
        shutil.copy(d / folder / "00000004.json", d / folder / f"{far:08d}.json")
    tracemalloc.start()
    try:
        with pytest.raises(
            CorruptClipError, match=rf"frames 1\.\.{far} are not consecutive \(missing 5\.\.{far - 1}\)"
        ):
            _load_interactive(root, meta)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20, f"{peak / 2**20:.0f} MiB allocated to refuse two frames"


# --- finding 10: nothing out of the layout -----------------------------------------------------------


def test_a_variant_folder_linked_out_of_the_root_is_refused(riskbench, tmp_path):
    root, meta = riskbench
    outside = tmp_path / "elsewhere" / "variant"
    shutil.copytree(scenario_dir(root, INTERACTIVE), outside)
    link = scenario_dir(root, INTERACTIVE).parent / "ClearNoon_high_"
    os.symlink(outside, link)
    with pytest.raises(CorruptClipError, match=re.escape(f"{link}: a link out of {root}")):
        list_riskbench_scenarios(root)


def test_a_frame_file_linked_out_of_the_scenario_is_refused(riskbench, tmp_path):
    root, meta = riskbench
    frame = scenario_dir(root, INTERACTIVE) / "ego_data" / "00000002.json"
    outside = tmp_path / "outside.json"
    shutil.move(frame, outside)
    os.symlink(outside, frame)
    with pytest.raises(CorruptClipError, match=re.escape(f"{frame}: a link out of")):
        _load_interactive(root, meta)


def test_a_metadata_file_linked_out_of_the_metadata_folder_is_refused(riskbench, tmp_path):
    root, meta = riskbench
    path = meta / "GT_risk" / "interactive.json"
    outside = tmp_path / "risk.json"
    shutil.move(path, outside)
    os.symlink(outside, path)
    with pytest.raises(CorruptClipError, match=re.escape(f"{path}: a link out of {meta}")):
        _load_interactive(root, meta)


def test_unicode_digits_do_not_name_a_frame(riskbench):
    root, meta = riskbench
    d = scenario_dir(root, INTERACTIVE)
    for folder in ("ego_data", "actors_data"):  # "٥" is 5 in Arabic-Indic digits: it would be frame 5
        shutil.copy(d / folder / "00000004.json", d / folder / "٥.json")
    with pytest.raises(CorruptClipError, match="٥.json: not a frame file name"):
        _load_interactive(root, meta)


def test_an_ego_that_is_no_listed_vehicle_is_refused(riskbench):
    root, meta = riskbench
    path = scenario_dir(root, INTERACTIVE) / "actor_attribute.json"
    attributes = json.loads(path.read_text())
    path.write_text(json.dumps({**attributes, "ego_id": 999}))  # the real ego (100) would become an actor
    with pytest.raises(CorruptClipError, match=re.escape(f"{path}: ego_id 999 is not one of the vehicles")):
        _load_interactive(root, meta)


@pytest.mark.parametrize("window", [[0, 10**15], [0, 3], [2, 99], [5, 6]])
def test_a_window_outside_the_recorded_frames_is_refused(riskbench, window):
    root, meta = riskbench  # the interactive scenario records frames 1..4
    path = meta / "behavior" / "interactive.json"
    path.write_text(json.dumps({INTERACTIVE[1]: {INTERACTIVE[2]: window}}))
    with pytest.raises(
        CorruptClipError, match=rf"behaviour window \[{window[0]}, {window[1]}\] is not inside"
    ):
        _load_interactive(root, meta)


def test_a_window_of_10_to_the_30_is_refused_by_the_reader(riskbench):
    root, meta = riskbench
    path = meta / "behavior" / "interactive.json"
    path.write_text(json.dumps({INTERACTIVE[1]: {INTERACTIVE[2]: [0, 10**30]}}))
    with pytest.raises(
        CorruptClipError, match=re.escape(f"{path}: the integer 1000000000000000000000000000000")
    ):
        _load_interactive(root, meta)


def test_an_impact_outside_the_recorded_frames_is_refused(riskbench):
    root, meta = riskbench
    d = root / "collision" / "3_c-1_0_r" / "variant_scenario" / "HardRainNoon_mid_"
    (d / "collision_frame.json").write_text(json.dumps({"frame": 40, "id": 77, "type": "vehicle"}))
    with pytest.raises(
        CorruptClipError, match=r"impact frame 40 is not inside the recorded frames \[10, 12\]"
    ):
        load_riskbench_scenario(d, "collision", meta)


def test_the_layout_still_loads(riskbench):
    root, meta = riskbench  # the rules above refuse nothing of a well-formed copy
    assert len(list_riskbench_scenarios(root)) == 4
    td, annotation = _load_interactive(root, meta)
    assert annotation.behavior_window == [2, 4] and td.batch_size[0] == 4
    assert Path(annotation.extra["source_dir"]) == scenario_dir(root, INTERACTIVE)
