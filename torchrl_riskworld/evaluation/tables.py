"""Markdown tables of RiskBench results: the paper's Table 2 per split, the anticipation figures, the chosen
parameters.

Every number printed comes from the dictionaries given (``metrics.json`` of the evaluation commands).

Examples:
    >>> row = {"interactive": {"precision": 0.5, "recall": 0.25, "PIC": 12.3}, "all": {"f1": 0.4}}
    >>> print(riskbench_table({"Range (10m)": row}).splitlines()[2])
    | Range (10m) | 50.0 | 25.0 | 12.3 | - | - | - | - | - | - | - | 40.0 |
"""

from __future__ import annotations

from collections.abc import Mapping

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
