"""A method read back from the prediction files an evaluation command wrote, for the per-clip analyses.

``python -m torchrl_riskworld.evaluation --out RUN`` and ``evaluation.baselines --out RUN`` write each
method's flags as ``RUN/{split}/{method}/{type}.json`` (RiskBench's format) and, for RiskWorld, its scores
as ``RUN/{split}/{method}/scores/{type}.json`` (``{scenario: {frame: {actor id: score}}}``).
:class:`StoredPredictions` gives those files Table 2's interface (``flags`` and ``scores`` [T, M] of a
clip, and ``listed``: the pairs the files hold, which are the candidates the method perceived), so that
:mod:`~torchrl_riskworld.evaluation.decision_time` analyses a trained checkpoint's predictions exactly as
they were scored, without running the model again.

Examples:
    >>> stored = StoredPredictions("m", {"s": {3: {"7": True}}}, {"s": {3: {"7": 0.9}}})
    >>> stored.value("s", 3, "7"), stored.value("s", 4, "7")
    (0.9, None)
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.json_io import read_json
from torchrl_riskworld.evaluation.metrics import ID_MODULUS
from torchrl_riskworld.evaluation.prediction_files import load_predictions
from torchrl_riskworld.keys import SCENARIO_TYPES

#: The subdirectory of a method's predictions that holds its scores, where the command wrote them.
SCORES_DIR = "scores"

Frames = dict[str, dict[int, dict[str, object]]]


def load_scores(path: str | os.PathLike) -> dict[str, dict[int, dict[str, float]]]:
    """Read a scores file ``{scenario: {frame: {actor id: score}}}``; frames become ints.

    Raises:
        FileNotFoundError: the file is missing. ValueError: not of that nesting, a frame that is not a
            decimal integer, or a score that is not a finite number (the message names where).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    raw = read_json(path, error=ValueError)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level, got {type(raw).__name__}")
    out: dict[str, dict[int, dict[str, float]]] = {}
    for scenario, frames in raw.items():
        if not isinstance(frames, dict):
            raise ValueError(f"{path}: {scenario!r} should map frames to scores")
        for frame, actors in frames.items():
            if not (isinstance(frame, str) and frame.isdigit() and isinstance(actors, dict)):
                raise ValueError(f"{path}: {scenario!r} frame {frame!r} should be a decimal key of an object")
            for actor, value in actors.items():
                if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                    raise ValueError(f"{path}: {scenario!r} frame {frame} actor {actor}: not a finite score")
            out.setdefault(scenario, {})[int(frame)] = {str(a): float(v) for a, v in actors.items()}
    return out


@dataclass(frozen=True)
class StoredPredictions:
    """One method's stored flags (and scores, where written), with Table 2's per-clip interface.

    Args:
        name: the method's label.
        stored_flags: ``{scenario: {frame: {actor id: flagged}}}``, every type together.
        stored_scores: the same with scores, or None (its values are then the flags as 0/1).
    """

    name: str
    stored_flags: Mapping[str, Mapping[int, Mapping[str, bool]]]
    stored_scores: Mapping[str, Mapping[int, Mapping[str, float]]] | None = None

    @classmethod
    def read(cls, method_dir: str | os.PathLike) -> StoredPredictions:
        """The method of ``method_dir`` (``RUN/{split}/{method}``), named after the directory.

        Raises:
            FileNotFoundError: no ``{type}.json`` in it. ValueError: a file that does not read.
        """
        method_dir = Path(method_dir)
        flags: Frames = {}
        scores: Frames = {}
        for scenario_type in SCENARIO_TYPES:
            if (method_dir / f"{scenario_type}.json").is_file():
                flags.update(load_predictions(method_dir / f"{scenario_type}.json"))
            if (method_dir / SCORES_DIR / f"{scenario_type}.json").is_file():
                scores.update(load_scores(method_dir / SCORES_DIR / f"{scenario_type}.json"))
        if not flags:
            raise FileNotFoundError(f"{method_dir}: no predictions ({{type}}.json)")
        return cls(method_dir.name, flags, scores or None)

    def value(self, scenario: str, frame: int, actor: str) -> float | None:
        """The stored score (or flag as 0/1) of one pair; None where the files do not list it."""
        source = self.stored_flags if self.stored_scores is None else self.stored_scores
        value = source.get(scenario, {}).get(frame, {}).get(actor)
        return None if value is None else float(value)

    def _grid(self, clip, annotation, source: Mapping, fill: float) -> Tensor:
        # [T, M] of the stored values of the clip's (frame, slot) pairs, `fill` where none is stored.
        if annotation.name not in self.stored_flags:
            raise ValueError(f"{self.name}: no predictions for {annotation.name}")
        frames = clip.get(keys.CLIP_FRAME).tolist()
        ids = (clip.get(keys.CLIP_ACTOR_ID) % ID_MODULUS).tolist()
        scenario = source.get(annotation.name, {})
        out = torch.full((len(frames), len(ids[0]) if ids else 0), fill, dtype=torch.float64)
        for row, (frame, row_ids) in enumerate(zip(frames, ids, strict=True)):
            listed = {int(actor) % ID_MODULUS: value for actor, value in scenario.get(int(frame), {}).items()}
            for slot, actor in enumerate(row_ids):
                if actor in listed:
                    out[row, slot] = float(listed[actor])
        return out

    def listed(self, clip, annotation) -> Tensor:
        """[T, M] bool: the pairs the files list (the candidates the method perceived and scored)."""
        return ~torch.isnan(self._grid(clip, annotation, self.stored_flags, math.nan))

    def flags(self, clip, annotation) -> Tensor:
        """[T, M] bool: the stored flags (False where not listed)."""
        return self._grid(clip, annotation, self.stored_flags, 0.0) > 0.5

    def scores(self, clip, annotation) -> Tensor:
        """[T, M] float64: the stored scores, or the flags as 0/1 without scores; −inf where not listed."""
        source = self.stored_flags if self.stored_scores is None else self.stored_scores
        return self._grid(clip, annotation, source, -math.inf)


def stored_methods(results: str | os.PathLike, split: str) -> dict[str, StoredPredictions]:
    """``{method: StoredPredictions}`` of every ``results/{split}/{method}/`` that holds predictions.

    Raises:
        FileNotFoundError: none there.
    """
    root = Path(results) / split
    methods = {}
    for method_dir in sorted(p for p in root.glob("*/") if p.is_dir()):
        if any((method_dir / f"{t}.json").is_file() for t in SCENARIO_TYPES):
            methods[method_dir.name] = StoredPredictions.read(method_dir)
    if not methods:
        raise FileNotFoundError(f"{root}: no predictions ({{method}}/{{type}}.json)")
    return methods


__all__ = ["SCORES_DIR", "StoredPredictions", "load_scores", "stored_methods"]
