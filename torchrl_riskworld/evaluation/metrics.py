"""RiskBench metrics, computed the way the benchmark computes them (DESIGN §6; docs/metrics.md).

TP/FP/FN/TN, precision, recall, F1, accuracy, PIC, FA and consistency of per-frame, per-actor predictions
``{scenario: {frame: {actor_id: bool}}}`` against a RiskBench metadata directory; also a command line,
``python -m torchrl_riskworld.evaluation.metrics --predictions DIR --metadata DIR``. Ground truth, predictions
files and the risk curve's scores live in their own modules and are re-exported here.

Examples:
    >>> precision_recall_f1(tp=3, fp=1, fn=1)  # doctest: +ELLIPSIS
    (0.74999..., 0.74999..., 0.74999...)
    >>> same_actor("70000", 4464), same_actor("4464", 70000), same_actor("4465", 4464)
    (True, True, False)
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.metrics_args import PROG as _PROG
from torchrl_riskworld.evaluation.metrics_args import MetricsArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

from torchrl_riskworld.data.atomic import write_text_atomic
from torchrl_riskworld.evaluation.coverage import check_coverage, clip_spans
from torchrl_riskworld.evaluation.ground_truth import (
    ID_MODULUS,
    NON_INTERACTIVE,
    ScenarioTruth,
    check_scenario_type,
    load_json,
    load_metadata,
    same_actor,
    split_scenario_key,
)
from torchrl_riskworld.evaluation.prediction_files import load_predictions, normalise_predictions
from torchrl_riskworld.evaluation.risk_curve import brier_score, persistence_forecast
from torchrl_riskworld.keys import SCENARIO_TYPES

__all__ = [
    "CONSISTENCY_SECONDS",
    "EPS",
    "FPS",
    "ID_MODULUS",
    "MetricsArgs",
    "PIC_LOG_EPS",
    "ScenarioTruth",
    "brier_score",
    "evaluate_directory",
    "evaluate_type",
    "load_json",
    "load_metadata",
    "load_predictions",
    "main",
    "persistence_forecast",
    "precision_recall_f1",
    "run_metrics",
    "same_actor",
    "split_scenario_key",
]

#: The guard RiskBench adds to every denominator of recall, precision, F1 and accuracy.
EPS = 1e-5
#: The guard inside PIC's logarithm.
PIC_LOG_EPS = 1e-8
#: RiskBench frame rate [frames / s].
FPS = 20
#: The horizons of the consistency metric [s].
CONSISTENCY_SECONDS = (1, 2, 3)


def precision_recall_f1(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    """Precision TP/(TP+FP+ε), recall TP/(TP+FN+ε) and F1 2PR/(P+R+ε), ε = 1e-5, as RiskBench.

    Examples:
        >>> precision_recall_f1(0, 0, 0)
        (0.0, 0.0, 0.0)
    """
    precision = tp / (tp + fp + EPS)
    recall = tp / (tp + fn + EPS)
    return precision, recall, 2 * precision * recall / (precision + recall + EPS)


# --- metrics ----------------------------------------------------------------------------------


def _scenario_pic(frames: Mapping[int, Mapping[str, bool]], truth: ScenarioTruth) -> float:
    """Σ_{t ≤ T} −exp(−(T − t)) log(F1_t + 1e-8) over the frames that list at least one actor."""
    total = 0.0
    horizon = truth.critical_frame
    for t, actors in frames.items():
        if not actors or t > horizon:
            continue
        tp = fp = fn = 0
        for actor, flagged in actors.items():
            if truth.positive(t, actor):
                tp += flagged
                fn += not flagged
            else:
                fp += flagged
        f1 = precision_recall_f1(tp, fp, fn)[2]
        total -= math.exp(-(horizon - t)) * math.log(f1 + PIC_LOG_EPS)
    return total


def _scenario_consistent(
    frames: Mapping[int, Mapping[str, bool]], truth: ScenarioTruth, seconds: int
) -> bool:
    """No ``False`` for the exact risk key in frames T − 20·s + 1 .. T (missing entries allowed)."""
    horizon = truth.critical_frame
    for t in range(horizon - FPS * seconds + 1, horizon + 1):
        if frames.get(t, {}).get(truth.risk_key, True) is False:
            return False
    return True


def evaluate_type(
    predictions: Mapping | str | os.PathLike,
    scenario_type: str,
    metadata: Mapping[str, ScenarioTruth] | str | os.PathLike,
) -> dict[str, Any]:
    """Every RiskBench metric of one scenario type.

    Args:
        predictions: ``{scenario: {frame: {actor_id: bool}}}`` (frame keys str or int), or the path
            of such a JSON file.
        scenario_type: one of :data:`torchrl_riskworld.keys.SCENARIO_TYPES`.
        metadata: the output of :func:`load_metadata` for this type, or a metadata directory.

    Returns:
        A dict with ``TP``, ``FP``, ``FN``, ``TN`` (ints), ``precision``, ``recall``, ``f1``,
        ``accuracy`` (fractions), ``PIC`` (None for non-interactive and for an empty prediction
        set), ``FA`` (non-interactive only) and ``consistency_1s``/``2s``/``3s`` (fractions; None
        for non-interactive).

        - accuracy = (TP + TN) / (TP + TN + FP + FN + 1e-5).
        - PIC = (1/#scenarios) Σ_s Σ_{t ≤ T_s} −exp(−(T_s − t)) log(F1_t + 1e-8) over the frames
          that list at least one actor; F1_t uses that frame's pairs and the 1e-5 guards.
        - FA = (#frames listing ≥ 1 actor with any actor flagged) / (#frames listing ≥ 1 actor),
          0 when there is no such frame.
        - consistency_k = (1 + #consistent scenarios) / (1 + #scenarios), a scenario being
          consistent when no frame T − 20k + 1 .. T flags its exact risk id ``False``.

    Raises:
        ValueError: a predicted scenario is absent from the metadata (the message names it), an
            unknown type, or malformed predictions.
        FileNotFoundError: a path given does not exist.

    Examples:
        >>> truth = {"s": ScenarioTruth("7", 7, None, 2)}  # collision: positive over the whole clip
        >>> out = evaluate_type({"s": {"1": {"7": True, "8": False}, "2": {"7": False}}}, "collision", truth)
        >>> out["TP"], out["FN"], out["FP"], out["TN"]
        (1, 1, 0, 1)
    """
    check_scenario_type(scenario_type)
    predictions, metadata = _read_inputs(predictions, scenario_type, metadata)
    non_interactive = scenario_type == NON_INTERACTIVE
    counts = _Counts()
    for scenario, frames in predictions.items():
        counts.add_scenario(frames, metadata[scenario], with_critical_frame=not non_interactive)
    return counts.summary(len(predictions), non_interactive)


def _read_inputs(
    predictions: Mapping | str | os.PathLike,
    scenario_type: str,
    metadata: Mapping[str, ScenarioTruth] | str | os.PathLike,
) -> tuple[dict[str, dict[int, dict[str, bool]]], Mapping[str, ScenarioTruth]]:
    # Predictions normalised, metadata loaded, and every predicted scenario known to the metadata.
    if isinstance(predictions, str | os.PathLike):
        predictions = load_predictions(predictions)
    else:
        predictions = normalise_predictions(predictions, "predictions")
    if isinstance(metadata, str | os.PathLike):
        metadata = load_metadata(metadata, scenario_type)
    missing = [s for s in predictions if s not in metadata]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise ValueError(
            f"scenario {missing[0]!r}{more} of the {scenario_type} predictions is not in the {scenario_type} "
            "metadata (GT_risk, GT_critical_point or behavior)"
        )
    return predictions, metadata


@dataclass
class _Counts:
    """What :func:`evaluate_type` accumulates over the scenarios of one type."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0
    listed_frames: int = 0
    alarm_frames: int = 0
    pic_sum: float = 0.0
    # RiskBench's consistency counters start at 1/1.
    consistent: dict[int, int] = field(default_factory=lambda: dict.fromkeys(CONSISTENCY_SECONDS, 1))

    def add_scenario(
        self, frames: Mapping[int, Mapping[str, bool]], truth: ScenarioTruth, with_critical_frame: bool
    ) -> None:
        for t, actors in frames.items():
            for actor, flagged in actors.items():
                if truth.positive(t, actor):
                    self.tp += flagged
                    self.fn += not flagged
                else:
                    self.fp += flagged
                    self.tn += not flagged
            if actors:
                self.listed_frames += 1
                self.alarm_frames += any(actors.values())
        if with_critical_frame:
            self.pic_sum += _scenario_pic(frames, truth)
            for seconds in CONSISTENCY_SECONDS:
                self.consistent[seconds] += _scenario_consistent(frames, truth, seconds)

    def summary(self, n: int, non_interactive: bool) -> dict[str, Any]:
        # n: the number of scenarios added.
        tp, fp, fn, tn = self.tp, self.fp, self.fn, self.tn
        precision, recall, f1 = precision_recall_f1(tp, fp, fn)
        out: dict[str, Any] = {
            "TP": tp,
            "FP": fp,
            "FN": fn,
            "TN": tn,
            "precision": precision,
            "recall": recall,
            "f1": f1,
            "accuracy": (tp + tn) / (tp + tn + fp + fn + EPS),
            "PIC": None if non_interactive or n == 0 else self.pic_sum / n,
        }
        if non_interactive:
            out["FA"] = self.alarm_frames / self.listed_frames if self.listed_frames else 0.0
        for seconds in CONSISTENCY_SECONDS:
            out[f"consistency_{seconds}s"] = None if non_interactive else self.consistent[seconds] / (n + 1)
        return out


def evaluate_directory(predictions_dir: str | os.PathLike, metadata_dir: str | os.PathLike) -> dict[str, Any]:
    """Evaluate every ``{type}.json`` present in a predictions directory.

    Args:
        predictions_dir: holds any of ``interactive.json``, ``collision.json``, ``obstacle.json``,
            ``non-interactive.json``.
        metadata_dir: a RiskBench metadata directory (see :func:`load_metadata`).

    Returns:
        ``{type: evaluate_type(...), ..., "all": {"f1", "TP", "FP", "FN", "TN"}}``, "all" pooling
        the confusion counts of the types present.

    Raises:
        FileNotFoundError: the directory is missing or holds none of the four files, or a needed
            metadata file is missing.
        ValueError: as :func:`evaluate_type` and :func:`load_predictions`.
    """
    root = Path(predictions_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"no such predictions directory: {root}")
    present = [t for t in SCENARIO_TYPES if (root / f"{t}.json").is_file()]
    if not present:
        names = ", ".join(f"{t}.json" for t in SCENARIO_TYPES)
        raise FileNotFoundError(f"no prediction file ({names}) in {root}")
    results: dict[str, Any] = {}
    for scenario_type in present:
        predictions = load_predictions(root / f"{scenario_type}.json")
        results[scenario_type] = evaluate_type(
            predictions, scenario_type, load_metadata(metadata_dir, scenario_type)
        )
    pooled = {name: sum(results[t][name] for t in present) for name in ("TP", "FP", "FN", "TN")}
    results["all"] = {"f1": precision_recall_f1(pooled["TP"], pooled["FP"], pooled["FN"])[2], **pooled}
    return results


# --- command line ---------------------------------------------------------------------------------


def run_metrics(args: MetricsArgs) -> dict:
    """:func:`evaluate_directory` as ``args`` say, with the coverage report under ``--data``; prints the JSON.

    Raises:
        ValueError: neither ``metadata`` nor ``data``, or ``split`` without ``data``.
    """
    if args.metadata is None and args.data is None:
        raise ValueError("give --metadata DIR (RiskBench metadata) or --data DIR (a generated dataset)")
    if args.split is not None and args.data is None:
        raise ValueError("--split needs --data")
    results = evaluate_directory(args.predictions, args.metadata or args.data)
    if args.data is not None:
        predictions = {
            t: load_predictions(Path(args.predictions) / f"{t}.json") for t in results if t != "all"
        }
        report = check_coverage(predictions, clip_spans(args.data), args.split)
        for line in report.lines():
            print(f"{_PROG}: warning: {line}", file=sys.stderr)
        results["coverage"] = report.summary()
    text = json.dumps(results, indent=2) + "\n"
    if args.out is not None:
        write_text_atomic(args.out, text)
    sys.stdout.write(text)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_metrics(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
