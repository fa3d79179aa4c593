"""Tables in the layout of the paper: Table 2 (RiskBench localisation) from metrics dictionaries.

Examples:
    >>> row = {"interactive": {"precision": 0.5, "recall": 0.25, "PIC": 12.3}, "all": {"f1": 0.4}}
    >>> print(riskbench_table({"Range (10m)": row}).splitlines()[2])
    | Range (10m) | 50.0 | 25.0 | 12.3 | - | - | - | - | - | - | - | 40.0 |
"""

from __future__ import annotations

from collections.abc import Mapping

_TYPES_WITH_RISK = ("interactive", "collision", "obstacle")


def _percent(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _plain(value) -> str:
    return "-" if value is None else f"{value:.1f}"


def riskbench_table(results: Mapping[str, Mapping]) -> str:
    """A markdown table shaped like the paper's Table 2: P / R / PIC per type with a risk object,
    FA on non-interactive, and the pooled All-F1 (percentages; PIC and FA as computed).

    Args:
        results: ``{method: {type: metrics, "all": {"f1": ...}}}`` as written by the evaluation CLIs.
    """
    header = ["Method"]
    for scenario_type in _TYPES_WITH_RISK:
        short = scenario_type.capitalize()
        header += [f"{short} P", f"{short} R", f"{short} PIC"]
    header += ["Non-interactive FA", "All F1"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, metrics in results.items():
        cells = [method]
        for scenario_type in _TYPES_WITH_RISK:
            m = metrics.get(scenario_type, {})
            cells += [_percent(m.get("precision")), _percent(m.get("recall")), _plain(m.get("PIC"))]
        cells.append(_percent(metrics.get("non-interactive", {}).get("FA")))
        cells.append(_percent(metrics.get("all", {}).get("f1")))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
