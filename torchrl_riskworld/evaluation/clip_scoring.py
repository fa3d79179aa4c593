"""Per-slot values of a clip turned into RiskBench's predictions, over the actors it perceives.

A Table 2 method computes one value per frame and actor slot ([T, M]); :func:`slot_values` lists, in
each frame, exactly the actors perceived in it (:func:`~torchrl_riskworld.data.perception.perceived`),
which is what RiskBench's files hold. :func:`predictions_of` / :func:`scores_of` run a method over
loaded clips, :func:`score` applies RiskBench's metrics and :func:`best_threshold` picks a threshold
on one split (validation) with :mod:`~torchrl_riskworld.evaluation.pairs`' sweep.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import (
    CLIPS_DIR,
    TEST_SPLITS,
    ClipAnnotation,
    load_annotation,
    load_clip,
)
from torchrl_riskworld.data.labels import object_risk_target
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.evaluation.anticipation import anticipation
from torchrl_riskworld.evaluation.metrics import ID_MODULUS, evaluate_type, precision_recall_f1
from torchrl_riskworld.evaluation.pairs import pairs, threshold_sweep

Predictions = dict[int, dict[str, bool]]
LoadedClip = tuple[TensorDictBase, ClipAnnotation]
#: ``split -> [(clip, annotation)]``: how a fit reads the clips of the splits it may use.
SplitLoader = Callable[[str], Sequence[LoadedClip]]
# Splits a method is reported on (Table 2: data.clip_format.TEST_SPLITS); a split without clips is skipped.


def method_label(name: str, perception: str) -> str:
    """A method's table label: ``name``, with ``[oracle]`` when it reads the ground-truth actors."""
    return name if perception == "camera" else f"{name} [{perception}]"


def slot_values(
    clip: TensorDictBase, values: Tensor, perception: str = "camera"
) -> dict[int, dict[str, object]]:
    """``{frame: {actor_id: value}}`` over the actors perceived in each frame.

    Shapes:
        values: [T, M], one per frame and actor slot (bool or float).
    """
    mask = perceived(clip, perception)[0].tolist()
    ids = [str(i) for i in clip.get(keys.CLIP_ACTOR_ID)[0].tolist()]
    rows = values.tolist()
    frames = clip.get(keys.CLIP_FRAME).tolist()
    return {
        frame: {ids[m]: rows[t][m] for m, seen in enumerate(mask[t]) if seen}
        for t, frame in enumerate(frames)
    }


def flags_to_predictions(clip: TensorDictBase, flagged: Tensor, perception: str = "camera") -> Predictions:
    """RiskBench-format predictions from per-frame flags over the clip's actor slots.

    Shapes:
        flagged: [T, M] bool. Only the actors perceived in a frame are listed in it.
    """
    return slot_values(clip, flagged.bool(), perception)


def clip_directories(data: str | os.PathLike, split: str | None = None) -> Iterable[Path]:
    """The clip directories of a generated or converted dataset, optionally of one split."""
    root = Path(data) / CLIPS_DIR
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no clips (is {data} a dataset directory?)")
    for directory in sorted(root.glob("*/[!.]*")):
        if split is None or load_annotation(directory).split == split:
            yield directory


def load_clips(data: str | os.PathLike, split: str | None = None) -> list[LoadedClip]:
    """Every ``(clip, annotation)`` of a split (memory-mapped), sorted by type and name."""
    return [load_clip(directory) for directory in clip_directories(data, split)]


def split_loader(data: str | os.PathLike) -> SplitLoader:
    """``split -> [(clip, annotation)]`` of a dataset, each split loaded once (``"all"``: every clip)."""

    @functools.cache
    def clips(split: str) -> list[LoadedClip]:
        return load_clips(data, None if split == "all" else split)

    return clips


def by_type(entries: Iterable[tuple[ClipAnnotation, dict]]) -> dict[str, dict]:
    """``{type: {scenario: value}}`` from ``(annotation, value)`` pairs (every type a key)."""
    out: dict[str, dict] = {t: {} for t in keys.SCENARIO_TYPES}
    for annotation, frames in entries:
        out[annotation.scenario_type][annotation.name] = frames
    return out


def predictions_of(method, clips: Sequence[LoadedClip]) -> dict[str, dict[str, Predictions]]:
    """``method.flags`` on every clip, as ``{type: {scenario: {frame: {id: bool}}}}``."""
    return by_type((a, flags_to_predictions(c, method.flags(c, a), method.perception)) for c, a in clips)


def scores_of(method, clips: Sequence[LoadedClip]) -> dict[str, dict[str, dict[int, dict[str, float]]]]:
    """``method.scores`` on every clip, as ``{type: {scenario: {frame: {id: score}}}}``."""
    return by_type((a, slot_values(c, method.scores(c, a).double(), method.perception)) for c, a in clips)


def predict(baseline, data: str | os.PathLike, split: str | None = None) -> dict[str, dict[str, Predictions]]:
    """Predictions of one baseline on every clip of a split: ``{type: {scenario: {frame: {id: bool}}}}``."""
    return predictions_of(baseline, load_clips(data, split))


def score(predictions: dict[str, dict[str, Predictions]], metadata: str | os.PathLike) -> dict:
    """RiskBench metrics per type and pooled "all" F1, from predictions and a metadata directory.

    Where ``metadata`` is a generated dataset whose annotations record the ego's reaction, each
    windowed type also gets :func:`~torchrl_riskworld.evaluation.anticipation.anticipation`'s
    figures (``pre_reaction_recall``, ``median_lead_s``, ...).
    """
    results: dict = {}
    totals = dict(TP=0, FP=0, FN=0, TN=0)
    for scenario_type, scenarios in predictions.items():
        if not scenarios:
            continue
        results[scenario_type] = evaluate_type(scenarios, scenario_type, metadata)
        for name in totals:
            totals[name] += results[scenario_type][name]
    for scenario_type, figures in anticipation(predictions, metadata).items():
        results[scenario_type].update(figures)
    _, _, f1 = precision_recall_f1(totals["TP"], totals["FP"], totals["FN"])
    results["all"] = {"f1": f1, **totals}
    return results


def best_threshold(scores: dict, metadata: str | os.PathLike, grid: Sequence[float]) -> tuple[int, float]:
    """The index in ``grid`` of the threshold with the best All-F1 on ``scores``, and that F1.

    A pair is flagged when its score is ≥ the threshold; ties go to the first index
    (:func:`~torchrl_riskworld.evaluation.pairs.threshold_sweep`).
    """
    sweep = threshold_sweep(pairs(scores, metadata), grid)
    f1 = sweep["all_f1"]
    best = max(range(len(grid)), key=lambda i: (f1[i], -i))
    return best, f1[best]


def fitting_clips(clips: Sequence[LoadedClip], split: str) -> Sequence[LoadedClip]:
    """``clips``, after checking that they all belong to ``split`` (a fit never reads a test split).

    Raises:
        ValueError: no clip, or a clip of another split.
    """
    if not clips:
        raise ValueError(f"no clip in the {split!r} split to choose the parameters on")
    others = sorted({a.split for _, a in clips if a.split != split}, key=str)
    if others:
        raise ValueError(f"parameters are chosen on {split!r} only, got clips of {others}")
    return clips


def pair_targets(clip: TensorDictBase, annotation: ClipAnnotation) -> Tensor:
    """y_t^i of every frame and actor slot, as the metrics count it (``data.labels.object_risk_target``).

    The risk actor is the first of ``annotation.risk_actor_ids`` (ids compared modulo 65536).

    Shapes:
        Returns [T, M] bool.
    """
    ids = clip.get(keys.CLIP_ACTOR_ID)  # [T, M]
    T, M = ids.shape
    if not annotation.risk_actor_ids:
        return torch.zeros(T, M, dtype=torch.bool)
    is_risk = (ids % ID_MODULUS) == annotation.risk_actor_ids[0] % ID_MODULUS
    start, end = annotation.behavior_window or (0, -1)

    def column(value: int) -> Tensor:
        return torch.full((T,), value, dtype=torch.int64)

    return object_risk_target(
        clip.get(keys.CLIP_FRAME), is_risk, column(annotation.type_index), column(start), column(end)
    )


__all__ = [
    "LoadedClip",
    "Predictions",
    "SplitLoader",
    "TEST_SPLITS",
    "best_threshold",
    "by_type",
    "clip_directories",
    "fitting_clips",
    "flags_to_predictions",
    "load_clips",
    "method_label",
    "pair_targets",
    "predict",
    "predictions_of",
    "score",
    "scores_of",
    "slot_values",
    "split_loader",
]
