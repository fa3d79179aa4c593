"""Calibration of the object risk score σ(r_t^i): reliability diagram, ECE, temperature scaling.

    python -m torchrl_riskworld.experiments.calibration --checkpoint runs/tiny/best.pt --data DIR --out DIR

ECE and Brier of σ(r_t^i / T) over every valid candidate, before and after a temperature T fitted on
validation; with ``--num-samples S`` also the rollout-spread analysis. Writes ``OUT/calibration.json``
and ``OUT/reliability.png``; definitions: ``docs/analysis_views.md``.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Mapping
from pathlib import Path

from torchrl_riskworld.cli import refuse_existing, run_main
from torchrl_riskworld.experiments.calibration_args import NUM_BINS, CalibrationArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import (
    checkpoint_temperature as checkpoint_temperature,  # re-exported: reads back what store_temperature writes
)
from torchrl_riskworld.checkpoint import (
    model_from_checkpoint,
    resolve_features,
    update_extra,
)
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.evaluation.metrics import brier_score
from torchrl_riskworld.evaluation.predict import candidate_scores  # moved; importable here too (deprecated)
from torchrl_riskworld.experiments.figures import new_figure, save_figure
from torchrl_riskworld.experiments.report import calibration_table, uncertainty_table
from torchrl_riskworld.experiments.uncertainty import sampled_candidate_scores, uncertainty_analysis

# --- the numbers ---------------------------------------------------------------------------------


def reliability_bins(prob: Tensor, label: Tensor, num_bins: int = NUM_BINS) -> dict:
    """The reliability diagram's bins: count, mean score (confidence) and positive fraction (frequency).

    Bin b is [b / num_bins, (b + 1) / num_bins), the last one closed at 1.

    Shapes:
        prob: [P] in [0, 1]; label: [P] bool or {0, 1}.

    Returns:
        ``{"edges": [num_bins + 1], "count": [num_bins], "confidence": [num_bins], "frequency": [num_bins]}``
        (confidence and frequency null in an empty bin).

    Examples:
        >>> out = reliability_bins(torch.tensor([0.1, 0.15, 0.9]), torch.tensor([0, 1, 1]), num_bins=2)
        >>> out["count"], [round(c, 3) for c in out["confidence"]], out["frequency"]
        ([2, 1], [0.125, 0.9], [0.5, 1.0])
    """
    _check(prob, label)
    prob, label = prob.double(), label.double()
    index = (prob * num_bins).long().clamp(0, num_bins - 1)  # [P]
    count = torch.bincount(index, minlength=num_bins)
    total = torch.zeros(num_bins, dtype=torch.float64).index_add_(0, index, prob)
    positives = torch.zeros(num_bins, dtype=torch.float64).index_add_(0, index, label)
    return {
        "edges": [b / num_bins for b in range(num_bins + 1)],
        "count": count.tolist(),
        "confidence": [float(t / c) if c else None for t, c in zip(total, count, strict=True)],
        "frequency": [float(p / c) if c else None for p, c in zip(positives, count, strict=True)],
    }


def expected_calibration_error(prob: Tensor, label: Tensor, num_bins: int = NUM_BINS) -> float:
    """ECE = Σ_b (n_b / n) |frequency_b − confidence_b| over the bins of :func:`reliability_bins`.

    Shapes:
        prob: [P] in [0, 1]; label: [P]. Returns a float (NaN when P = 0).

    Examples:
        >>> expected_calibration_error(torch.full((4,), 0.75), torch.tensor([1, 0, 1, 0]))  # |0.5 - 0.75|
        0.25
    """
    bins = reliability_bins(prob, label, num_bins)
    n = sum(bins["count"])
    if n == 0:
        return math.nan
    gaps = [
        c * abs(f - p)
        for c, f, p in zip(bins["count"], bins["frequency"], bins["confidence"], strict=True)
        if c
    ]
    return round(sum(gaps) / n, 12)


def fit_temperature(logit: Tensor, label: Tensor, *, max_iter: int = 100) -> float:
    """The temperature T > 0 minimising the mean BCE of σ(logit / T) against ``label`` (L-BFGS on log T).

    Shapes:
        logit: [P]; label: [P]. Returns T (1.0 when P = 0).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> z = 2 * torch.randn(20000, generator=g)
        >>> label = torch.bernoulli(torch.sigmoid(z), generator=g)
        >>> round(fit_temperature(3 * z, label), 1)  # logits three times too confident
        3.0
    """
    _check(logit, label)
    if logit.numel() == 0:
        return 1.0
    logit, label = logit.detach().double(), label.double()
    log_t = torch.zeros((), dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.LBFGS([log_t], lr=0.5, max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logit / log_t.exp(), label)
        loss.backward()
        return loss

    optimizer.step(closure)
    return float(log_t.detach().exp())


def _check(prob: Tensor, label: Tensor) -> None:
    if prob.dim() != 1 or label.shape != prob.shape:
        raise ValueError(
            f"scores and labels must be [P] alike, got {tuple(prob.shape)} and {tuple(label.shape)}"
        )
    if not bool(torch.isfinite(prob).all()):
        raise ValueError("scores must be finite")


def calibration_summary(prob: Tensor, label: Tensor, num_bins: int = NUM_BINS) -> dict:
    """ECE, Brier score and reliability bins of one group of predictions.

    Shapes:
        prob: [P]; label: [P]. Returns ``{"ece", "brier", "bins"}`` (ECE and Brier null when P = 0).
    """
    ece = expected_calibration_error(prob, label, num_bins)
    # one "horizon step" holding every prediction: the plain mean squared error
    brier = (
        float(brier_score(prob.double().unsqueeze(-1), label.double().unsqueeze(-1))[0])
        if prob.numel()
        else math.nan
    )
    return {
        "ece": None if math.isnan(ece) else ece,
        "brier": None if math.isnan(brier) else brier,
        "bins": reliability_bins(prob, label, num_bins),
    }


def calibration_analysis(
    logit: Tensor,
    label: Tensor,
    type_index: Tensor,
    *,
    temperature: float | None = None,
    num_bins: int = NUM_BINS,
) -> dict:
    """:func:`calibration_summary` of σ(logit) pooled and per scenario type, before and after a temperature.

    Shapes:
        logit, label, type_index: [P] (type_index into ``keys.SCENARIO_TYPES``).

    Returns:
        ``{"num_bins", "temperature", "groups": {"all" | type: {"candidates", "positives", "before": summary,
        "after": summary (only with a temperature)}}}`` for "all" and each type present.
    """
    _check(logit, label)
    groups = {"all": torch.ones_like(label, dtype=torch.bool)}
    for index, scenario_type in enumerate(keys.SCENARIO_TYPES):
        if bool((type_index == index).any()):
            groups[scenario_type] = type_index == index
    out: dict = {"num_bins": num_bins, "temperature": temperature, "groups": {}}
    for name, rows in groups.items():
        entry = {
            "candidates": int(rows.sum()),
            "positives": int(label[rows].sum()),
            "before": calibration_summary(torch.sigmoid(logit[rows]), label[rows], num_bins),
        }
        if temperature is not None:
            entry["after"] = calibration_summary(
                torch.sigmoid(logit[rows] / temperature), label[rows], num_bins
            )
        out["groups"][name] = entry
    return out


# --- the temperature in the checkpoint ------------------------------------------------------------


def store_temperature(checkpoint: str | os.PathLike, temperature: float, fit: Mapping | None = None) -> Path:
    """Write ``temperature`` (and how it was fitted) into a checkpoint's ``extra``, atomically."""
    if not (temperature > 0 and math.isfinite(temperature)):
        raise ValueError(f"temperature must be finite and > 0, got {temperature}")
    return update_extra(checkpoint, {"temperature": float(temperature), "temperature_fit": dict(fit or {})})


# --- the figure ----------------------------------------------------------------------------------


def reliability_figure(analysis: Mapping, path: str | os.PathLike) -> Path:
    """Reliability diagrams (frequency against confidence, the diagonal = calibrated), one panel per group,
    before (and after) temperature scaling; the bar widths are the bins, the ECE is in the legend."""

    groups = analysis["groups"]
    figure, axes = new_figure(len(groups), width=3.4, height=3.4)
    edges = analysis["groups"]["all"]["before"]["bins"]["edges"]
    width = edges[1] - edges[0]
    for ax, (name, entry) in zip(axes, groups.items(), strict=True):
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--")
        for stage, colour, offset in (("before", "tab:blue", 0.0), ("after", "tab:orange", 0.5)):
            if stage not in entry:
                continue
            bins = entry[stage]["bins"]
            lefts = [e + offset * width for e, c in zip(edges[:-1], bins["count"], strict=True) if c]
            heights = [f for f in bins["frequency"] if f is not None]
            label = "T = 1" if stage == "before" else f"T = {analysis['temperature']:.2f}"
            ece = entry[stage]["ece"]
            ax.bar(
                lefts,
                heights,
                width=width / 2,
                align="edge",
                color=colour,
                alpha=0.8,
                label=f"{label}, ECE {ece:.3f}" if ece is not None else label,
            )
        ax.set_title(f"{name} ({entry['candidates']} cand., {entry['positives']} pos.)", fontsize=9)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("score σ(r / T)")
        ax.set_ylabel("fraction positive")
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)
    return save_figure(figure, path)


# --- everything, for one checkpoint ----------------------------------------------------------------


def calibrate(
    checkpoint: str | os.PathLike,
    data: str | os.PathLike,
    *,
    split: str = "test",
    val_split: str | None = "val",
    write_temperature: bool = False,
    num_samples: int = 0,
    seed: int = 0,
    out: str | os.PathLike | None = None,
    batch_size: int = 256,
    features: str | None = "auto",
    num_bins: int = NUM_BINS,
    figures: bool = True,
    progress: bool = False,
) -> dict:
    """Calibration (and optionally rollout uncertainty) of a checkpoint on ``split``.

    Args:
        checkpoint: a checkpoint of the training recipe (:mod:`torchrl_riskworld.experiments.train`).
        data: the dataset directory.
        split: the split reported.
        val_split: the split the temperature is fitted on (None: no temperature).
        write_temperature: store the fitted temperature in ``checkpoint`` (:func:`store_temperature`).
        num_samples: S sampled rollouts for the uncertainty analysis (0: none).
        seed: seed of torch's generator before the sampled rollouts (the spread is reproducible).
        out: where ``calibration.json`` and ``reliability.png`` go (None: nothing is written).
        batch_size: windows per forward.
        features: feature-cache tag; ``"auto"``: the checkpoint's.
        num_bins: reliability bins.
        figures: draw ``reliability.png`` when ``out`` is given (needs matplotlib).
        progress: tqdm bars while loading clips.

    Returns:
        The content of ``calibration.json``: ``checkpoint``, ``split``, ``val_split``, ``threshold`` (η),
        ``temperature_fit`` (``{"temperature", "val_nll_before", "val_nll_after", "candidates"}`` or null),
        ``calibration`` (:func:`calibration_analysis`) and, with ``num_samples``, ``uncertainty``
        (:func:`~torchrl_riskworld.experiments.uncertainty.uncertainty_analysis`).
    """
    model, cfg, eta = model_from_checkpoint(checkpoint)
    features = resolve_features(checkpoint, cfg, features)
    if val_split is not None and val_split == split:
        raise ValueError(f"the temperature must be fitted on another split than the reported one ({split})")
    fit = None
    if val_split is not None:
        validation = ClipDataset.from_config(data, cfg, split=val_split, features=features, progress=progress)
        fit = _fit_on(candidate_scores(model, validation, batch_size), val_split)
        del validation
        if write_temperature:
            store_temperature(checkpoint, fit["temperature"], fit)
    dataset = ClipDataset.from_config(data, cfg, split=split, features=features, progress=progress)
    test = candidate_scores(model, dataset, batch_size)
    results = {
        "checkpoint": str(checkpoint),
        "data": str(data),
        "split": split,
        "val_split": val_split,
        "threshold": eta,
        "temperature_fit": fit,
        "calibration": calibration_analysis(
            test["logit"],
            test["label"],
            test["type_index"],
            temperature=None if fit is None else fit["temperature"],
            num_bins=num_bins,
        ),
        "figures": {},
    }
    if num_samples:
        torch.manual_seed(seed)
        sampled = sampled_candidate_scores(model, dataset, num_samples=num_samples, batch_size=batch_size)
        results["uncertainty"] = uncertainty_analysis(sampled, eta, num_samples=num_samples)
    del dataset
    if out is not None:
        out = Path(out)
        if figures:
            results["figures"]["reliability"] = reliability_figure(
                results["calibration"], out / "reliability.png"
            ).name
        write_json_atomic(out / "calibration.json", results)
    return results


def _fit_on(val: Mapping[str, Tensor], split: str) -> dict:
    # The temperature fitted on a split's candidate scores, with the NLL before and after.
    temperature = fit_temperature(val["logit"], val["label"])
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    return {
        "temperature": temperature,
        "split": split,
        "candidates": int(val["logit"].numel()),
        "val_nll_before": float(bce(val["logit"], val["label"].float())),
        "val_nll_after": float(bce(val["logit"] / temperature, val["label"].float())),
    }


def summary(results: Mapping) -> str:
    """Markdown tables of :func:`calibrate`'s numbers (those of the results page): ECE and Brier per
    group before / after T, and the rollout uncertainty when it was measured."""

    lines = [calibration_table(results["calibration"])]
    if "uncertainty" in results:
        uncertainty = results["uncertainty"]
        lines += [
            "",
            f"Rollout uncertainty ({uncertainty['num_samples']} samples, decisions at "
            f"η = {uncertainty['threshold']:.2f})",
            "",
            uncertainty_table(uncertainty),
        ]
    return "\n".join(lines)


@one_writer()
def run_calibration(args: CalibrationArgs) -> dict:
    """:func:`calibrate` as ``args`` say, its summary printed; returns its results.

    Raises:
        FileNotFoundError: no such checkpoint. ValueError: a count too small, or ``write_temperature``
            without a ``val_split``. FileExistsError: ``out`` holds results and not ``force``.
    """
    args.check_checkpoint()
    for name in ("num_samples", "bins", "batch_size"):
        if getattr(args, name) < (0 if name == "num_samples" else 1):
            raise ValueError(f"--{name.replace('_', '-')} is too small: {getattr(args, name)}")
    val_split = None if args.val_split == "none" else args.val_split
    if args.write_temperature and val_split is None:
        raise ValueError("--write-temperature needs a --val-split to fit it on")
    refuse_existing(args.out, force=args.force)
    results = calibrate(
        args.checkpoint,
        args.data,
        split=args.split,
        val_split=val_split,
        write_temperature=args.write_temperature,
        num_samples=args.num_samples,
        seed=args.seed,
        out=args.out,
        batch_size=args.batch_size,
        features=args.feature_tag(),
        num_bins=args.bins,
        figures=args.figures,
        progress=args.progress,
    )
    print(summary(results))
    if results["temperature_fit"] is not None:
        fit = results["temperature_fit"]
        stored = "; stored in the checkpoint" if args.write_temperature else ""
        nll = f"NLL {fit['val_nll_before']:.4f} -> {fit['val_nll_after']:.4f}"
        print(f"\ntemperature T = {fit['temperature']:.3f} (fitted on {fit['split']}: {nll}){stored}")
    if args.out is not None:
        print(f"calibration: {Path(args.out) / 'calibration.json'}")
    return results


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_calibration(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
