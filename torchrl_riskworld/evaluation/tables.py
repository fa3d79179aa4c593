"""Markdown tables of the evaluation's results: the paper's Table 2 per split, the anticipation figures, the
chosen parameters, and the forecasting tables (:func:`forecast_tables`).

Every number printed comes from the dictionaries given (``metrics.json`` of the evaluation commands).

Examples:
    >>> row = {"interactive": {"precision": 0.5, "recall": 0.25, "PIC": 12.3}, "all": {"f1": 0.4}}
    >>> print(riskbench_table({"Range (10m)": row}).splitlines()[2])
    | Range (10m) | 50.0 | 25.0 | 12.3 | - | - | - | - | - | - | - | 40.0 |
"""

from __future__ import annotations

from collections.abc import Mapping

from torchrl_riskworld.keys import SCENARIO_TYPES

#: The scenario types with a risk object, in Table 2's column order.
TYPES_WITH_RISK = ("interactive", "collision", "obstacle")


def format_percent(value) -> str:
    """A fraction as a percentage with one decimal, ``-`` for None."""
    return "-" if value is None else f"{100 * value:.1f}"


def format_plain(value) -> str:
    """``value`` with one decimal, ``-`` for None."""
    return "-" if value is None else f"{value:.1f}"


def riskbench_table(results: Mapping[str, Mapping]) -> str:
    """A markdown table shaped like the paper's Table 2: P / R / PIC per type with a risk object,
    FA on non-interactive, and the pooled All-F1 (percentages; PIC and FA as computed).

    Args:
        results: ``{method: {type: metrics, "all": {"f1": ...}}}`` as written by the evaluation CLIs.
    """
    header = ["Method"]
    for scenario_type in TYPES_WITH_RISK:
        short = scenario_type.capitalize()
        header += [f"{short} P", f"{short} R", f"{short} PIC"]
    header += ["Non-interactive FA", "All F1"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, metrics in results.items():
        cells = [method]
        for scenario_type in TYPES_WITH_RISK:
            m = metrics.get(scenario_type, {})
            cells += [
                format_percent(m.get("precision")),
                format_percent(m.get("recall")),
                format_plain(m.get("PIC")),
            ]
        cells.append(format_percent(metrics.get("non-interactive", {}).get("FA")))
        cells.append(format_percent(metrics.get("all", {}).get("f1")))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def anticipation_table(results: Mapping[str, Mapping]) -> str:
    """Per method, how early it flags the risk actor of interactive and obstacle clips
    (:mod:`~torchrl_riskworld.evaluation.anticipation`): recall before and during the ego's reaction
    [%], share of clips flagged before it [%] and the first flag's median lead on it [s].
    Empty when no method has these figures (labels without the reaction recorded).

    Examples:
        >>> row = {"interactive": {"pre_reaction_recall": 0.25, "reaction_recall": 0.5,
        ...                        "flagged_before_reaction": 0.4, "median_lead_s": -0.15}}
        >>> print(anticipation_table({"TTC rule": row}).splitlines()[2])
        | TTC rule | 25.0 | 50.0 | 40.0 | -0.15 | - | - | - | - |
    """
    windowed = ("interactive", "obstacle")
    if not any("reaction_recall" in m.get(t, {}) for m in results.values() for t in windowed):
        return ""
    header = ["Method"]
    for scenario_type in windowed:
        short = scenario_type.capitalize()
        header += [f"{short} R before", f"{short} R during", f"{short} flagged before", f"{short} lead [s]"]
    lines = [table_row(header), table_rule(len(header))]
    for method, metrics in results.items():
        cells = [method]
        for scenario_type in windowed:
            m = metrics.get(scenario_type, {})
            cells += [
                format_percent(m.get("pre_reaction_recall")),
                format_percent(m.get("reaction_recall")),
                format_percent(m.get("flagged_before_reaction")),
                format_fixed(m.get("median_lead_s"), 2),
            ]
        lines.append(table_row(cells))
    return "\n".join(lines)


def metrics_by_split(metrics: Mapping) -> dict:
    """``{split: {method: metrics}}`` of a ``metrics.json``: its ``"splits"``, or ``{"test": metrics}`` for
    a file of one split (``{method: metrics}``, as ``evaluation.evaluate`` and older runs write it)."""
    return dict(metrics["splits"]) if "splits" in metrics else {"test": dict(metrics)}


def parameters_lines(results: Mapping[str, Mapping]) -> str:
    """One markdown bullet per method with ``parameters``: the values chosen and the split they were chosen
    on.

    Examples:
        >>> row = {"parameters": {"tau": 2.5, "chosen_on": "val", "val_all_f1": 0.4, "grid": [1.0, 2.5]}}
        >>> print(parameters_lines({"TTC rule": row}))
        - TTC rule: tau = 2.5 (chosen on val, where All F1 = 40.0 %)
    """
    lines = []
    for method, metrics in results.items():
        chosen = metrics.get("parameters")
        if not chosen:
            continue
        values = ", ".join(
            f"{name} = {value:g}" if isinstance(value, float) else f"{name} = {value}"
            for name, value in chosen.items()
            if name not in ("val_all_f1", "chosen_on")
            and isinstance(value, (int, float, str))
            and not isinstance(value, bool)
        )
        where = chosen.get("chosen_on", "?")
        lines.append(
            f"- {method}: {values} (chosen on {where}, where All F1 = "
            f"{format_percent(chosen.get('val_all_f1'))} %)"
        )
    return "\n".join(lines)


def riskbench_tables(by_split: Mapping[str, Mapping[str, Mapping]]) -> str:
    """:func:`riskbench_table` for each split (a ``### split`` heading each), then the parameters chosen on
    val.

    Args:
        by_split: ``{split: {method: metrics}}`` (:func:`metrics_by_split`).
    """
    parts = []
    for split, results in by_split.items():
        parts += [f"### {split}", "", riskbench_table(results), ""]
        early = anticipation_table(results)
        if early:
            parts += ["Before and during the ego's reaction (anticipation):", "", early, ""]
    chosen = {
        method: m for results in by_split.values() for method, m in results.items() if m.get("parameters")
    }
    if chosen:
        parts += [
            "Parameters, chosen on the validation split (never on a test split):",
            "",
            parameters_lines(chosen),
        ]
    return "\n".join(parts).rstrip("\n")


def table_row(cells) -> str:
    """One markdown table row of ``cells``."""
    return "| " + " | ".join(cells) + " |"


def table_rule(n: int) -> str:
    """The markdown rule under a header of ``n`` columns."""
    return "|" + "---|" * n


def format_fixed(value, digits: int = 3) -> str:
    """``value`` with ``digits`` decimals, ``-`` for None."""
    return "-" if value is None else f"{value:.{digits}f}"


# --- forecasting (evaluation.forecasting; the JSON the forecast command writes) ---------------------------


def format_interval(cell, digits: int = 2) -> str:
    """A bootstrap cell ``{"value", "low", "high"}`` as ``value [low, high]``; ``-`` where there is no value.

    Examples:
        >>> format_interval({"value": 1.234, "low": 1.0, "high": 1.5}), format_interval({"value": None})
        ('1.23 [1.00, 1.50]', '-')
    """
    if not cell or cell.get("value") is None:
        return "-"
    value = f"{cell['value']:.{digits}f}"
    if cell.get("low") is None or cell.get("high") is None:
        return value
    return f"{value} [{cell['low']:.{digits}f}, {cell['high']:.{digits}f}]"


def _seconds(result: Mapping, step: int) -> str:
    return f"{step * result['frame_dt']:g} s"


def forecast_table(result: Mapping, split: str, subset: str = "all") -> str:
    """Forecast errors [m] of every method on one subset of one split: the first step's displacement, ADE and
    FDE at each later reported step, the minimum-distance error, then the model minus each reference baseline
    (paired); each cell ``value [95 % interval]``.

    Args:
        result: the forecast command's ``forecast.json``.
        split: a key of ``result["splits"]``.
        subset: ``all``, ``risk_actors``, ``others`` or a scenario type.

    Examples:
        >>> cell = {"value": 1.0, "low": 0.5, "high": 1.5}
        >>> metrics = {f"{m}@{k}": cell for m in ("ade", "fde") for k in (1, 20)} | {"min_dist": cell}
        >>> result = {"frame_dt": 0.05, "steps": [1, 20], "methods": [["cv", "Constant velocity"]],
        ...           "splits": {"test": {"subsets": {"all": {"methods": {"cv": metrics}}}}}}
        >>> print(forecast_table(result, "test").splitlines()[2])
        | Constant velocity | 1.00 [0.50, 1.50] | 1.00 [0.50, 1.50] | 1.00 [0.50, 1.50] | 1.00 [0.50, 1.50] |
    """
    steps, labels = result["steps"], dict(result["methods"])
    cell = result["splits"][split]["subsets"][subset]
    header = ["Method", f"First step ({_seconds(result, steps[0])})"]
    for step in steps[1:]:
        header += [f"ADE {_seconds(result, step)}", f"FDE {_seconds(result, step)}"]
    header.append("Min-dist error")
    names = [f"fde@{steps[0]}"] + [f"{m}@{k}" for k in steps[1:] for m in ("ade", "fde")] + ["min_dist"]
    lines = [table_row(header), table_rule(len(header))]
    for method, label in result["methods"]:
        metrics = cell["methods"].get(method, {})
        lines.append(table_row([label] + [format_interval(metrics.get(name)) for name in names]))
    for difference, metrics in cell.get("differences", {}).items():
        model, baseline = difference.split("-", 1)
        label = f"{labels.get(model, model)} − {labels.get(baseline, baseline)}"
        lines.append(table_row([label] + [format_interval(metrics.get(name)) for name in names]))
    return "\n".join(lines)


def _late_steps(steps) -> list[int]:
    # The two longest reported horizons (FDE at 2 and 3 s for H = 60).
    later = [k for k in steps if k != steps[0]] or list(steps)
    return later[-2:]


def forecast_type_table(result: Mapping, split: str) -> str:
    """FDE [m] of every method per scenario type at the two longest reported horizons (2, 3 s at H = 60)."""

    subsets = result["splits"][split]["subsets"]
    late = _late_steps(result["steps"])
    header = ["Method"] + [
        f"{kind.capitalize()} FDE {_seconds(result, k)}" for kind in SCENARIO_TYPES for k in late
    ]
    lines = [table_row(header), table_rule(len(header))]
    for method, label in result["methods"]:
        cells = [label]
        for kind in SCENARIO_TYPES:
            metrics = subsets.get(kind, {}).get("methods", {}).get(method, {})
            cells += [format_interval(metrics.get(f"fde@{k}")) for k in late]
        lines.append(table_row(cells))
    return "\n".join(lines)


def forecast_ttr_table(result: Mapping, split: str) -> str:
    """The model's time-to-risk against the logged curve's, per subset: MAE [s] where both cross, and how
    often the model crosses where the truth does and where it does not [%]."""
    subsets = result["splits"][split]["subsets"]
    header = ["Candidates", "Rows where the truth crosses", "TTR MAE [s]", "Crosses where the truth does [%]"]
    header.append("Crosses where it does not [%]")
    lines = [table_row(header), table_rule(len(header))]
    for subset, name in (("all", "All"), ("risk_actors", "Risk actors"), ("others", "Others")):
        ttr = subsets.get(subset, {}).get("ttr", {})
        truth = ttr.get("crossed_when_true", {})
        lines.append(
            table_row(
                [
                    name,
                    str(truth.get("rows", 0)),
                    format_interval(ttr.get("abs_error")),
                    _percent_interval(truth),
                    _percent_interval(ttr.get("crossed_when_false")),
                ]
            )
        )
    return "\n".join(lines)


def _percent_interval(cell) -> str:
    if not cell or cell.get("value") is None:
        return "-"
    scaled = {name: None if cell.get(name) is None else 100 * cell[name] for name in ("value", "low", "high")}
    return format_interval(scaled, 1)


def forecast_sampled_table(result: Mapping, split: str, subset: str = "all") -> str:
    """Sampled rollouts per reported horizon: minADE_S, minFDE_S [m], miss rate at the miss threshold [%],
    coverage of the samples' per-axis central interval [%] and the truth's Gaussian NLL [nats]; empty without
    samples."""
    sampled = result["splits"][split]["subsets"][subset].get("sampled")
    if not sampled:
        return ""
    S, settings = result["num_samples"], result.get("sampled", {})
    header = [
        "Horizon",
        f"minADE_{S}",
        f"minFDE_{S}",
        f"Miss rate ({settings.get('miss_threshold', '?')} m) [%]",
        f"Coverage ({100 * settings.get('interval', 0):.0f} % interval) [%]",
        "NLL",
    ]
    lines = [table_row(header), table_rule(len(header))]
    for step in result["steps"]:
        lines.append(
            table_row(
                [
                    _seconds(result, step),
                    format_interval(sampled.get(f"min_ade@{step}")),
                    format_interval(sampled.get(f"min_fde@{step}")),
                    _percent_interval(sampled.get(f"miss@{step}")),
                    _percent_interval(sampled.get(f"coverage@{step}")),
                    format_interval(sampled.get(f"nll@{step}")),
                ]
            )
        )
    return "\n".join(lines)


def forecast_tables(result: Mapping) -> str:
    """Every forecasting table of ``forecast.json``, one ``### split`` section per split: all candidates, the
    risk actors, FDE per scenario type, time-to-risk and, with samples, the sampled rollouts."""
    boot = result["bootstrap"]
    parts = []
    if result.get("logged_actions"):
        parts += [
            "The model is action-conditioned: it is scored given the ego's logged future actions (not a "
            "causal forecast); its fair baseline is the constant velocity given the ego's logged future.",
            "",
        ]
    for split, scores in result["splits"].items():
        subsets = scores["subsets"]
        parts += [
            f"### {split}",
            "",
            f"{scores['rows']} candidates (rows) of {scores['clips']} clips; errors in metres; "
            f"[{100 * boot['level']:g} % interval] from {boot['resamples']} bootstrap resamples of whole "
            "clips.",
            "",
            f"All candidates ({subsets['all']['rows']} rows):",
            "",
            forecast_table(result, split, "all"),
            "",
            f"Annotated risk actors ({subsets['risk_actors']['rows']} rows):",
            "",
            forecast_table(result, split, "risk_actors"),
            "",
            "FDE per scenario type:",
            "",
            forecast_type_table(result, split),
            "",
            "Time-to-risk of the model against the logged risk curve's:",
            "",
            forecast_ttr_table(result, split),
            "",
        ]
        sampled = forecast_sampled_table(result, split)
        if sampled:
            parts += [f"{result['num_samples']} sampled rollouts, all candidates:", "", sampled, ""]
    return "\n".join(parts).rstrip("\n")
