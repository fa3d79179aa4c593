"""Markdown tables of the paper's experiments: Table 3 (ablations), the analysis, calibration, targets and the
forecasting section.

Every number printed comes from the JSON outputs given; Table 2 itself is
:func:`torchrl_riskworld.evaluation.tables.riskbench_table`. Which table reads which file:
``docs/analysis.md``.

Examples:
    >>> print(format_percent(0.125), table_row(["Variant", "I"]))
    12.5 | Variant | I |
"""

from __future__ import annotations

from collections.abc import Mapping

from torchrl_riskworld.config import ABLATIONS
from torchrl_riskworld.evaluation.tables import (
    TYPES_WITH_RISK,
    forecast_tables,
    format_fixed,
    format_percent,
    format_plain,
    table_row,
    table_rule,
)

#: Row names of Table 3, by ablation name (``torchrl_riskworld.ABLATIONS``), in the paper's order.
ABLATION_LABELS = {
    "no_world_features": "w/o world features",
    "no_object_visual_token": "w/o object visual token",
    "no_relation_attention": "w/o relation attention",
    "deterministic_gru": "Deterministic GRU",
    "no_future_rollout": "w/o future rollout",
    "no_future_supervision": "w/o future supervision",
    "full": "RiskWorld",
}
#: The present-frame methods the RiskWorld target is measured against (Table 2 names; not the
#: future-aware reference, which reads the logged future).
RULE_BASELINES = ("Range (5m)", "Range (10m)", "Kalman", "TTC rule", "Present-frame probe")


def ablation_table(results: Mapping[str, Mapping], skipped: Mapping[str, str] | None = None) -> str:
    """A markdown table shaped like the paper's Table 3: F1 on interactive (I), collision (C), obstacle (O),
    FA on non-interactive (N) and the pooled All-F1, in percent; the full model last.

    Args:
        results: ``{ablation name: metrics}`` (a key of ``ABLATIONS`` → ``{type: {...}, "all": {"f1"}}``).
        skipped: ``{ablation name: reason}`` for variants not trained; their row says so.

    Examples:
        >>> metrics = {t: {"f1": 0.5} for t in ("interactive", "collision", "obstacle")}
        >>> metrics |= {"non-interactive": {"FA": 0.02}, "all": {"f1": 0.55}}
        >>> print(ablation_table({"full": metrics, "deterministic_gru": metrics}))
        | Variant | I | C | O | N (FA) | All |
        |---|---|---|---|---|---|
        | Deterministic GRU | 50.0 | 50.0 | 50.0 | 2.0 | 55.0 |
        | RiskWorld | 50.0 | 50.0 | 50.0 | 2.0 | 55.0 |
    """
    skipped = dict(skipped or {})
    unknown = (set(results) | set(skipped)) - set(ABLATIONS)
    if unknown:
        raise ValueError(f"unknown ablation names {sorted(unknown)}; expected keys of ABLATIONS")
    order = [name for name in ABLATIONS if name != "full"] + ["full"]
    lines = [table_row(["Variant", "I", "C", "O", "N (FA)", "All"]), table_rule(6)]
    for name in order:
        label = ABLATION_LABELS.get(name, name)
        if name in results:
            m = results[name]
            cells = [format_percent(m.get(t, {}).get("f1")) for t in TYPES_WITH_RISK]
            cells += [
                format_percent(m.get("non-interactive", {}).get("FA")),
                format_percent(m.get("all", {}).get("f1")),
            ]
            lines.append(table_row([label, *cells]))
        elif name in skipped:
            lines.append(table_row([f"{label} ({skipped[name]})", "-", "-", "-", "-", "-"]))
    return "\n".join(lines)


def _report_steps(horizon_s: list[float]) -> list[int]:
    # All steps of a short horizon; else every 0.5 s, with the first and the last step.
    H = len(horizon_s)
    if H <= 10:
        return list(range(H))
    steps = {0, H - 1} | {k for k, s in enumerate(horizon_s) if abs(s / 0.5 - round(s / 0.5)) < 1e-6}
    return sorted(steps)


def brier_table(brier: Mapping, subset: str = "all") -> str:
    """Brier score per horizon of the rollout and of the persistence baselines (``analysis["brier"]``).

    Examples:
        >>> brier = {"horizon_s": [0.05, 0.1], "all": {"windows": 3, "rollout": [0.1, 0.2],
        ...     "persistence": [0.1, 0.4],
        ...          "persistence_score": [0.3, 0.3], "persistence_oracle": [0.0, 0.1]}}
        >>> print(brier_table(brier).splitlines()[-1])
        | 0.10 | 0.200 | 0.400 | 0.300 | 0.100 | 50.0 |
    """
    data = brier[subset]
    header = [
        "Horizon [s]",
        "RiskWorld rollout",
        "Persistence σ(R̂_{t+1})",
        "Persistence σ(r_t)",
        "Oracle persistence R*_t",
        "Reduction vs persistence [%]",
    ]
    lines = [table_row(header), table_rule(len(header))]
    for k in _report_steps(brier["horizon_s"]):
        rollout, persistence = data["rollout"][k], data["persistence"][k]
        reduction = None if rollout is None or not persistence else 100 * (1 - rollout / persistence)
        lines.append(
            table_row(
                [
                    f"{brier['horizon_s'][k]:.2f}",
                    format_fixed(rollout),
                    format_fixed(persistence),
                    format_fixed(data["persistence_score"][k]),
                    format_fixed(data["persistence_oracle"][k]),
                    format_plain(reduction),
                ]
            )
        )
    return "\n".join(lines)


#: Row names of the Brier subsets (``analysis["brier"]``), in order.
BRIER_SUBSETS = {
    "all": "all windows",
    "before_event": "before the event (t + H < a − H)",
    "near_event": "near the event",
    "after_event": "after the event (t ≥ b)",
}


def brier_phase_table(brier: Mapping) -> str:
    """The Brier score at the first and at the reference step, per subset of windows (where the event lies).

    Examples:
        >>> sub = {"windows": 4, "rollout": [0.1, 0.2], "persistence": [0.1, 0.4], "persistence_oracle": [0.0,
        ...     0.3]}
        >>> brier = {"horizon_s": [0.05, 0.1], "all": sub, "at": {"step": 2}}
        >>> print(brier_phase_table(brier).splitlines()[-1])
        | all windows | 4 | 0.100 | 0.200 | 0.400 | 0.300 | 50.0 |
    """
    k = brier["at"]["step"] - 1
    at = f"{brier['horizon_s'][k]:g} s"
    header = [
        "Windows",
        "Count",
        f"Rollout at {brier['horizon_s'][0]:g} s",
        f"Rollout at {at}",
        f"Persistence at {at}",
        f"Oracle at {at}",
        "Reduction [%]",
    ]
    lines = [table_row(header), table_rule(len(header))]
    for name, label in BRIER_SUBSETS.items():
        if name not in brier:
            continue
        sub = brier[name]
        rollout, persistence = sub["rollout"][k], sub["persistence"][k]
        reduction = None if rollout is None or not persistence else 100 * (1 - rollout / persistence)
        lines.append(
            table_row(
                [
                    label,
                    str(sub["windows"]),
                    format_fixed(sub["rollout"][0]),
                    format_fixed(rollout),
                    format_fixed(persistence),
                    format_fixed(sub["persistence_oracle"][k]),
                    format_plain(reduction),
                ]
            )
        )
    return "\n".join(lines)


def reliability_table(reliability: Mapping) -> str:
    """Calibration of the rollout's risk curve: mean target per probability bin (``brier["reliability"]``).

    Examples:
        >>> rel = {"edges": [0.0, 0.5, 1.0], "confidence": [0.1, None], "frequency": [0.05, None],
        ...     "count": [3, 0]}
        >>> print(reliability_table(rel).splitlines()[2])
        | [0.0, 0.5) | 3 | 0.100 | 0.050 |
    """
    lines = [table_row(["σ(R̂) bin", "Entries", "Mean σ(R̂)", "Mean target R*"]), table_rule(4)]
    edges = reliability["edges"]
    for i, count in enumerate(reliability["count"]):
        close = "]" if i == len(edges) - 2 else ")"
        lines.append(
            table_row(
                [
                    f"[{edges[i]:.1f}, {edges[i + 1]:.1f}{close}",
                    str(count),
                    format_fixed(reliability["confidence"][i]),
                    format_fixed(reliability["frequency"][i]),
                ]
            )
        )
    return "\n".join(lines)


def _with_ci(curve: Mapping, index: int) -> str:
    mean, low, high = curve["mean"][index], curve["low"][index], curve["high"][index]
    if mean is None:
        return "-"
    return f"{mean:.3f}" if low is None else f"{mean:.3f} [{low:.3f}, {high:.3f}]"


def separation_table(separation: Mapping) -> str:
    """Source vs strongest non-risk score at the start of the window and at the critical frame (95 % CI).

    Examples:
        >>> curve = {"mean": [0.2, 0.7], "low": [0.1, 0.6], "high": [0.3, 0.8], "n": [2, 2]}
        >>> entry = {"offsets_s": [-3.0, 0.0], "scenarios": 2, "source": curve, "distractor": curve,
        ...          "outranks_at_critical": 0.5}
        >>> print(separation_table({"collision": entry}).splitlines()[-1])
        | collision | 2 | 0.200 [0.100, 0.300] | 0.700 [0.600, 0.800] | 0.700 [0.600, 0.800] | 50.0 |
    """
    first = next(iter(separation.values()), {"offsets_s": [-3.0]})["offsets_s"][0]
    header = [
        "Type",
        "Scenarios",
        f"Source at {first:g} s",
        "Source at 0 s",
        "Strongest non-risk at 0 s",
        "Source ranked first at 0 s [%]",
    ]
    lines = [table_row(header), table_rule(len(header))]
    for scenario_type, entry in separation.items():
        lines.append(
            table_row(
                [
                    scenario_type,
                    str(entry["scenarios"]),
                    _with_ci(entry["source"], 0),
                    _with_ci(entry["source"], -1),
                    _with_ci(entry["distractor"], -1),
                    format_percent(entry["outranks_at_critical"]),
                ]
            )
        )
    return "\n".join(lines)


def distance_table(distance: Mapping) -> str:
    """Recall and false-positive rate [%] per distance bin, per method (``analysis["distance"]``).

    Examples:
        >>> bins = {"labels": ["<5 m", ">5 m"], "recall": [0.5, None], "fpr": [0.1, 0.0], "positives": [2, 0],
        ...         "negatives": [10, 4]}
        >>> print(distance_table({"RiskWorld": bins}).splitlines()[2])
        | RiskWorld | recall | 50.0 | - |
    """
    labels = next(iter(distance.values()))["labels"] if distance else []
    lines = [table_row(["Method", "Rate", *labels]), table_rule(2 + len(labels))]
    for method, bins in distance.items():
        lines.append(table_row([method, "recall", *(format_percent(v) for v in bins["recall"])]))
        lines.append(table_row([method, "FPR", *(format_percent(v) for v in bins["fpr"])]))
    if distance:
        bins = next(iter(distance.values()))
        lines.append(
            table_row(
                [
                    "pairs",
                    "positive / negative",
                    *(f"{p} / {n}" for p, n in zip(bins["positives"], bins["negatives"], strict=True)),
                ]
            )
        )
    return "\n".join(lines)


def _plateau(thresholds: list[float], f1: list[float], tolerance: float) -> tuple[float, float]:
    # The contiguous run of thresholds around the best one whose F1 is within `tolerance` of it.
    best = max(range(len(f1)), key=lambda i: (f1[i], -i))
    low = high = best
    while low > 0 and f1[low - 1] >= f1[best] - tolerance:
        low -= 1
    while high < len(f1) - 1 and f1[high + 1] >= f1[best] - tolerance:
        high += 1
    return thresholds[low], thresholds[high]


def threshold_table(sweep: Mapping, tolerance: float = 0.01) -> str:
    """All-F1 and FA at the chosen η on each swept split, the split's own best η, and the plateau
    of η whose All-F1 is within ``tolerance`` of that best (``analysis["threshold_sweep"]``).

    Examples:
        >>> s = {"thresholds": [0.3, 0.5, 0.7], "all_f1": [0.5, 0.8, 0.795], "FA": [0.2, 0.1, 0.0],
        ...      "best": {"threshold": 0.5, "all_f1": 0.8}}
        >>> print(threshold_table({"val": s, "chosen": 0.5}).splitlines()[-1])
        | val | 0.50 | 80.0 | 10.0 | 0.50 | 80.0 | 0.50–0.70 |
    """
    eta = sweep["chosen"]
    header = [
        "Split",
        "η (chosen on val)",
        "All F1 at η",
        "FA at η",
        "Best η on split",
        "Best All F1",
        f"η within {100 * tolerance:g} F1 point of best",
    ]
    lines = [table_row(header), table_rule(len(header))]
    for split, curves in sweep.items():
        if split == "chosen":
            continue
        x = curves["thresholds"]
        at = min(range(len(x)), key=lambda i: abs(x[i] - eta))
        low, high = _plateau(x, curves["all_f1"], tolerance)
        lines.append(
            table_row(
                [
                    split,
                    f"{eta:.2f}",
                    format_percent(curves["all_f1"][at]),
                    format_percent(curves["FA"][at]),
                    f"{curves['best']['threshold']:.2f}",
                    format_percent(curves["best"]["all_f1"]),
                    f"{low:.2f}–{high:.2f}",
                ]
            )
        )
    return "\n".join(lines)


def analysis_summary(analysis: Mapping) -> str:
    """Every analysis table of an ``analysis.json`` content, with short headings (markdown)."""
    brier = analysis["brier"]
    at = brier["at"]
    parts = [
        f"Horizon-wise Brier score on risk-source objects ({analysis['split']}, {brier['all']['windows']} "
        "windows):",
        brier_table(brier, "all"),
        f"\nNear the event ({brier['near_event']['windows']} windows: some step t + k in [a − H, b]):",
        brier_table(brier, "near_event"),
        f"\nAt {at['seconds']:g} s: rollout {format_fixed(at['rollout'])}, persistence "
        f"{format_fixed(at['persistence'])}"
        f" (reduction {format_percent(at['reduction'])} %). By where the event lies:",
        brier_phase_table(brier),
        "\nCalibration of the rollout's curve (all logged steps):",
        reliability_table(brier["reliability"]),
        f"\nAfter recalibrating the curve on {analysis['calibration']['fitted_on']} (histogram binning):",
        brier_phase_table(analysis["brier_recalibrated"]),
        f"\nTemporal separation ({analysis['split']}, mean [95 % CI] over scenarios):",
        separation_table(analysis["separation"]),
        f"\nRecall and false-positive rate by ego–object distance ({analysis['split']}, RiskWorld at η = "
        f"{analysis['threshold']:.2f}):",
        distance_table(analysis["distance"]),
        "\nThreshold sweep:",
        threshold_table(analysis["threshold_sweep"]),
    ]
    return "\n".join(parts)


def targets_table(metrics: Mapping, analysis: Mapping | None = None, *, method: str = "RiskWorld") -> str:
    """The project's targets, measured: All-F1 ≥ 10 points above the best rule baseline, FA ≤ 2 %,
    and the rollout beating persistence on the Brier score at 3 s.

    Examples:
        >>> row = lambda f1, fa: {"all": {"f1": f1}, "non-interactive": {"FA": fa}}
        >>> metrics = {"RiskWorld": row(0.62, 0.01), "Kalman": row(0.3, 0.05), "Range (10m)": row(0.5, 0.15)}
        >>> print(targets_table(metrics).splitlines()[2])
        | All F1 ≥ best rule baseline + 10 | 62.0 vs Range (10m) 50.0 (+12.0) | met |
    """
    lines = [table_row(["Target", "Measured", "Status"]), table_rule(3)]
    ours = metrics[method]
    rules = {name: metrics[name]["all"]["f1"] for name in RULE_BASELINES if name in metrics}
    if rules:
        best = max(rules, key=rules.get)
        margin = 100 * (ours["all"]["f1"] - rules[best])
        lines.append(
            table_row(
                [
                    "All F1 ≥ best rule baseline + 10",
                    f"{format_percent(ours['all']['f1'])} vs {best} {format_percent(rules[best])} "
                    f"({margin:+.1f})",
                    "met" if margin >= 10 else "not met",
                ]
            )
        )
    fa = ours.get("non-interactive", {}).get("FA")
    if fa is not None:
        lines.append(
            table_row(["Non-interactive FA ≤ 2 %", format_percent(fa), "met" if fa <= 0.02 else "not met"])
        )
    if analysis is not None:
        at = analysis["brier"]["at"]
        where = f"{at['seconds']:g} s" + (
            ""
            if at["seconds"] >= at["requested_seconds"]
            else f" (the model's horizon; {at['requested_seconds']:g} s asked)"
        )
        status = {True: "met", False: "not met", None: "not measured"}[at["beats_persistence"]]
        if status == "met" and at["seconds"] < at["requested_seconds"]:
            status = f"met at {at['seconds']:g} s only"
        lines.append(
            table_row(
                [
                    f"Rollout Brier < persistence at {at['requested_seconds']:g} s",
                    f"{format_fixed(at['rollout'])} vs {format_fixed(at['persistence'])} at {where}",
                    status,
                ]
            )
        )
        if "brier_recalibrated" in analysis:
            at = analysis["brier_recalibrated"]["at"]
            status = {True: "met", False: "not met", None: "not measured"}[at["beats_persistence"]]
            if status == "met" and at["seconds"] < at["requested_seconds"]:
                status = f"met at {at['seconds']:g} s only"
            lines.append(
                table_row(
                    [
                        f"(same, curve recalibrated on {analysis['calibration']['fitted_on']})",
                        f"{format_fixed(at['rollout'])} vs {format_fixed(at['persistence'])} at "
                        f"{at['seconds']:g} s",
                        status,
                    ]
                )
            )
    return "\n".join(lines)


def calibration_table(calibration: Mapping) -> str:
    """ECE and Brier score of the object risk score per scenario type, before and after the
    temperature (``calibration.json``'s ``"calibration"`` entry).

    Examples:
        >>> group = {"candidates": 10, "positives": 2, "before": {"ece": 0.3, "brier": 0.2},
        ...          "after": {"ece": 0.1, "brier": 0.15}}
        >>> print(calibration_table({"temperature": 1.5, "groups": {"all": group}}).splitlines()[2])
        | all | 10 | 2 | 0.300 | 0.100 | 0.200 | 0.150 |
    """
    temperature = calibration.get("temperature")
    scaled = "no T fitted" if temperature is None else f"T = {temperature:.2f}"
    lines = [
        table_row(
            [
                "Types",
                "Candidates",
                "Positives",
                "ECE (T = 1)",
                f"ECE ({scaled})",
                "Brier (T = 1)",
                f"Brier ({scaled})",
            ]
        ),
        table_rule(7),
    ]
    for name, group in calibration["groups"].items():
        before, after = group["before"], group.get("after", {})
        lines.append(
            table_row(
                [
                    name,
                    str(group["candidates"]),
                    str(group["positives"]),
                    format_fixed(before.get("ece")),
                    format_fixed(after.get("ece")),
                    format_fixed(before.get("brier")),
                    format_fixed(after.get("brier")),
                ]
            )
        )
    return "\n".join(lines)


def uncertainty_table(uncertainty: Mapping) -> str:
    """Sampled-rollout spread as a detector of wrong decisions, per scenario type
    (``calibration.json``'s ``"uncertainty"`` entry): AUROC of the spread, AUROC of the margin
    |σ(r) − η| for reference, and the mean spread on wrong and right decisions.

    Examples:
        >>> group = {"candidates": 8, "wrong": 2, "auroc_spread": 0.7, "auroc_margin": 0.9,
        ...          "spread_wrong": 0.05, "spread_right": 0.02}
        >>> print(uncertainty_table({"num_samples": 8, "groups": {"all": group}}).splitlines()[2])
        | all | 8 | 2 | 0.700 | 0.900 | 0.050 | 0.020 |
    """
    lines = [
        table_row(
            [
                "Types",
                "Candidates",
                "Wrong",
                "AUROC (spread)",
                "AUROC (margin)",
                "Spread, wrong",
                "Spread, right",
            ]
        ),
        table_rule(7),
    ]
    for name, group in uncertainty["groups"].items():
        lines.append(
            table_row(
                [
                    name,
                    str(group["candidates"]),
                    str(group["wrong"]),
                    format_fixed(group.get("auroc_spread")),
                    format_fixed(group.get("auroc_margin")),
                    format_fixed(group.get("spread_wrong")),
                    format_fixed(group.get("spread_right")),
                ]
            )
        )
    return "\n".join(lines)


#: The training options a forecasting section names (the recipe the figures belong to), when recorded.
RECIPE_FIELDS = (
    "preset",
    "epochs",
    "batch_size",
    "lr",
    "lr_schedule",
    "steps_per_epoch",
    "position_decoding",
)


def forecast_section(forecast: Mapping) -> str:
    """The results page's forecasting section from ``forecast.json``
    (:mod:`torchrl_riskworld.evaluation.forecast`): what was scored, the recipe and the baselines' fitted
    parameters, then :func:`~torchrl_riskworld.evaluation.tables.forecast_tables`.

    Examples:
        >>> baselines = {"split": "train", "cv_kalman": {"process_noise": 0.1},
        ...              "ca_kalman": {"process_noise": 1.0, "initial_std": [20.0, 0.5]}}
        >>> recipe = {"preset": "tiny", "epochs": 4, "lr": None}  # None: not given, not named
        >>> forecast = {"frame_dt": 0.05, "horizon": 60, "config": {"history_len": 4}, "bootstrap": {},
        ...             "recipe": recipe, "baselines": baselines, "splits": {}}
        >>> print(forecast_section(forecast).splitlines()[2])
        Recipe: preset=tiny, epochs=4; K = 4 history frames, H = 60 steps of 0.05 s.
    """
    recipe = forecast.get("recipe") or {}
    named = ", ".join(f"{name}={recipe[name]}" for name in RECIPE_FIELDS if recipe.get(name) is not None)
    baselines = forecast["baselines"]
    cv, ca = baselines["cv_kalman"], baselines["ca_kalman"]
    lines = [
        "Decoded future relative position `(pred, xy)` of every valid candidate against the logged future, "
        'beside kinematic baselines on the same rows (docs/metrics.md, "Forecasting").',
        "",
        f"Recipe: {named or 'not recorded'}; K = {forecast['config']['history_len']} history frames, "
        f"H = {forecast['horizon']} steps of {forecast['frame_dt']:g} s.",
        f"Kalman noises chosen on `{baselines['split']}`: CV q = {cv['process_noise']:g} m²/s³; CA q = "
        f"{ca['process_noise']:g} m²/s⁵, initial acceleration std {ca['initial_std'][-1]:g} m/s².",
    ]
    tables = forecast_tables(forecast)
    return "\n".join(lines + ["", tables] if tables else lines)
