"""The data modules that moved keep their old import paths for one release: same objects, and a warning."""

import importlib
import sys

import pytest

from torchrl_riskworld.data import clip_dataset, clip_format, frame_storage, generation, riskbench, windows


def _import_fresh(name):
    sys.modules.pop(name, None)  # the warning is raised when the module is executed, i.e. on first import
    return importlib.import_module(name)


def test_data_clip_is_clip_format_and_warns():
    with pytest.warns(DeprecationWarning, match="data.clip_format"):
        old = _import_fresh("torchrl_riskworld.data.clip")
    for name in old.__all__:
        assert getattr(old, name) is getattr(clip_format, name), name


def test_data_clips_is_split_in_three_and_warns():
    with pytest.warns(DeprecationWarning, match="data.clip_dataset"):
        old = _import_fresh("torchrl_riskworld.data.clips")
    assert old.ClipDataset is clip_dataset.ClipDataset and old.iterate_windows is clip_dataset.iterate_windows
    assert (
        old.build_windows is windows.build_windows and old.observation_windows is windows.observation_windows
    )
    assert old.WindowSampler is frame_storage.WindowSampler and old.INFO_CLIP is frame_storage.INFO_CLIP
    assert old.find_clips is clip_format.find_clips


def test_generate_and_riskbench_still_export_what_moved_out():
    from torchrl_riskworld.data import dataset_check, generate, riskbench_layout, riskbench_scenario

    for name in (
        "generate",
        "plan",
        "shard_jobs",
        "parse_shard",
        "split_of_index",
        "OutDirRefused",
        "GENERATED",
    ):
        assert getattr(generate, name) is getattr(generation, name), name
    assert generate.check is dataset_check.check and generate.add_digests is dataset_check.add_digests
    assert riskbench.load_riskbench_scenario is riskbench_scenario.load_riskbench_scenario
    assert riskbench.RiskBenchMetadata is riskbench_layout.RiskBenchMetadata
