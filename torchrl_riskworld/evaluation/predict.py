"""Causal per-frame inference of a RiskWorld model over a dataset, and the decision threshold η.

:func:`predict_clips` scores every perceived actor of every frame from frames up to t only (targets and
bookkeeping dropped before the forward); :func:`threshold_predictions` turns scores into RiskBench's
booleans and :func:`choose_threshold` picks η on validation by pooled micro-F1. Non-finite scores raise
:class:`NonFiniteScoreError`. Details: ``docs/metrics.md``, "Causal prediction and the threshold η".
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping, Sequence

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.evaluation.pairs import DEFAULT_GRID, pairs, threshold_sweep

Scores = dict[str, dict[str, dict[int, dict[str, float]]]]  # {type: {scenario: {frame: {actor_id: score}}}}

#: What a window holds beyond the model's inputs at t: the targets and bookkeeping, the scenario
#: type (a label) and the ego's logged future actions (what the ego did after t).
NOT_INPUTS = (keys.TARGET, keys.WINDOW, keys.SCENARIO_TYPE, keys.EGO_FUTURE_ACTION)


class NonFiniteScoreError(ValueError):
    """A model gave a NaN/inf risk logit (or a score is not finite); the message says where."""


def model_inputs(window, *, logged_actions: bool = False):
    """The window without :data:`NOT_INPUTS`: frames up to t and nothing else.

    ``logged_actions=True`` keeps ``("ego", "future_action")``: the scores of an action-conditioned
    model given what the ego did (its conditional use, as in training; not a causal prediction).
    """
    drop = [key for key in NOT_INPUTS if not (logged_actions and key == keys.EGO_FUTURE_ACTION)]
    return window.exclude(*drop)


@torch.no_grad()
def model_outputs(
    model: torch.nn.Module, dataset: ClipDataset, batch_size: int = 256, *, logged_actions: bool = False
) -> Iterator[tuple]:
    """``(window, result)`` for every window batch of ``dataset``, the model in eval mode (restored after).

    The forward sees :func:`model_inputs` of each window (frames ≤ t only); ``window`` keeps its
    targets for scoring. ``model`` may be any TensorDict module over the model's inputs (e.g.
    :class:`~torchrl_riskworld.modules.uncertainty.SampledRollouts`).

    Raises:
        ValueError: an action-conditioned model (``action_dim > 0``) without ``logged_actions=True``:
            offline it would read the logged future actions, which give the future away; run it
            with an agent's actions (:mod:`torchrl_riskworld.rl.model_based`), or score it given the
            logged actions knowingly (training's validation does, to pick its checkpoint).
    """
    if not logged_actions and keys.EGO_FUTURE_ACTION in set(getattr(model, "in_keys", ())):
        raise ValueError(
            "the model is action-conditioned (it reads ('ego', 'future_action')): offline evaluation "
            "has only the logged future actions, which leak the future; evaluate it with an agent"
        )
    was_training = model.training
    model.eval()
    try:
        for window in dataset.iterate_windows(batch_size):
            yield window, model(model_inputs(window, logged_actions=logged_actions))
    finally:
        model.train(was_training)


def candidate_scores(
    model: torch.nn.Module, dataset: ClipDataset, batch_size: int = 256, extra_keys: tuple = ()
) -> dict[str, torch.Tensor]:
    """The logit, label and scenario type of every valid candidate of every window (one row each).

    Args:
        model: a RiskWorld model (or a module writing its keys) whose K, H, N match the windows.
        dataset: the split.
        batch_size: windows per forward.
        extra_keys: further per-candidate output keys ([B, N]) to collect, e.g. ``keys.RISK_STD``.

    Returns:
        ``{"logit": [P], "label": [P] bool, "type_index": [P] int64, key: [P] for each extra key}``.
    """
    rows: dict = {"logit": [], "label": [], "type_index": [], **{key: [] for key in extra_keys}}
    for window, result in model_outputs(model, dataset, batch_size):
        mask = window.get(keys.OBJECT_MASK)  # [B, N]
        kind = window.get(keys.SCENARIO_TYPE).unsqueeze(-1).expand_as(mask)  # [B, N]
        rows["logit"].append(result.get(keys.RISK_LOGIT)[mask].float())
        rows["label"].append(window.get(keys.TARGET_RISK)[mask] > 0.5)
        rows["type_index"].append(kind[mask])
        for key in extra_keys:
            rows[key].append(result.get(key)[mask].float())
    out = {name: torch.cat(parts) if parts else torch.zeros(0) for name, parts in rows.items()}
    out["label"], out["type_index"] = out["label"].bool(), out["type_index"].long()
    return out


def predict_clips(
    model: torch.nn.Module, dataset: ClipDataset, batch_size: int = 256, *, logged_actions: bool = False
) -> Scores:
    """Risk scores σ(r_t^i) of every perceived actor at every frame of every clip of ``dataset``.

    The model is put in eval mode for the pass (its previous mode is restored afterwards).

    Args:
        model: a RiskWorld model (``make_riskworld(cfg)``) whose K, N match the dataset's windows.
        dataset: the clips to score.
        batch_size: windows per forward.
        logged_actions: see :func:`model_inputs` (an action-conditioned model only).

    Returns:
        ``{type: {scenario: {frame: {actor_id: score}}}}`` with every scenario type present as a
        key, frames as clip frame numbers (int), actor ids as strings, scores in [0, 1].
    """
    out: Scores = {t: {} for t in keys.SCENARIO_TYPES}
    storage = dataset.storage
    for window, result in model_outputs(model, dataset, batch_size, logged_actions=logged_actions):
        clip = window.get(keys.WINDOW_CLIP)  # [B]
        frame = window.get(keys.WINDOW_FRAME)  # [B]
        anchor = window.get(keys.WINDOW_ANCHOR)  # [B]
        mask = result.get(keys.OBJECT_MASK)  # [B, N]
        _check_logits(result.get(keys.RISK_LOGIT), mask, clip, frame, dataset)
        score = torch.sigmoid(result.get(keys.RISK_LOGIT).float())  # [B, N]
        ids = result.get(keys.OBJECT_ID)  # [B, N]
        at_t = storage.get(anchor)  # the frame t items: who is perceived at t (as the windows perceive)
        present = perceived(at_t, dataset.perception)[0]  # [B, M]
        slot_ids = at_t.get(keys.CLIP_ACTOR_ID)  # [B, M]
        for b in range(clip.shape[0]):
            annotation = dataset.annotations[int(clip[b])]
            actors = {str(i): 0.0 for i in slot_ids[b][present[b]].tolist()}
            for i, s in zip(ids[b][mask[b]].tolist(), score[b][mask[b]].tolist(), strict=True):
                actors[str(i)] = float(s)
            scenario = out[annotation.scenario_type].setdefault(annotation.name, {})
            scenario[int(frame[b])] = actors
    return out


def _check_logits(
    logit: torch.Tensor, mask: torch.Tensor, clip: torch.Tensor, frame: torch.Tensor, dataset: ClipDataset
) -> None:
    """Raise :class:`NonFiniteScoreError` naming the clips and frames where a valid candidate's logit is
    NaN/inf."""
    bad = (~torch.isfinite(logit) & mask).any(-1)  # [B]
    if bool(bad.any()):
        where = [
            f"{dataset.annotations[int(c)].name} frame {int(f)}"
            for c, f in zip(clip[bad], frame[bad], strict=True)
        ]
        raise NonFiniteScoreError(
            f"the model gave non-finite risk logits at {where[:5]}"
            f"{f' and {len(where) - 5} more windows' if len(where) > 5 else ''}"
        )


def threshold_predictions(scores: Mapping, eta: float) -> dict:
    """RiskBench's boolean predictions from scores: an actor is flagged when its score is >= ``eta``.

    Works on any nesting of dicts whose leaves are scores (one type's ``{scenario: {frame: {id: s}}}``
    or the whole ``{type: ...}``); the structure is kept.

    Raises:
        NonFiniteScoreError: a score is NaN or infinite (named by its keys).
    """
    return _threshold(scores, eta, ())


def _threshold(scores: Mapping, eta: float, path: tuple) -> dict:
    out = {}
    for key, value in scores.items():
        if isinstance(value, Mapping):
            out[key] = _threshold(value, eta, (*path, key))
        elif not math.isfinite(value):
            raise NonFiniteScoreError(
                f"score {value} at {[*path, key]} is not finite: it cannot be thresholded"
            )
        else:
            out[key] = bool(value >= eta)
    return out


def choose_threshold(
    scores_by_type: Mapping, metadata_dir: str | os.PathLike, grid: Sequence[float] = DEFAULT_GRID
) -> tuple[float, float]:
    """The threshold η of ``grid`` with the best micro-F1 pooled over the scenario types.

    TP / FP / FN are counted as :func:`~torchrl_riskworld.evaluation.metrics.evaluate_type`
    counts them (over the listed pairs) and summed over the types; ties go to the smallest η.

    Args:
        scores_by_type: ``{type: {scenario: {frame: {actor_id: score}}}}`` (:func:`predict_clips`).
        metadata_dir: the RiskBench metadata of those scenarios (a dataset directory).
        grid: candidate thresholds.

    Returns:
        ``(eta, f1)``.
    """
    best = threshold_sweep(pairs(scores_by_type, metadata_dir), grid)["best"]
    return best["threshold"], best["all_f1"]
