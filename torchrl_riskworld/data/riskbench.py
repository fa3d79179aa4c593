"""Loader for the real RiskBench on-disk layout into the library's clip format: listing, iterating,
converting.

One scenario is read by :mod:`~torchrl_riskworld.data.riskbench_scenario`, names, split, coordinates and
metadata live in :mod:`~torchrl_riskworld.data.riskbench_layout`; their public names are importable from
here too. The layout, the field mapping and the choices made: ``docs/riskbench.md``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import CLIPS_DIR, ClipAnnotation, save_clip
from torchrl_riskworld.data.output_paths import check_name, output_path, refuse_overlap
from torchrl_riskworld.data.riskbench_layout import (  # the public names of both parts, also from here
    _SPLITS,
    CORD_CENTRE_TOLERANCE,
    FPS,
    ID_MODULO,
    TEST_MAPS,
    TRUCK_MIN_LENGTH,
    VAL_MAPS,
    WINDOWED_TYPES,
    MissingMetadataError,
    RiskBenchMetadata,
    _inside_root,
    carla_to_world_xy,
    carla_yaw_rate,
    carla_yaw_to_heading,
    load_riskbench_metadata,
    map_of,
    riskbench_split,
    scenario_key,
    split_scenario_key,
)
from torchrl_riskworld.data.riskbench_scenario import load_riskbench_scenario, vehicle_category

__all__ = [
    "CORD_CENTRE_TOLERANCE",
    "FPS",
    "ID_MODULO",
    "TEST_MAPS",
    "TRUCK_MIN_LENGTH",
    "VAL_MAPS",
    "WINDOWED_TYPES",
    "MissingMetadataError",
    "RiskBenchConversion",
    "RiskBenchMetadata",
    "RiskBenchScenario",
    "carla_to_world_xy",
    "carla_yaw_rate",
    "carla_yaw_to_heading",
    "convert_riskbench",
    "iter_riskbench",
    "list_riskbench_scenarios",
    "load_riskbench_metadata",
    "load_riskbench_scenario",
    "map_of",
    "riskbench_split",
    "scenario_key",
    "split_scenario_key",
    "vehicle_category",
]


# --- a whole copy ------------------------------------------------------------------------------


class RiskBenchScenario(NamedTuple):
    """One scenario folder of a RiskBench copy."""

    scenario_type: str
    basic: str
    variant: str
    path: Path

    @property
    def key(self) -> str:
        """The metadata key ``<basic>_<variant>``."""
        return scenario_key(self.basic, self.variant)

    @property
    def map_name(self) -> str:
        return map_of(self.basic)

    @property
    def split(self) -> str:
        return riskbench_split(self.map_name)


def _check_types_and_split(scenario_types: Iterable[str] | None, split: str | None) -> list[str] | None:
    if split not in (None, *_SPLITS):
        raise ValueError(f"split must be None or one of {_SPLITS}, got {split!r}")
    if scenario_types is None:
        return None
    if isinstance(scenario_types, str):
        scenario_types = [scenario_types]
    types = list(scenario_types)
    unknown = [t for t in types if t not in keys.SCENARIO_TYPES]
    if unknown:
        raise ValueError(f"unknown scenario types {unknown}; expected among {keys.SCENARIO_TYPES}")
    return types


def list_riskbench_scenarios(
    root: str | os.PathLike,
    *,
    scenario_types: Iterable[str] | None = None,
    split: str | None = None,
) -> list[RiskBenchScenario]:
    """The scenario folders of a RiskBench copy, in type order then sorted by basic and variant.

    Args:
        root: the folder holding ``interactive/``, ``collision/``, ``obstacle/``, ``non-interactive/``.
        scenario_types: types to list; default every type folder present under ``root``. A named
            type without its folder raises :class:`FileNotFoundError`.
        split: keep only the scenarios of this split (``"train"``, ``"val"``, ``"test"``), by map.

    Hidden entries and plain files inside the type and ``variant_scenario`` folders are ignored. A folder
    that is a symbolic link out of ``root`` raises
    :class:`~torchrl_riskworld.data.clip_format.CorruptClipError` naming it: the loader reads the copy only.
    """
    root = Path(root)
    types = _check_types_and_split(scenario_types, split)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such RiskBench root directory")
    if types is None:
        types = [t for t in keys.SCENARIO_TYPES if (root / t).is_dir()]
        if not types:
            raise FileNotFoundError(
                f"{root}: no scenario type folder (expected some of {keys.SCENARIO_TYPES})"
            )
    scenarios = []
    for scenario_type in types:
        type_dir = root / scenario_type
        if not type_dir.is_dir():
            raise FileNotFoundError(f"{type_dir}: no such scenario type directory")
        _inside_root(type_dir, root)
        for basic_dir in sorted(p for p in type_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if split is not None and riskbench_split(map_of(basic_dir.name)) != split:
                continue
            variants_dir = _inside_root(basic_dir / "variant_scenario", root)
            if not variants_dir.is_dir():
                raise FileNotFoundError(
                    f"{variants_dir}: no such directory (required by the RiskBench layout)"
                )
            for variant_dir in sorted(
                _inside_root(p, root)
                for p in variants_dir.iterdir()
                if p.is_dir() and not p.name.startswith(".")
            ):
                scenarios.append(
                    RiskBenchScenario(scenario_type, basic_dir.name, variant_dir.name, variant_dir)
                )
    return scenarios


def _check_on_missing(on_missing_metadata: str) -> None:
    if on_missing_metadata not in ("raise", "skip"):
        raise ValueError(f"on_missing_metadata must be 'raise' or 'skip', got {on_missing_metadata!r}")


def iter_riskbench(
    root: str | os.PathLike,
    metadata_dir: str | os.PathLike | RiskBenchMetadata,
    *,
    scenario_types: Iterable[str] | None = None,
    split: str | None = None,
    on_missing_metadata: str = "raise",
) -> Iterator[tuple[TensorDict, ClipAnnotation]]:
    """Yield ``(clip, annotation)`` for every scenario of a RiskBench copy, loading one at a time.

    Args:
        root: the RiskBench root (see :func:`list_riskbench_scenarios`).
        metadata_dir: the metadata folder (or a :class:`RiskBenchMetadata`).
        scenario_types: types to read (default: every type folder present).
        split: only this split (``"train"``, ``"val"``, ``"test"``); filtered by map before loading.
        on_missing_metadata: ``"raise"`` (default) or ``"skip"``: a scenario without a metadata
            entry is then skipped with a :class:`UserWarning` naming it (the public metadata
            covers, e.g., the obstacle scenarios of the test maps only). Every other error raises.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as root:
        ...     for name in ("GT_risk", "GT_critical_point"):
        ...         os.makedirs(os.path.join(root, "meta", name))
        ...     os.makedirs(os.path.join(root, "data", "interactive"))
        ...     list(iter_riskbench(os.path.join(root, "data"), os.path.join(root, "meta")))
        []
    """
    _check_on_missing(on_missing_metadata)
    scenarios = list_riskbench_scenarios(root, scenario_types=scenario_types, split=split)
    metadata = (
        metadata_dir if isinstance(metadata_dir, RiskBenchMetadata) else RiskBenchMetadata(metadata_dir)
    )
    for scenario in scenarios:
        try:
            clip = load_riskbench_scenario(
                scenario.path, scenario.scenario_type, metadata, scenario_key=scenario.key
            )
        except MissingMetadataError as err:
            if on_missing_metadata == "raise":
                raise
            warnings.warn(f"skipping {scenario.path}: {err}", stacklevel=2)
            continue
        yield clip


@dataclass
class RiskBenchConversion:
    """What :func:`convert_riskbench` did: the clip directories written and skipped, and the scenarios
    skipped."""

    written: list[Path] = field(default_factory=list)
    skipped_existing: list[Path] = field(default_factory=list)
    skipped_missing_metadata: list[Path] = field(default_factory=list)


def _progress(items: list, enabled: bool, desc: str) -> Iterator:
    if not enabled:
        yield from items
        return
    try:
        from tqdm.auto import tqdm
    except ImportError:
        total, step = len(items), max(1, len(items) // 20)
        for index, item in enumerate(items):
            if index % step == 0:
                print(f"{desc}: {index}/{total}", flush=True)
            yield item
        print(f"{desc}: {total}/{total}", flush=True)
        return
    yield from tqdm(items, desc=desc, unit="scenario")


def convert_riskbench(
    root: str | os.PathLike,
    metadata_dir: str | os.PathLike | RiskBenchMetadata,
    out_dir: str | os.PathLike,
    *,
    scenario_types: Iterable[str] | None = None,
    split: str | None = None,
    on_missing_metadata: str = "raise",
    progress: bool = True,
) -> RiskBenchConversion:
    """Convert a RiskBench copy to clips on disk: ``out_dir/clips/{type}/{scenario_key}``, via ``save_clip``.

    Resumable: a clip directory that already exists is skipped without being read (``save_clip``
    renames a finished clip into place, so an existing directory is complete). Shows a tqdm
    progress bar when tqdm is installed, plain progress lines otherwise. Nothing is written outside
    ``out_dir/clips``: a scenario key that is no safe folder name, an ``out_dir`` inside ``root`` and a
    symbolic link on the way raise :class:`~torchrl_riskworld.data.output_paths.UnsafePathError`
    (``docs/data.md``, "Where commands write").

    Args:
        root: the RiskBench root.
        metadata_dir: the metadata folder (or a :class:`RiskBenchMetadata`).
        out_dir: where ``clips/`` goes.
        scenario_types: types to convert (default: every type folder present).
        split: only this split.
        on_missing_metadata: ``"raise"`` or ``"skip"`` (see :func:`iter_riskbench`).
        progress: show progress.

    Returns:
        A :class:`RiskBenchConversion` listing the clip directories written and skipped.
    """
    _check_on_missing(on_missing_metadata)
    scenarios = list_riskbench_scenarios(root, scenario_types=scenario_types, split=split)
    metadata = (
        metadata_dir if isinstance(metadata_dir, RiskBenchMetadata) else RiskBenchMetadata(metadata_dir)
    )
    refuse_overlap(out_dir, root, [CLIPS_DIR], flag="out_dir", source_flag="the RiskBench root")
    summary = RiskBenchConversion()
    for scenario in _progress(scenarios, progress, "riskbench"):
        name = check_name(scenario.key, scenario.path)
        target = output_path(out_dir, CLIPS_DIR, scenario.scenario_type, name)
        if target.exists():
            summary.skipped_existing.append(target)
            continue
        try:
            td, annotation = load_riskbench_scenario(
                scenario.path, scenario.scenario_type, metadata, scenario_key=scenario.key
            )
        except MissingMetadataError as err:
            if on_missing_metadata == "raise":
                raise
            warnings.warn(f"skipping {scenario.path}: {err}", stacklevel=2)
            summary.skipped_missing_metadata.append(scenario.path)
            continue
        summary.written.append(save_clip(target, td, annotation))
    return summary
