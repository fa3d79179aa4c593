"""Table 2 / Table 3 rows over training seeds: mean and 95 % interval of each method's metrics.

    python examples/seed_table.py \
        --row RiskWorld RiskWorld runs/s0/eval/metrics.json runs/s1/eval/metrics.json
        runs/s2/eval/metrics.json \
        --row "w/o future rollout" RiskWorld runs/s0/abl/no_future_rollout/eval/metrics.json ... \
        --split test test_novel --out runs/seeds.md

``--analysis FILE [FILE ...]`` (one ``analysis.json`` of ``experiments.analysis`` per seed) adds the Brier
score of the temporal risk curve against persistence at 1, 2 and 3 s, raw and recalibrated on val.
``--forecast FILE [FILE ...]`` (one ``forecast.json`` of ``evaluation.forecast`` per seed) adds the
forecasting errors of every method at the first step and at 1, 2 and 3 s, for all candidates and the risk
actors.
``--anticipation`` adds the interactive risk actor's recall before the ego's reaction, the share of
interactive clips flagged before it and the first flag's median lead [s] (``evaluation.anticipation``;
datasets generated with ``--lead``).

Each ``--row LABEL METHOD FILE [FILE ...]`` reads ``METHOD``'s metrics from one ``metrics.json`` per
seed (either layout of the evaluation CLIs: ``{"splits": {split: {method: ...}}}``, or ``{method: ...}``
for one split, read as the split ``--as-split`` names, ``test`` by default; ``examples/ablations.py
--split test_novel`` writes that layout for test_novel). The interval is Student's t over the seeds (n - 1
degrees of freedom):
mean ± t · sd / √n; a method that does not depend on the seed (a rule) has an interval of 0.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass, run_main
from torchrl_riskworld.data import TEST_SPLITS, write_json_atomic, write_text_atomic
from torchrl_riskworld.evaluation import metrics_by_split

#: Two-sided 97.5 % quantiles of Student's t, by degrees of freedom.
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}
#: The columns: (header, scenario type or "all", metric key); shown as percentages.
COLUMNS = (
    ("I F1", "interactive", "f1"),
    ("C F1", "collision", "f1"),
    ("O F1", "obstacle", "f1"),
    ("N FA", "non-interactive", "FA"),
    ("All F1", "all", "f1"),
)
#: ``--anticipation``'s columns (``evaluation.anticipation``); a header ending in "[s]" is in seconds.
ANTICIPATION_COLUMNS = (
    ("I R before", "interactive", "pre_reaction_recall"),
    ("I flagged before", "interactive", "flagged_before_reaction"),
    ("I lead [s]", "interactive", "median_lead_s"),
)


def interval(values: list[float]) -> tuple[float, float]:
    """(mean, half-width of the 95 % t-interval); half-width 0 for one value.

    Examples:
        >>> mean, half = interval([0.80, 0.84, 0.82])
        >>> round(mean, 3), round(half, 3)
        (0.82, 0.05)
    """
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, 0.0
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, T_975.get(n - 1, 1.96) * sd / math.sqrt(n)


def read_row(
    method: str, files: list[str], split: str, as_split: str = "test", columns=COLUMNS
) -> dict[str, list[float]] | None:
    """Every column's value per seed, or None when a file has no such split (or method)."""
    values: dict[str, list[float]] = {header: [] for header, _, _ in columns}
    for file in files:
        raw = json.loads(Path(file).read_text())
        by_split = metrics_by_split(raw) if "splits" in raw else {as_split: raw}
        metrics = by_split.get(split, {}).get(method)
        if metrics is None:
            return None
        for header, scenario_type, key in columns:
            value = metrics.get(scenario_type, {}).get(key)
            if value is None or not math.isfinite(value):
                raise ValueError(f"{file}: {method} has no finite {scenario_type} {key} on {split}")
            values[header].append(float(value))
    return values


def _cell(header: str, mean: float, half: float) -> str:
    return f"{mean:.2f} ± {half:.2f}" if header.endswith("[s]") else f"{100 * mean:.1f} ± {100 * half:.1f}"


def table(
    rows: list[tuple[str, str, list[str]]], split: str, as_split: str = "test", columns=COLUMNS
) -> tuple[str, dict]:
    """The markdown table of one split (percentages or seconds, mean ± 95 % half-width) and its numbers."""
    lines = [
        "| Method | seeds | " + " | ".join(header for header, _, _ in columns) + " |",
        "|---|---|" + "---|" * len(columns),
    ]
    numbers = {}
    for label, method, files in rows:
        values = read_row(method, files, split, as_split, columns)
        if values is None:
            continue
        cells = {header: interval(v) for header, v in values.items()}
        numbers[label] = {
            header: {"mean": m, "half_width": h, "values": values[header]} for header, (m, h) in cells.items()
        }
        lines.append(
            f"| {label} | {len(files)} | "
            + " | ".join(_cell(header, m, h) for header, (m, h) in cells.items())
            + " |"
        )
    return "\n".join(lines), numbers


def brier_table(files: list[str], seconds: tuple[int, ...] = (1, 2, 3)) -> str:
    """Rollout and persistence Brier scores at ``seconds`` over seeds (mean ± 95 % half-width; lower is
    better)."""
    lines = [
        "| curve | horizon [s] | rollout | persistence σ(R̂_{t+1}) | rollout − persistence |",
        "|---|---|---|---|---|",
    ]
    analyses = [json.loads(Path(file).read_text()) for file in files]
    for curve, key in (("raw", "brier"), ("recalibrated on val", "brier_recalibrated")):
        for second in seconds:
            values = []
            for analysis in analyses:
                step = round(second / analysis["frame_dt"]) - 1  # index of step k = second / Δt
                scores = analysis[key]["all"]
                values.append((scores["rollout"][step], scores["persistence"][step]))
            cells = [
                interval([v[0] for v in values]),
                interval([v[1] for v in values]),
                interval([v[0] - v[1] for v in values]),
            ]
            lines.append(
                f"| {curve} | {second} | {cells[0][0]:.3f} ± {cells[0][1]:.3f} | {cells[1][0]:.3f} ± "
                f"{cells[1][1]:.3f} | {cells[2][0]:+.3f} ± {cells[2][1]:.3f} |"
            )
    return "\n".join(lines)


def forecast_columns(result: dict) -> list[tuple[str, str]]:
    """The forecasting columns of one forecast.json: (header, metric key), metres. The first reported step,
    FDE at each later one, ADE at the last, the minimum-distance error (at H = 60: the first step, FDE at
    1, 2 and 3 s, ADE at 3 s)."""
    steps, dt = result["steps"], result["frame_dt"]
    later = steps[1:] or steps
    return (
        [("first step", f"fde@{steps[0]}")]
        + [(f"FDE {k * dt:g} s", f"fde@{k}") for k in later]
        + [(f"ADE {later[-1] * dt:g} s", f"ade@{later[-1]}"), ("min-dist", "min_dist")]
    )


def forecast_table(files: list[str], split: str, subset: str = "all") -> tuple[str, dict]:
    """Forecasting errors [m] over seeds: one forecast.json (``evaluation.forecast``) per seed, every method.

    Cells are mean ± 95 % t half-width over the seeds (a baseline reads no weights: ± 0); the last
    rows are the paired differences model − baseline, and how many seeds' clip-bootstrap intervals of the
    model and constant velocity lie apart (the model's upper bound below constant velocity's lower one).
    """
    results = [json.loads(Path(file).read_text()) for file in files]
    cells = [r["splits"][split]["subsets"][subset] for r in results if split in r["splits"]]
    if not cells:
        return "", {}
    labels, columns = dict(results[0]["methods"]), forecast_columns(results[0])
    lines = [
        "| Method | " + " | ".join(h for h, _ in columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    numbers: dict = {}
    rows = [(labels[m], "methods", m) for m in labels] + [
        (f"{labels['riskworld']} − {labels[b]}", "differences", f"riskworld-{b}")
        for b in ("cv", "cv_ego_future")
    ]
    for label, group, name in rows:
        values = {h: [c[group][name][key]["value"] for c in cells] for h, key in columns}
        if any(v is None or not math.isfinite(v) for vs in values.values() for v in vs):
            continue
        numbers[label] = {
            h: dict(zip(("mean", "half_width"), interval(v), strict=True)) for h, v in values.items()
        }
        row = " | ".join(f"{m:.2f} ± {w:.2f}" for m, w in (interval(v) for v in values.values()))
        lines.append(f"| {label} | {row} |")
    apart, below = [], []
    for _, key in columns:
        model, cv = (c["methods"]["riskworld"][key] for c in cells), (c["methods"]["cv"][key] for c in cells)
        apart.append(f"{sum(m['high'] < b['low'] for m, b in zip(model, cv, strict=True))} of {len(cells)}")
        paired = (c["differences"]["riskworld-cv"][key]["high"] for c in cells)
        below.append(f"{sum(high < 0 for high in paired)} of {len(cells)}")
    lines.append("| seeds whose intervals lie apart (model below CV) | " + " | ".join(apart) + " |")
    lines.append("| seeds whose paired difference from CV is below 0 | " + " | ".join(below) + " |")
    numbers["seeds"] = len(cells)
    return "\n".join(lines), numbers


@dataclass(kw_only=True)
class Args:
    """The tables' rows and splits; every field is a command-line flag (``--field-name``)."""

    row: list[list[str]] = option(
        [],
        "a row: its label, the method's key in metrics.json, one metrics.json per seed",
        nargs="+",
        action="append",
        metavar="LABEL METHOD FILE",
    )
    split: list[str] = option(list(TEST_SPLITS), "splits (default: test test_novel)", nargs="+")
    analysis: list[str] | None = option(
        None,
        "analysis.json per seed (experiments.analysis): the Brier table against persistence",
        nargs="+",
        metavar="FILE",
    )
    forecast: list[str] | None = option(
        None,
        "forecast.json per seed (python -m torchrl_riskworld.evaluation.forecast): the forecasting tables",
        nargs="+",
        metavar="FILE",
    )
    as_split: str = option("test", "the split of one-split (flat) metrics.json files")
    anticipation: bool = option(
        False, "add the anticipation columns (recall before the ego's reaction, lead)"
    )
    out: Path | None = option(None, "write the tables (markdown) and OUT.json here")
    force: bool = option(False, "replace an existing --out (and its .json)")


def _rows(args: Args) -> list[tuple[str, str, list[str]]]:
    # (label, method, files) per --row, refusing an earlier --out, a short row and a missing file.
    out = None if args.out is None else Path(args.out)
    if out is not None and not args.force and (out.exists() or out.with_suffix(".json").exists()):
        raise ValueError(f"{out} (or its .json) exists; use --force to replace it")
    rows = []
    for row in args.row:
        if len(row) < 3:
            raise ValueError(f"--row needs LABEL METHOD FILE [FILE ...], got {row}")
        missing = [file for file in row[2:] if not Path(file).is_file()]
        if missing:
            raise ValueError(f"no such file: {', '.join(missing)}")
        rows.append((row[0], row[1], row[2:]))
    missing = [file for file in (args.forecast or []) if not Path(file).is_file()]
    if missing:
        raise ValueError(f"no such file: {', '.join(missing)}")
    if not rows and not args.analysis and not args.forecast:
        raise ValueError("nothing to tabulate: give --row, --analysis or --forecast")
    return rows


def seed_tables(args: Args) -> str:
    """The tables ``args`` ask for, printed and (with ``out``) written with their numbers; returns them.

    Raises:
        ValueError: ``out`` exists and not ``force``, a row shorter than LABEL METHOD FILE, a missing
            file, or nothing to tabulate.
    """
    rows = _rows(args)
    text, numbers = [], {}
    for split in args.split if rows else ():
        columns = COLUMNS + ANTICIPATION_COLUMNS if args.anticipation else COLUMNS
        markdown, numbers[split] = table(rows, split, args.as_split, columns)
        text += [f"### {split} (mean ± 95 % interval over seeds, %)", "", markdown, ""]
    for split in args.split if args.forecast else ():
        for subset, title in (("all", "all candidates"), ("risk_actors", "annotated risk actors")):
            markdown, numbers.setdefault("forecast", {}).setdefault(split, {})[subset] = forecast_table(
                args.forecast, split, subset
            )
            if markdown:
                text += [
                    f"### Forecasting [m], {split}, {title} (mean ± 95 % interval over seeds)",
                    "",
                    markdown,
                    "",
                ]
    if args.analysis:
        text += [
            "### Brier score of the temporal risk curve (mean ± 95 % interval over seeds)",
            "",
            brier_table(args.analysis),
            "",
        ]
    print("\n".join(text))
    if args.out is not None:
        write_text_atomic(args.out, "\n".join(text))
        write_json_atomic(Path(args.out).with_suffix(".json"), numbers)
    return "\n".join(text)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point: :func:`seed_tables` of the command line's :class:`Args`."""
    seed_tables(parse_dataclass(Args, argv, prog="seed_table.py", description=__doc__))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
