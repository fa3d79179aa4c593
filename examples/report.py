"""Assemble the results page from the JSON outputs: forecasting, Table 2, Table 3, the analysis and figures.

    python -m torchrl_riskworld.evaluation --checkpoint runs/tiny/best.pt --data DIR --out runs/eval
    python -m torchrl_riskworld.evaluation.forecast --checkpoint runs/tiny/best.pt --data DIR --out
    runs/forecast
    python -m torchrl_riskworld.experiments.analysis --checkpoint runs/tiny/best.pt --data DIR --out
    runs/analysis
    python examples/ablations.py --data DIR --out runs/ablations
    python -m torchrl_riskworld.experiments.calibration --checkpoint runs/tiny/best.pt --data DIR
    --num-samples 8 --out runs/calibration
    python -m torchrl_riskworld.experiments.decision_space --checkpoint runs/tiny/best.pt --data DIR --out
    runs/decision
    python -m torchrl_riskworld.experiments.planning --checkpoint runs/tiny/best.pt --out runs/planning
    python examples/report.py --eval runs/eval --forecast runs/forecast --analysis runs/analysis \
        --ablations runs/ablations \
        --calibration runs/calibration --decision-space runs/decision --planning runs/planning --out
        results/README.md

Reads ``EVAL/metrics.json`` (required; ``{"splits": {split: {method: metrics}}}`` or one split's
``{method: metrics}``), ``FORECAST/forecast.json`` (shown first), ``ANALYSIS/analysis.json`` with its
``figures/*.png``,
``ABLATIONS/ablations.json``, ``CALIBRATION/calibration.json`` (with ``reliability.png``),
``DECISION/decision_space.json`` (with its figure) and ``PLANNING/planning.json`` (each optional:
a missing one is named in the page). The figures are
copied next to the page (``OUT_DIR/figures/``) so that its links work wherever it lies. Every
number and table is rendered by :mod:`torchrl_riskworld.experiments.report` from those files; none is
typed here.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass, run_main
from torchrl_riskworld.data import one_writer, write_text_atomic
from torchrl_riskworld.evaluation import metrics_by_split, riskbench_tables
from torchrl_riskworld.experiments import (
    ablation_table,
    brier_phase_table,
    brier_table,
    calibration_table,
    distance_table,
    forecast_section,
    planning_table,
    reliability_table,
    separation_table,
    targets_table,
    threshold_table,
    uncertainty_table,
)


@dataclass(kw_only=True)
class Args:
    """The page's sources and where it goes; every field is a command-line flag (``--field-name``)."""

    eval: Path = option(help="evaluation output directory (metrics.json)")
    forecast: Path | None = option(None, "forecasting output directory (forecast.json)")
    analysis: Path | None = option(None, "analysis output directory (analysis.json, figures/)")
    ablations: Path | None = option(None, "ablations output directory (ablations.json)")
    calibration: Path | None = option(
        None, "calibration output directory (calibration.json, reliability.png)"
    )
    decision_space: Path | None = option(None, "decision-space output directory (decision_space.json)")
    planning: Path | None = option(None, "planning output directory (planning.json)")
    out: Path = option(Path("results/README.md"), "page to write (default: results/README.md)")


def parse_args(argv: list[str] | None = None) -> Args:
    """:class:`Args` from the command line."""
    return parse_dataclass(Args, argv, prog="report.py", description=__doc__)


def _read(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from error


def _optional(directory: Path | None, name: str) -> tuple[dict | None, str]:
    if directory is None:
        return None, "not given"
    path = directory / name
    if not path.is_file():
        return None, f"`{path}` does not exist"
    return _read(path), f"`{path}`"


def _figure(analysis_dir: Path, analysis: dict, name: str, page_dir: Path, caption: str) -> str:
    # Copy the analysis figure next to the page and link it relatively.
    return _copied_figure(analysis_dir, analysis.get("figures", {}).get(name), page_dir, caption, name)


def _copied_figure(source_dir: Path, relative: str | None, page_dir: Path, caption: str, name: str) -> str:
    if relative is None or not (source_dir / relative).is_file():
        return f"*(figure `{name}` not drawn: run its command without `--no-figures`)*"
    target = page_dir / "figures" / Path(relative).name
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(source_dir / relative, target)
    return f"![{caption}](figures/{target.name})"


def render(args: Args) -> str:
    """The page's markdown (copies the figures as a side effect)."""
    metrics_path = args.eval / "metrics.json"
    metrics = _read(metrics_path)
    forecast, forecast_source = _optional(args.forecast, "forecast.json")
    analysis, analysis_source = _optional(args.analysis, "analysis.json")
    ablations, ablations_source = _optional(args.ablations, "ablations.json")
    calibration, calibration_source = _optional(args.calibration, "calibration.json")
    decision, decision_source = _optional(args.decision_space, "decision_space.json")
    planning, planning_source = _optional(args.planning, "planning.json")
    page_dir = args.out.parent
    lines = [
        "# Results",
        "",
        "Generated by `examples/report.py`; do not edit by hand. Sources: "
        f"`{metrics_path}`, forecasting {forecast_source}, analysis {analysis_source}, ablations "
        f"{ablations_source}, calibration "
        f"{calibration_source}, decision space {decision_source}, planning {planning_source}.",
        "",
    ]
    if analysis is not None:
        lines += [
            f"Checkpoint `{analysis['checkpoint']}`, data `{analysis['data']}`, reported split "
            f"`{analysis['split']}`, η = {analysis['threshold']:.2f} (chosen on `{analysis['val_split']}`), "
            f"horizon H = {analysis['horizon']} steps of {analysis['frame_dt']:g} s.",
            "",
        ]
    if forecast is not None:  # a world model is judged first by whether its imagined future is the future
        lines += ["## Forecasting", "", forecast_section(forecast), ""]
    by_split = metrics_by_split(metrics)
    headline = by_split.get("test", next(iter(by_split.values())))
    lines += ["## Targets", "", targets_table(headline, analysis), ""]
    lines += [
        "## Table 2: RiskBench localisation",
        "",
        "P, R in %, PIC as computed, FA on non-interactive in %, All = micro-F1 pooled over the four types; "
        "one table per test split. The future-aware reference reads the logged future: it is no baseline, "
        "it shows how far the labels are learnable.",
        "",
        riskbench_tables(by_split),
        "",
    ]
    if analysis is not None:
        lines += _analysis_sections(args, analysis, page_dir)
    if ablations is not None:
        lines += _ablation_section(ablations)
    if planning is not None:
        lines += _planning_section(planning)
    if calibration is not None:
        lines += _calibration_sections(args, calibration, page_dir)
    if decision is not None:
        lines += _decision_section(args, decision, page_dir)
    return "\n".join(lines)


def _analysis_sections(args: Args, analysis: dict, page_dir: Path) -> list[str]:
    # The horizon-wise Brier score, temporal separation, distance bins and the threshold sweep.
    brier, at = analysis["brier"], analysis["brier"]["at"]
    lines = [
        "## Future risk: horizon-wise Brier score",
        "",
        f"Temporal risk curve σ(R̂_(t+k)) of the risk-source object against its target, over "
        f"{brier['all']['windows']} windows of the `{analysis['split']}` split (lower is better). "
        "Persistence holds the model's own nearest-step estimate σ(R̂_(t+1)) (causal, the headline "
        "baseline; equal to the rollout at the first step by construction); σ(r_t) holds the object "
        "score; the oracle holds the target's value at t, R*_t, which reads the annotation.",
        "",
        brier_table(brier, "all"),
        "",
        f"Windows near the event ({brier['near_event']['windows']}: some step t + k in [a − H, b], where the "
        "target can be positive):",
        "",
        brier_table(brier, "near_event"),
        "",
        f"By where the event interval [a, b] lies relative to the horizon, at {at['seconds']:g} s:",
        "",
        brier_phase_table(brier),
        "",
        "Calibration of the rollout's curve over every logged step (mean target per probability bin):",
        "",
        reliability_table(brier["reliability"]),
        "",
        "The curve is trained with a class-balanced BCE (DESIGN §2.8), so σ(R̂) is not a calibrated "
        f"probability. The same comparison after a histogram-binning recalibration fitted on "
        f"`{analysis['calibration']['fitted_on']}` and applied to the rollout, with persistence then "
        "holding the recalibrated first step:",
        "",
        brier_phase_table(analysis["brier_recalibrated"]),
        "",
        _figure(args.analysis, analysis, "brier", page_dir, "Brier score per horizon"),
        "",
    ]
    if at["seconds"] < at["requested_seconds"]:
        lines += [
            f"The model's horizon is {at['seconds']:g} s, so the {at['requested_seconds']:g} s comparison "
            f"is read at {at['seconds']:g} s.",
            "",
        ]
    lines += [
        "## Temporal separation",
        "",
        "Mean score of the annotated risk source and of the strongest non-risk actor before the critical "
        "frame, 95 % confidence interval over scenarios (normal approximation).",
        "",
        separation_table(analysis["separation"]),
        "",
        _figure(args.analysis, analysis, "separation", page_dir, "Temporal separation"),
        "",
    ]
    lines += [
        "## Recall and false-positive rate by distance",
        "",
        f"(frame, actor) pairs of the `{analysis['split']}` split by ego–actor centre distance; RiskWorld "
        f"at η = {analysis['threshold']:.2f}, the Range rules as in Table 2.",
        "",
        distance_table(analysis["distance"]),
        "",
        _figure(args.analysis, analysis, "distance", page_dir, "Recall and FPR by distance"),
        "",
    ]
    lines += [
        "## Operating threshold",
        "",
        f"F1 and FA against η; η comes from `{analysis['val_split']}`, the other split is reported only.",
        "",
        threshold_table(analysis["threshold_sweep"]),
        "",
        _figure(args.analysis, analysis, "threshold", page_dir, "F1 and FA against the threshold"),
        "",
    ]
    return lines


def _ablation_section(ablations: dict) -> list[str]:
    # Table 3.
    shared = ", ".join(f"{k}={v}" for k, v in sorted(ablations["settings"].items()))
    lines = [
        "## Table 3: ablations",
        "",
        f"Every variant trained and evaluated with the same settings ({shared}); F1 and FA in %.",
        "",
        ablation_table(ablations["variants"], ablations.get("skipped")),
        "",
    ]
    return lines


def _planning_section(planning: dict) -> list[str]:
    # Table 4.
    settings = planning.get("settings", {})
    lines = [
        "## Table 4: planning-aware closed loop",
        "",
        "The ego's planner perceives only the objects a method selects (`docs/planning.md`); IR = "
        "−(D̄ − D_full)/D_full of the mean minimum ego–risk-actor gap (collided runs count 0), CR = "
        f"collision rate. Settings: {', '.join(f'{k}={v}' for k, v in sorted(settings.items()))}.",
        "",
        planning_table(planning["summary"]),
        "",
    ]
    return lines


def _calibration_sections(args: Args, calibration: dict, page_dir: Path) -> list[str]:
    # ECE / Brier before and after temperature scaling, and the rollout-spread analysis when there is one.
    fit = calibration.get("temperature_fit") or {}
    lines = [
        "## Calibration of the object risk score",
        "",
        f"Expected calibration error ({calibration['calibration']['num_bins']} bins) and Brier score on "
        f"`{calibration['split']}`, before and after a temperature fitted on `{fit.get('split', '-')}`.",
        "",
        calibration_table(calibration["calibration"]),
        "",
        _copied_figure(
            args.calibration,
            calibration.get("figures", {}).get("reliability"),
            page_dir,
            "Reliability diagram",
            "reliability",
        ),
        "",
    ]
    if calibration.get("uncertainty") is not None:
        uncertainty = calibration["uncertainty"]
        lines += [
            "## Rollout uncertainty",
            "",
            f"Spread (std over {uncertainty['num_samples']} sampled rollouts) of the risk score as a "
            f"detector of wrong decisions at η = {uncertainty['threshold']:.2f} (AUROC 0.5 = chance).",
            "",
            uncertainty_table(uncertainty),
            "",
        ]
    return lines


def _decision_section(args: Args, decision: dict, page_dir: Path) -> list[str]:
    # The t-SNE figure and its silhouettes.
    lines = [
        "## Decision space",
        "",
        f"t-SNE of {decision['points']} pooled future states ({decision['sources']} risk sources, "
        f"{decision['non_risk']} hard non-risk objects) on `{decision['split']}`: silhouette "
        f"{decision['silhouette_tsne']:.3f} on the embedding, {decision['silhouette_state']:.3f} on the "
        "states themselves.",
        "",
        _copied_figure(
            args.decision_space, decision.get("figure"), page_dir, "Decision space", "decision_space"
        ),
        "",
    ]
    return lines


@one_writer(lambda args: Path(args.out).parent)  # the page and its figures
def write_report(args: Args) -> Path:
    """Render the page (:func:`render`) and write it to ``args.out``; returns ``args.out``."""
    text = render(args)
    write_text_atomic(args.out, text)
    print(f"wrote {args.out}")
    return args.out


def main(argv: list[str] | None = None) -> Path:
    """Command-line entry point: ``write_report(parse_args(argv))``."""
    return write_report(parse_args(argv))


if __name__ == "__main__":
    run_main(main)
