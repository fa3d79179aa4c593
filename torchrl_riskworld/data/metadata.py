"""A dataset's RiskBench-format metadata and ``split.json``, derived from its clips' annotations.

``GT_risk/{type}.json``, ``GT_critical_point/{type}.json`` and ``behavior/{type}.json`` as RiskBench
lays them out (DESIGN §5), and the split of every clip and road layout. The generator writes them
(:mod:`torchrl_riskworld.data.generate`) and checks them against the clips.
"""

from __future__ import annotations

import os
from pathlib import Path

from torchrl_riskworld import keys
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import CLIPS_DIR, SPLIT_FILE, ClipAnnotation, load_annotation
from torchrl_riskworld.data.dataset_dir import METADATA_DIRS as METADATA_DIRS  # importable here too
from torchrl_riskworld.data.scenarios.roads import map_split

WINDOWED = ("interactive", "obstacle")


def annotations(out: str | os.PathLike) -> list[ClipAnnotation]:
    """Every clip annotation of a dataset, sorted by type and name."""
    found = []
    for directory in sorted((Path(out) / CLIPS_DIR).glob("*/*")):
        if directory.is_dir() and not directory.name.startswith("."):
            found.append(load_annotation(directory))
    return found


def metadata_files(found: list[ClipAnnotation]) -> dict[str, object]:
    """The RiskBench-format metadata and split.json of these clips: ``{path relative to the dataset: JSON
    value}``."""
    risk: dict[str, dict] = {t: {} for t in keys.SCENARIO_TYPES}
    critical: dict[str, dict] = {t: {} for t in keys.SCENARIO_TYPES}
    behavior: dict[str, dict] = {t: {} for t in WINDOWED}
    split = {"layouts": {}, "clips": {}}
    for annotation in found:
        t, name = annotation.scenario_type, annotation.name
        risk[t][name] = [str(i) for i in annotation.risk_actor_ids] or [None]
        critical[t][name] = annotation.critical_frame
        if t in WINDOWED:
            parts = name.split("_")
            basic, variant = "_".join(parts[:-3]), "_".join(parts[-3:])
            behavior[t].setdefault(basic, {})[variant] = annotation.behavior_window
        split["clips"][name] = annotation.split
        split["layouts"][annotation.layout_id] = map_split(
            annotation.split
        )  # test_novel draws on the test maps
    files: dict[str, object] = {}
    for t in keys.SCENARIO_TYPES:
        files[f"GT_risk/{t}.json"] = risk[t]
        files[f"GT_critical_point/{t}.json"] = critical[t]
    for t in WINDOWED:
        files[f"behavior/{t}.json"] = behavior[t]
    files[SPLIT_FILE] = split
    return files


def write_metadata(out: str | os.PathLike) -> None:
    """Write the RiskBench-format metadata and split.json from the clips on disk."""
    out = Path(out)
    for relative, value in metadata_files(annotations(out)).items():
        write_json_atomic(out / relative, value)
