"""Analyses of a trained RiskWorld model beyond Table 2 (DESIGN §6), as numbers and figures.

    python -m torchrl_riskworld.experiments.analysis --checkpoint runs/tiny/best.pt --data DIR --out DIR

Writes ``OUT/analysis.json`` and ``OUT/figures/*.png``: the horizon-wise Brier score of the risk curve
against persistence (:func:`horizon_brier`), temporal separation, distance bins and the threshold sweep;
every choice comes from validation. What each number means: ``docs/analysis.md``.

Examples:
    >>> table = pairs({"collision": {"s": {1: {"7": 0.9, "8": 0.4}, 2: {"7": 0.2}}}},
    ...               truth={"collision": {"s": ScenarioTruth("7", 7, None, 2)}})
    >>> table.score.tolist(), table.positive.tolist(), table.frame.tolist()
    ([0.9, 0.4, 0.2], [True, False, True], [0, 0, 1])
    >>> sweep = threshold_sweep(table, [0.3, 0.5])
    >>> [round(f, 3) for f in sweep["all_f1"]], sweep["best"]["threshold"]  # 0.3: TP 1, FP 1, FN 1
    ([0.5, 0.667], 0.5)
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from torchrl_riskworld.cli import refuse_existing, run_main
from torchrl_riskworld.experiments.analysis_args import AnalysisArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint, resolve_features
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.clip_format import load_clip
from torchrl_riskworld.data.labels import temporal_risk_curve
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.evaluation.baselines import BASELINES, clip_directories, predict
from torchrl_riskworld.evaluation.metrics import (
    FPS,
    ScenarioTruth,
    brier_score,
    load_metadata,
    persistence_forecast,
    same_actor,
)
from torchrl_riskworld.evaluation.pairs import DEFAULT_GRID, Pairs, pairs, threshold_sweep
from torchrl_riskworld.evaluation.predict import model_outputs, predict_clips
from torchrl_riskworld.experiments.calibration import reliability_bins
from torchrl_riskworld.experiments.figures import make_figures
from torchrl_riskworld.experiments.report import analysis_summary
from torchrl_riskworld.geometry import distance

#: Scenario types with a risk actor (the ones the Brier score and the separation concern).
RISK_TYPES = ("interactive", "collision", "obstacle")
#: Edges of the distance bins [m]: <5, 5–10, 10–20, >20.
DISTANCE_EDGES = (0.0, 5.0, 10.0, 20.0, math.inf)
#: The horizon the Brier target is stated at [s] (the paper's H = 60 frames at 20 FPS).
REFERENCE_HORIZON = 3.0
#: z of a two-sided 95 % normal confidence interval.
Z95 = 1.959964
#: The Range rules compared in the distance bins (keys of ``baselines.BASELINES``).
DISTANCE_BASELINES = ("range5", "range10")


def _floats(values: Tensor | Sequence[float]) -> list[float | None]:
    # JSON has no NaN: a value that is undefined (no entry to average) becomes null.
    values = values.tolist() if isinstance(values, Tensor) else list(values)
    return [None if v is None or math.isnan(v) else float(v) for v in values]


def _ratio(num: int, den: int) -> float | None:
    return num / den if den else None


# --- the temporal risk curve on risk-source objects ---------------------------------------------


@torch.no_grad()
def collect_risk_curves(
    model: torch.nn.Module, dataset: ClipDataset, batch_size: int = 256
) -> dict[str, Tensor]:
    """The model's temporal risk curve and its target on the risk-source object of every window.

    Each window of :meth:`~torchrl_riskworld.data.clip_dataset.ClipDataset.iterate_windows` whose clip's
    main risk actor (its first annotated id) is a candidate at t gives one row. The forward sees
    the window without its ``("target", ...)`` keys and bookkeeping (as
    :func:`~torchrl_riskworld.evaluation.predict.predict_clips`); the targets are read afterwards.

    Args:
        model: a RiskWorld model whose K, H, N match the dataset's windows.
        dataset: the clips (one split).
        batch_size: windows per forward.

    Returns:
        ``prob`` σ(R̂_{t+k}) [R, H], ``target`` R*_{t+k} [R, H], ``mask`` future step logged [R, H] bool,
        ``score`` σ(r_t) [R], ``current_target`` R*_t [R], ``type_index`` [R] int64 (into
        ``keys.SCENARIO_TYPES``), ``clip`` [R] (index into ``dataset.annotations``) and ``frame`` [R]
        (clip frame number t), ``event_start`` / ``event_end`` [R] (a, b of the clip's event), R the
        number of such windows.
    """
    annotations = dataset.annotations
    risk_id = torch.tensor(
        [a.risk_actor_ids[0] if a.risk_actor_ids else -1 for a in annotations], dtype=torch.int64
    )
    event = torch.tensor([a.event_interval or [0, 0] for a in annotations], dtype=torch.int64)  # [C, 2] a, b
    has_event = torch.tensor([a.event_interval is not None for a in annotations])
    type_index = torch.tensor([a.type_index for a in annotations], dtype=torch.int64)
    names = (
        "prob",
        "target",
        "mask",
        "score",
        "current_target",
        "type_index",
        "clip",
        "frame",
        "event_start",
        "event_end",
    )
    rows: dict[str, list[Tensor]] = {name: [] for name in names}
    for window, result in model_outputs(model, dataset, batch_size):  # the model sees frames <= t only
        clip = window.get(keys.WINDOW_CLIP)  # [B]
        frame = window.get(keys.WINDOW_FRAME)  # [B]
        ids, mask = window.get(keys.OBJECT_ID), window.get(keys.OBJECT_MASK)  # [B, N]
        source = mask & (ids == risk_id[clip].unsqueeze(-1)) & (risk_id[clip] >= 0).unsqueeze(-1)  # [B, N]
        b, n = source.nonzero(as_tuple=True)  # at most one source per window
        start, end = event[clip[b], 0], event[clip[b], 1]
        # R*_t: the curve of frame t itself, i.e. step k = 1 of a window anchored at t - 1 (same H:
        # H also bounds how early the curve starts, a - H).
        now = temporal_risk_curve(
            frame[b] - 1, start, end, horizon=dataset.horizon, decay=dataset.curve_decay
        )[:, 0]
        rows["prob"].append(torch.sigmoid(result.get(keys.CURVE_LOGIT)[b, n].float()))
        rows["target"].append(window.get(keys.TARGET_CURVE)[b, n].float())
        rows["mask"].append(window.get(keys.FUTURE_MASK)[b, n])
        rows["score"].append(torch.sigmoid(result.get(keys.RISK_LOGIT)[b, n].float()))
        rows["current_target"].append(
            torch.where(has_event[clip[b]], now.float(), torch.zeros_like(now.float()))
        )
        rows["type_index"].append(type_index[clip[b]])
        rows["clip"].append(clip[b])
        rows["frame"].append(frame[b])
        rows["event_start"].append(start)
        rows["event_end"].append(end)
    H = dataset.horizon
    out = {
        name: torch.cat(parts)
        if parts
        else torch.zeros((0, H) if name in ("prob", "target", "mask") else (0,))
        for name, parts in rows.items()
    }
    out["mask"] = out["mask"].bool()
    for name in ("type_index", "clip", "frame", "event_start", "event_end"):
        out[name] = out[name].long()
    return out


def horizon_brier(
    curves: Mapping[str, Tensor], *, frame_dt: float, reference: float = REFERENCE_HORIZON
) -> dict:
    """Horizon-wise Brier scores of the rollout and of the persistence baselines (module docstring).

    Args:
        curves: :func:`collect_risk_curves`' output.
        frame_dt: Δt, one rollout step [s].
        reference: the horizon the headline comparison is read at [s]; the last step when the
            model's horizon is shorter (``at["seconds"]`` says which).

    Shapes:
        curves: prob, target, mask [R, H]; score, current_target, type_index, frame, event_start,
        event_end [R].

    Returns:
        ``{"horizon_s": [H], "all": subset, "before_event": subset, "near_event": subset,
        "after_event": subset, "reliability": {...}, "at": {...}}``; a subset is ``{"windows": int,
        "rollout": [H], "persistence": [H], "persistence_score": [H], "persistence_oracle": [H],
        "by_type": {type: {"windows", "rollout", "persistence"}}}`` (null where no entry counts).
        ``reliability`` is :func:`~torchrl_riskworld.experiments.calibration.reliability_bins` of the
        rollout's logged entries (10 bins; ``frequency`` is the mean soft target R* of a bin). ``at`` compares
        rollout and persistence on
        ``all`` at the reference step: ``seconds``, ``step``, both scores, ``reduction`` =
        1 − rollout / persistence and ``beats_persistence``.

    Examples:
        >>> curves = {"prob": torch.tensor([[0.5, 1.0]]), "target": torch.tensor([[0.5, 1.0]]),
        ...           "mask": torch.tensor([[True, True]]), "score": torch.tensor([0.0]),
        ...           "current_target": torch.tensor([0.5]), "type_index": torch.tensor([1]),
        ...           "frame": torch.tensor([10]), "event_start": torch.tensor([12]),
        ...           "event_end": torch.tensor([12])}
        >>> out = horizon_brier(curves, frame_dt=0.05)
        >>> out["all"]["rollout"], out["all"]["persistence"], out["at"]["step"], out["near_event"]["windows"]
        ([0.0, 0.0], [0.0, 0.25], 2, 1)
    """
    prob, target, mask = curves["prob"], curves["target"], curves["mask"]
    if prob.dim() != 2 or target.shape != prob.shape or mask.shape != prob.shape:
        raise ValueError(
            f"prob, target, mask must be [R, H] alike, got {[tuple(t.shape) for t in (prob, target, mask)]}"
        )
    R, H = prob.shape
    forecasts = {
        "rollout": prob,
        "persistence": persistence_forecast(prob[:, 0], H),
        "persistence_score": persistence_forecast(curves["score"], H),
        "persistence_oracle": persistence_forecast(curves["current_target"], H),
    }
    t, a, b = curves["frame"], curves["event_start"], curves["event_end"]
    before, after = t + H < a - H, t >= b  # no step t+k (k = 1..H) reaches [a - H, b]
    subsets = {
        "all": torch.ones(R, dtype=torch.bool),
        "before_event": before,
        "near_event": ~before & ~after,
        "after_event": after,
    }
    out: dict = {"horizon_s": [round((k + 1) * frame_dt, 6) for k in range(H)]}
    for name, rows in subsets.items():
        out[name] = _subset_brier(forecasts, target, mask, rows, curves["type_index"])
    out["reliability"] = reliability_bins(prob[mask], target[mask], num_bins=10)
    out["at"] = _at_reference(out["all"], frame_dt=frame_dt, reference=reference, horizon=H)
    return out


def _subset_brier(
    forecasts: Mapping[str, Tensor], target: Tensor, mask: Tensor, rows: Tensor, type_index: Tensor
) -> dict:
    # One subset's Brier curve per forecast, and per scenario type for rollout and persistence.
    entry_mask = mask & rows.unsqueeze(-1)  # [R, H]
    subset: dict = {"windows": int(rows.sum())}
    for method, forecast in forecasts.items():
        subset[method] = _floats(brier_score(forecast, target, entry_mask))
    subset["by_type"] = {}
    for index, scenario_type in enumerate(keys.SCENARIO_TYPES):
        of_type = rows & (type_index == index)
        if of_type.any():
            type_mask = mask & of_type.unsqueeze(-1)
            subset["by_type"][scenario_type] = {
                "windows": int(of_type.sum()),
                **{
                    m: _floats(brier_score(forecasts[m], target, type_mask))
                    for m in ("rollout", "persistence")
                },
            }
    return subset


def _at_reference(scores: dict, *, frame_dt: float, reference: float, horizon: int) -> dict:
    # Rollout against persistence at the reference horizon (the last step when the model's is shorter).
    step = max(1, min(horizon, round(reference / frame_dt)))
    rollout, persistence = scores["rollout"][step - 1], scores["persistence"][step - 1]
    comparable = rollout is not None and persistence is not None
    return {
        "seconds": round(step * frame_dt, 6),
        "step": step,
        "requested_seconds": reference,
        "rollout": rollout,
        "persistence": persistence,
        "reduction": 1.0 - rollout / persistence if comparable and persistence > 0 else None,
        "beats_persistence": bool(rollout < persistence) if comparable else None,
    }


def fit_calibration(prob: Tensor, target: Tensor, bins: int = 20) -> Tensor:
    """Histogram-binning recalibration: the mean target of each of ``bins`` equal-width probability bins.

    An empty bin maps to its centre. Fit it on validation; :func:`apply_calibration` maps probabilities.

    Shapes:
        prob, target: [M]. Returns [bins].

    Examples:
        >>> table = fit_calibration(torch.tensor([0.1, 0.2, 0.9]), torch.tensor([0.0, 1.0, 1.0]), bins=2)
        >>> table.tolist(), apply_calibration(table, torch.tensor([0.3, 0.7])).tolist()
        ([0.5, 1.0], [0.5, 1.0])
    """
    if prob.shape != target.shape or prob.dim() != 1:
        raise ValueError(f"prob {tuple(prob.shape)} and target {tuple(target.shape)} must be [M] alike")
    index = (prob.double() * bins).long().clamp(0, bins - 1)
    count = torch.bincount(index, minlength=bins)
    mean = torch.bincount(index, weights=target.double(), minlength=bins) / count.clamp_min(1)
    centre = (torch.arange(bins, dtype=torch.float64) + 0.5) / bins
    return torch.where(count > 0, mean, centre)


def apply_calibration(table: Tensor, prob: Tensor) -> Tensor:
    """Recalibrated probabilities: ``table`` (:func:`fit_calibration`) read at each probability's bin. Shapes:
    any."""
    bins = table.shape[0]
    return table[(prob.double() * bins).long().clamp(0, bins - 1)].to(prob.dtype)


# --- scores of (frame, actor) pairs ----------------------------------------------------------------


def actor_distances(
    data: str | os.PathLike, split: str | None = None
) -> dict[str, dict[int, dict[str, float]]]:
    """Ego–actor centre distance of every present actor in every frame: ``{scenario: {frame: {id: m}}}``."""
    out: dict[str, dict[int, dict[str, float]]] = {}
    for directory in clip_directories(data, split):
        clip, annotation = load_clip(directory)
        gap = distance(
            clip.get(keys.CLIP_ACTOR_XY).float(), clip.get(keys.CLIP_EGO_XY).float().unsqueeze(1)
        )  # [T, M]
        present = clip.get(keys.CLIP_ACTOR_PRESENT)
        ids = [str(i) for i in clip.get(keys.CLIP_ACTOR_ID)[0].tolist()]
        frames = clip.get(keys.CLIP_FRAME).tolist()
        gap, present = gap.tolist(), present.tolist()
        out[annotation.name] = {
            frame: {ids[m]: gap[t][m] for m in range(len(ids)) if present[t][m]}
            for t, frame in enumerate(frames)
        }
    return out


def distance_bins(table: Pairs, flagged: Tensor, edges: Sequence[float] = DISTANCE_EDGES) -> dict:
    """Recall TP / (TP + FN) and false-positive rate FP / (FP + TN) of the pairs in each distance bin.

    Args:
        table: pairs with distances (:func:`pairs` with ``distances``).
        flagged: [P] bool, the decision of each pair.
        edges: bin edges [m], increasing; bin i is [edges[i], edges[i+1]).

    Returns:
        ``{"edges", "labels", "recall", "fpr", "positives", "negatives"}``, lists over bins (recall or
        FPR null in a bin without positives or negatives).

    Examples:
        >>> table = Pairs(score=torch.zeros(4, dtype=torch.float64), positive=torch.tensor([True, True, False,
        ...     False]),
        ...               type_index=torch.zeros(4, dtype=torch.int64), frame=torch.zeros(4,
        ...     dtype=torch.int64),
        ...               frame_type=torch.zeros(1, dtype=torch.int64),
        ...               distance=torch.tensor([3.0, 12.0, 4.0, 30.0], dtype=torch.float64))
        >>> out = distance_bins(table, torch.tensor([True, False, True, False]))
        >>> out["labels"], out["recall"], out["fpr"]
        (['<5 m', '5–10 m', '10–20 m', '>20 m'], [1.0, None, 0.0, None], [1.0, None, None, 0.0])
    """
    if flagged.shape != table.score.shape:
        raise ValueError(
            f"flagged {tuple(flagged.shape)} must be one decision per pair {tuple(table.score.shape)}"
        )
    if torch.isnan(table.distance).any():
        raise ValueError(
            "the pairs carry no distances (build them with pairs(..., distances=actor_distances(...)))"
        )
    out: dict = {
        "edges": [float(e) for e in edges],
        "labels": [],
        "recall": [],
        "fpr": [],
        "positives": [],
        "negatives": [],
    }
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = (table.distance >= low) & (table.distance < high)
        pos, neg = inside & table.positive, inside & ~table.positive
        out["labels"].append(
            f"<{high:g} m" if low == 0 else f">{low:g} m" if math.isinf(high) else f"{low:g}–{high:g} m"
        )
        out["recall"].append(_ratio(int((pos & flagged).sum()), int(pos.sum())))
        out["fpr"].append(_ratio(int((neg & flagged).sum()), int(neg.sum())))
        out["positives"].append(int(pos.sum()))
        out["negatives"].append(int(neg.sum()))
    return out


# --- temporal separation -----------------------------------------------------------------------------


def _mean_ci(values: Tensor) -> tuple[list, list, list, list]:
    # Column-wise mean, 95 % normal CI over the finite rows of [S, L]; counts per column.
    finite = torch.isfinite(values)
    n = finite.sum(0)
    zeroed = torch.where(finite, values, torch.zeros_like(values))
    mean = zeroed.sum(0) / n
    var = torch.where(finite, (values - mean).square(), torch.zeros_like(values)).sum(0) / (n - 1).clamp_min(
        1
    )
    half = Z95 * var.sqrt() / n.clamp_min(1).sqrt()
    half = torch.where(n > 1, half, torch.full_like(half, math.nan))
    return _floats(mean), _floats(mean - half), _floats(mean + half), n.tolist()


def temporal_separation(
    scores_by_type: Mapping,
    metadata_dir: str | os.PathLike | None = None,
    *,
    seconds: float = 3.0,
    fps: int = FPS,
    truth: Mapping[str, Mapping[str, ScenarioTruth]] | None = None,
) -> dict:
    """Mean score of the risk source and of the strongest non-risk actor from −``seconds`` to the critical
    frame.

    For each scenario with a risk actor and each frame T + o, o = −seconds·fps … 0 (T the critical
    frame), the source's score and the largest score of the other listed actors (0 when there is
    none) are taken; frames where the source is not listed are skipped. Means and 95 % CIs are
    over scenarios, per frame.

    Args:
        scores_by_type: ``{type: {scenario: {frame: {actor_id: score}}}}``; frame keys int or str.
        metadata_dir: RiskBench metadata (a dataset directory); or ``truth``: ``{type: {scenario:
        ScenarioTruth}}``.
        seconds: how far before the critical frame [s].
        fps: frames per second.

    Returns:
        ``{type: {"offsets_s": [L], "source": {"mean", "low", "high", "n"}, "distractor": {...},
        "scenarios": int, "outranks_at_critical": fraction or null}}`` for the risk types present.

    Examples:
        >>> truth = {"collision": {"a": ScenarioTruth("7", 7, None, 10), "b": ScenarioTruth("7", 7, None,
        ...     10)}}
        >>> scores = {"collision": {"a": {10: {"7": 0.8, "8": 0.1}}, "b": {"10": {"7": 0.6, "9": 0.7}}}}
        >>> out = temporal_separation(scores, truth=truth, seconds=0.05, fps=20)["collision"]
        >>> out["offsets_s"], out["source"]["mean"][0], round(out["source"]["mean"][1],
        ...     3)  # no score at -0.05 s
        ([-0.05, 0.0], None, 0.7)
        >>> round(out["distractor"]["mean"][1], 3), out["outranks_at_critical"]
        (0.4, 0.5)
    """
    if truth is None and metadata_dir is None:
        raise ValueError("give metadata_dir or truth")
    lead = round(seconds * fps)
    offsets = list(range(-lead, 1))
    out: dict = {}
    for scenario_type in RISK_TYPES:
        scenarios = scores_by_type.get(scenario_type) or {}
        if not scenarios:
            continue
        known = truth[scenario_type] if truth is not None else load_metadata(metadata_dir, scenario_type)
        source = torch.full((len(scenarios), len(offsets)), math.nan, dtype=torch.float64)
        distractor = source.clone()
        for row, (scenario, frames) in enumerate(scenarios.items()):
            scenario_truth = known[scenario]
            by_frame = {int(f): actors for f, actors in frames.items()}
            for column, offset in enumerate(offsets):
                actors = by_frame.get(scenario_truth.critical_frame + offset) or {}
                mine = [float(v) for a, v in actors.items() if same_actor(a, scenario_truth.risk_id)]
                if not mine:
                    continue
                source[row, column] = max(mine)
                distractor[row, column] = max(
                    (float(v) for a, v in actors.items() if not same_actor(a, scenario_truth.risk_id)),
                    default=0.0,
                )
        at_critical = torch.isfinite(source[:, -1])
        entry: dict = {"offsets_s": [round(o / fps, 6) for o in offsets], "scenarios": len(scenarios)}
        for name, values in (("source", source), ("distractor", distractor)):
            mean, low, high, n = _mean_ci(values)
            entry[name] = {"mean": mean, "low": low, "high": high, "n": n}
        outranks = (source[:, -1] > distractor[:, -1]) & at_critical
        entry["outranks_at_critical"] = _ratio(int(outranks.sum()), int(at_critical.sum()))
        out[scenario_type] = entry
    return out


# --- everything, for one checkpoint ----------------------------------------------------------------


def analyse(
    checkpoint: str | os.PathLike,
    data: str | os.PathLike,
    *,
    split: str = "test",
    val_split: str = "val",
    out: str | os.PathLike | None = None,
    batch_size: int = 256,
    features: str | None = "auto",
    grid: Sequence[float] = DEFAULT_GRID,
    figures: bool = True,
    progress: bool = False,
) -> dict:
    """Every analysis of the module for one checkpoint (module docstring); writes them under ``out``.

    Args:
        checkpoint: a checkpoint of the training recipe (:mod:`torchrl_riskworld.experiments.train`); its η
        (chosen on validation) is used.
        data: the dataset directory.
        split: the split reported (``"test"``).
        val_split: the split the threshold sweep is made on.
        out: where ``analysis.json`` and ``figures/*.png`` go (None: nothing is written).
        batch_size: windows per forward.
        features: feature-cache tag; ``"auto"``: the one the checkpoint was trained with.
        grid: thresholds of the sweep.
        figures: draw the figures (needs matplotlib) when ``out`` is given.
        progress: tqdm bars while loading clips.

    Returns:
        The content of ``analysis.json``: ``checkpoint``, ``data``, ``split``, ``val_split``, ``threshold``
        (η), ``horizon``, ``frame_dt``, ``brier``, ``brier_recalibrated`` and ``calibration`` (the
        histogram-binning table fitted on ``val_split``), ``separation``, ``distance`` (``{method: bins}``),
        ``threshold_sweep`` (``{val_split: ..., split: ..., "chosen": η}``) and ``figures`` (file names under
        ``out``).
    """
    model, cfg, eta = model_from_checkpoint(checkpoint)
    features = resolve_features(checkpoint, cfg, features)
    if split == val_split:
        raise ValueError(f"the reported split ({split}) must differ from the one thresholds are chosen on")
    dataset = ClipDataset.from_config(data, cfg, split=split, features=features, progress=progress)
    scores = predict_clips(model, dataset, batch_size)
    curves = collect_risk_curves(model, dataset, batch_size)
    del dataset
    validation = ClipDataset.from_config(data, cfg, split=val_split, features=features, progress=progress)
    val_scores = predict_clips(model, validation, batch_size)
    val_curves = collect_risk_curves(model, validation, batch_size)
    del validation
    calibration = fit_calibration(
        val_curves["prob"][val_curves["mask"]], val_curves["target"][val_curves["mask"]]
    )
    recalibrated = {**curves, "prob": apply_calibration(calibration, curves["prob"])}

    test_pairs, by_distance = _distance_analysis(scores, data, split, eta)
    val_sweep = threshold_sweep(pairs(val_scores, data), grid)
    results = {
        "checkpoint": str(checkpoint),
        "data": str(data),
        "split": split,
        "val_split": val_split,
        "threshold": eta,
        "horizon": cfg.horizon,
        "frame_dt": cfg.frame_dt,
        "brier": horizon_brier(curves, frame_dt=cfg.frame_dt),
        "brier_recalibrated": horizon_brier(recalibrated, frame_dt=cfg.frame_dt),
        "calibration": {"fitted_on": val_split, "table": calibration.tolist()},
        "separation": temporal_separation(scores, data),
        "distance": by_distance,
        "threshold_sweep": {val_split: val_sweep, split: threshold_sweep(test_pairs, grid), "chosen": eta},
        "figures": {},
    }
    if out is not None:
        _write(results, Path(out), figures=figures)
    return results


def _distance_analysis(scores: dict, data, split: str, eta: float) -> tuple[Pairs, dict]:
    # The split's (frame, actor) pairs of RiskWorld, and recall / FPR by distance for it and the Range rules.
    distances = actor_distances(data, split)
    test_pairs = pairs(scores, data, distances)
    by_distance = {"RiskWorld": distance_bins(test_pairs, test_pairs.score >= eta)}
    for name in DISTANCE_BASELINES:
        baseline = BASELINES[name]
        baseline_pairs = pairs(predict(baseline, data, split), data, distances)
        by_distance[baseline.name] = distance_bins(baseline_pairs, baseline_pairs.score >= 0.5)
    return test_pairs, by_distance


def _write(results: dict, out: Path, *, figures: bool) -> None:
    # analysis.json, and the figures (their names recorded in it) when asked for.
    if figures:
        paths = make_figures(results, out / "figures")
        results["figures"] = {name: path.relative_to(out).as_posix() for name, path in paths.items()}
    write_json_atomic(out / "analysis.json", results)


@one_writer()
def run_analysis(args: AnalysisArgs) -> dict:
    """:func:`analyse` as ``args`` say, its summary printed; returns its results.

    Raises:
        ValueError: ``batch_size`` below 1. FileNotFoundError: no such checkpoint. FileExistsError:
            ``out`` holds results and not ``force``.
    """
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    args.check_checkpoint()
    refuse_existing(args.out, force=args.force)
    results = analyse(
        args.checkpoint,
        args.data,
        split=args.split,
        val_split=args.val_split,
        out=args.out,
        batch_size=args.batch_size,
        features=args.feature_tag(),
        figures=args.figures,
        progress=args.progress,
    )
    print(analysis_summary(results))
    print(f"\nanalysis: {Path(args.out) / 'analysis.json'}")
    return results


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_analysis(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
