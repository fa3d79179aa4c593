"""RiskBench's scored (scenario, frame, actor) pairs, flat, and the metrics against a threshold η.

:func:`pairs` flattens ``{type: {scenario: {frame: {actor_id: score}}}}`` predictions with their
RiskBench truth; :func:`threshold_sweep` counts TP / FP / FN per type and the non-interactive FA at
every η of a grid, as :func:`~torchrl_riskworld.evaluation.metrics.evaluate_type` counts them. The
trainer's and the evaluation's choice of η (:func:`~torchrl_riskworld.evaluation.predict.choose_threshold`)
and the analysis' threshold figure both read this one sweep.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.evaluation.metrics import ScenarioTruth, load_metadata, precision_recall_f1

#: Default grid of thresholds: 0.01, 0.02, …, 0.99.
DEFAULT_GRID = tuple(round(0.01 * i, 2) for i in range(1, 100))


@dataclass(frozen=True)
class Pairs:
    """Every listed (scenario, frame, actor) pair of a set of predictions, flat.

    Attributes:
        score: [P] float64, the score (1.0 / 0.0 for boolean predictions).
        positive: [P] bool, RiskBench's truth of the pair (:meth:`ScenarioTruth.positive`).
        type_index: [P] int64, index of the pair's scenario type in ``keys.SCENARIO_TYPES``.
        frame: [P] int64, index of the pair's (scenario, frame) in ``frame_type``.
        frame_type: [G] int64, scenario type of each listed frame (a frame listing no actor has no pair
            and is not counted, as in RiskBench's FA).
        distance: [P] float64, ego–actor centre distance [m] (NaN when no distances were given).
    """

    score: Tensor
    positive: Tensor
    type_index: Tensor
    frame: Tensor
    frame_type: Tensor
    distance: Tensor


def pairs(
    predictions_by_type: Mapping,
    metadata_dir: str | os.PathLike | None = None,
    distances: Mapping | None = None,
    *,
    truth: Mapping[str, Mapping[str, ScenarioTruth]] | None = None,
) -> Pairs:
    """Flatten ``{type: {scenario: {frame: {actor_id: score or bool}}}}`` into :class:`Pairs`.

    Args:
        predictions_by_type: scores (:func:`~torchrl_riskworld.evaluation.predict.predict_clips`) or
            boolean predictions; frame keys int or str.
        metadata_dir: RiskBench metadata of the scenarios (a dataset directory), read per type.
        distances: :func:`~torchrl_riskworld.experiments.analysis.actor_distances` of the same clips
        (optional).
        truth: ``{type: load_metadata(...)}`` instead of ``metadata_dir`` (tests).

    Raises:
        ValueError: a scenario absent from the metadata, or a listed actor without a distance.
    """
    if truth is None and metadata_dir is None:
        raise ValueError("give metadata_dir or truth")
    score, positive, type_index, frame_of, frame_type, dist = [], [], [], [], [], []
    for scenario_type, scenarios in predictions_by_type.items():
        if not scenarios:
            continue
        index = keys.SCENARIO_TYPES.index(scenario_type)
        known = truth[scenario_type] if truth is not None else load_metadata(metadata_dir, scenario_type)
        for scenario, frames in scenarios.items():
            if scenario not in known:
                raise ValueError(f"{scenario_type}: scenario {scenario!r} is not in the metadata")
            scenario_truth = known[scenario]
            scenario_dist = None if distances is None else distances[scenario]
            for frame, actors in frames.items():
                if not actors:
                    continue
                t = int(frame)
                frame_type.append(index)
                for actor, value in actors.items():
                    score.append(float(value))
                    positive.append(scenario_truth.positive(t, actor))
                    type_index.append(index)
                    frame_of.append(len(frame_type) - 1)
                    if scenario_dist is not None:
                        try:
                            dist.append(scenario_dist[t][str(actor)])
                        except KeyError as error:
                            raise ValueError(
                                f"{scenario}: no distance for actor {actor} at frame {t}"
                            ) from error
    n = len(score)
    return Pairs(
        score=torch.tensor(score, dtype=torch.float64),
        positive=torch.tensor(positive, dtype=torch.bool).reshape(n),
        type_index=torch.tensor(type_index, dtype=torch.int64).reshape(n),
        frame=torch.tensor(frame_of, dtype=torch.int64).reshape(n),
        frame_type=torch.tensor(frame_type, dtype=torch.int64),
        distance=torch.tensor(dist, dtype=torch.float64)
        if distances is not None
        else torch.full((n,), math.nan, dtype=torch.float64),
    )


def threshold_sweep(table: Pairs, grid: Sequence[float] = DEFAULT_GRID) -> dict:
    """All-F1 (pooled over the four types), per-type F1 and non-interactive FA at every η of ``grid``.

    Counts follow :func:`~torchrl_riskworld.evaluation.metrics.evaluate_type` (a pair is flagged when its
    score is ≥ η; FA = frames of non-interactive clips with any actor flagged / frames listing an
    actor), so each point equals the metrics of ``threshold_predictions(scores, η)``.

    Returns:
        ``{"thresholds": [G], "all_f1": [G], "f1": {type: [G]}, "FA": [G], "best": {"threshold", "all_f1"}}``;
        ``best`` is the η of largest All-F1, ties to the smallest η (as ``predict.choose_threshold``).
    """
    if len(grid) == 0:
        raise ValueError("grid must hold at least one threshold")
    frames = table.frame_type.shape[0]
    # A frame is flagged at η exactly when its largest score is >= η.
    frame_max = torch.full((frames,), -math.inf, dtype=torch.float64).scatter_reduce(
        0, table.frame, table.score, reduce="amax"
    )  # [G_frames]
    non_interactive = table.frame_type == keys.SCENARIO_TYPES.index("non-interactive")
    out: dict = {
        "thresholds": [float(e) for e in grid],
        "all_f1": [],
        "f1": {t: [] for t in keys.SCENARIO_TYPES},
        "FA": [],
    }
    types = len(keys.SCENARIO_TYPES)
    for eta in grid:
        flagged = table.score >= eta
        tp = torch.bincount(table.type_index[flagged & table.positive], minlength=types)
        fp = torch.bincount(table.type_index[flagged & ~table.positive], minlength=types)
        fn = torch.bincount(table.type_index[~flagged & table.positive], minlength=types)
        for index, scenario_type in enumerate(keys.SCENARIO_TYPES):
            out["f1"][scenario_type].append(
                precision_recall_f1(int(tp[index]), int(fp[index]), int(fn[index]))[2]
            )
        out["all_f1"].append(precision_recall_f1(int(tp.sum()), int(fp.sum()), int(fn.sum()))[2])
        listed = int(non_interactive.sum())
        out["FA"].append(int((frame_max[non_interactive] >= eta).sum()) / listed if listed else 0.0)
    best = max(range(len(grid)), key=lambda i: (out["all_f1"][i], -i))
    out["best"] = {"threshold": float(grid[best]), "all_f1": out["all_f1"][best]}
    return out


__all__ = ["DEFAULT_GRID", "Pairs", "pairs", "threshold_sweep"]
