"""A dataset directory: the files it holds beside its clips, and whether the generator finished it.

``DIR/clips/{type}/{name}/`` holds the clips, ``DIR/split.json`` their split. A dataset made by
``python -m torchrl_riskworld.data.generate`` also holds ``manifest.json`` (what the generator was asked
for, written before the first clip) and, once a run got to its end, the metadata and ``split.json``
(written last). A generator's dataset whose run was interrupted is therefore recognisable:
:func:`check_complete` refuses it, with the count of its clips and the command that resumes it, wherever
a dataset is opened (``find_clips``, and the metadata readers), instead of failing later on the first
file the run did not get to write.

Examples:
    >>> import json, tempfile
    >>> root = Path(tempfile.mkdtemp())
    >>> _ = (root / MANIFEST_FILE).write_text(json.dumps({"clips_per_type": 8, "seed": 0, "render": True}))
    >>> (root / CLIPS_DIR / "collision" / "c0").mkdir(parents=True)
    >>> check_complete(root)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    torchrl_riskworld.data.dataset_dir.IncompleteDatasetError: ...: incomplete dataset: 1 of 32 clips; ...
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from torchrl_riskworld.data.scenarios.benchmarks import DEFAULT_BENCHMARK, planned_clips

CLIPS_DIR = "clips"  # a dataset holds its clips in DIR/clips/{type}/{name}/
SPLIT_FILE = "split.json"  # and its split in DIR/split.json
MANIFEST_FILE = "manifest.json"  # the generator's arguments, written before its first clip
FAILED_FILE = "failed.json"  # the planned clips the generator could not make, {name: reason}
#: The RiskBench-format metadata folders at a dataset's root (:mod:`~torchrl_riskworld.data.metadata`).
METADATA_DIRS = ("GT_risk", "GT_critical_point", "behavior")
#: What the generator writes in ``--out``: all that its ``--force`` removes, nothing else.
GENERATED = (CLIPS_DIR, *METADATA_DIRS, SPLIT_FILE, MANIFEST_FILE, FAILED_FILE)
#: Frames per second of the generator's clips (its ``--lead`` is in seconds, the manifest's in frames).
GENERATOR_FPS = 20


class IncompleteDatasetError(ValueError):
    """A generator's dataset whose run did not finish (interrupted, or shards not yet joined); the message
    says how many clips it holds and which command completes it."""


def clip_dirs(dataset_dir: str | os.PathLike) -> list[Path]:
    """The clip directories ``DIR/clips/{type}/{name}/`` of a dataset, in path order (a generator's
    unfinished ``.name.tmp-*`` directories left out)."""
    root = Path(dataset_dir) / CLIPS_DIR
    return sorted(path for path in root.glob("*/*") if path.is_dir() and not path.name.startswith("."))


def resume_command(dataset_dir: str | os.PathLike, manifest: dict) -> str:
    """The ``data.generate`` command line that completes ``dataset_dir``: its manifest's arguments again."""
    command = (
        f"python -m torchrl_riskworld.data.generate --out {dataset_dir} "
        f"--clips-per-type {manifest['clips_per_type']} --seed {manifest['seed']}"
    )
    if not manifest.get("render", True):
        command += " --no-render"
    if manifest.get("lead"):
        command += f" --lead {manifest['lead'] / GENERATOR_FPS:g}"
    if manifest.get("benchmark", DEFAULT_BENCHMARK) != DEFAULT_BENCHMARK:
        command += f" --benchmark {manifest['benchmark']}"
    return command


def check_complete(dataset_dir: str | os.PathLike) -> None:
    """Refuse a dataset the generator began and did not finish; any other directory passes.

    A directory with ``manifest.json`` is the generator's: it is complete when every clip of its plan
    (``clips_per_type`` of each scenario type of its benchmark) is on disk or listed in ``failed.json``,
    and ``split.json`` is written (the end of an unsharded run). A directory without a manifest (a
    RiskBench export, a dataset assembled by other means) is not checked.

    Raises:
        IncompleteDatasetError: the run did not finish: ``DIR: incomplete dataset: 14 of 32 clips; rerun
            `python -m torchrl_riskworld.data.generate --out DIR ...` to resume``.
        ValueError: ``manifest.json`` or ``failed.json`` is not what the generator writes (names the file).
    """
    root = Path(dataset_dir)
    path = root / MANIFEST_FILE
    if not path.is_file():
        return
    try:
        manifest = json.loads(path.read_text())
        planned = planned_clips(manifest)
        failed = json.loads((root / FAILED_FILE).read_text()) if (root / FAILED_FILE).is_file() else {}
        if not isinstance(planned, int) or not isinstance(failed, dict):
            raise TypeError("clips_per_type must be an integer and failed.json an object {name: reason}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: not the generator's manifest ({type(err).__name__}: {err})") from err
    on_disk = len(clip_dirs(root))
    if on_disk + len(failed) >= planned and (root / SPLIT_FILE).is_file():
        return
    held = f"{on_disk} of {planned} clips" + (f" ({len(failed)} failed)" if failed else "")
    if on_disk + len(failed) >= planned:
        held += ", its metadata not written"
    raise IncompleteDatasetError(
        f"{root}: incomplete dataset: {held}; rerun `{resume_command(root, manifest)}` to resume"
    )
