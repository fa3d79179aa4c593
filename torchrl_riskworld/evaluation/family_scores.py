"""RiskBench's metrics per behaviour family, from predictions an evaluation command wrote.

``evaluation.baselines --out DIR`` (and ``python -m torchrl_riskworld.evaluation --out DIR``) store each
method's predictions as ``DIR/{split}/{method}/{type}.json``. A look-alike set holds each family in both
branches (its risky clips ``interactive``, its negative ones ``non-interactive``), so a family's All-F1,
pooled over its two types, says how well a method tells that family's branches apart.
:func:`family_scores` splits the predictions by the family in each clip's annotation
(``extra["family"]``, ``"unknown"`` where absent) and scores each part with
:func:`~torchrl_riskworld.evaluation.clip_scoring.score`. CLI::

    python -m torchrl_riskworld.evaluation.family_scores --data DIR --results RUN [--json FILE]
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.family_scores_args import FamilyScoresArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import load_annotation
from torchrl_riskworld.evaluation.clip_scoring import clip_directories, score
from torchrl_riskworld.evaluation.prediction_files import load_predictions
from torchrl_riskworld.evaluation.tables import format_percent, table_row, table_rule
from torchrl_riskworld.keys import SCENARIO_TYPES

#: The family of a clip whose annotation names none.
UNKNOWN = "unknown"
#: The key of the scores over every family together (the split's own scores).
EVERY_FAMILY = "(all families)"


def clip_families(data: str | os.PathLike) -> dict[str, str]:
    """``{scenario name: family}`` of every clip of a dataset."""
    out = {}
    for directory in clip_directories(data):
        annotation = load_annotation(directory)
        out[annotation.name] = str(annotation.extra.get("family") or UNKNOWN)
    return out


def split_by_family(predictions: Mapping[str, Mapping], families: Mapping[str, str]) -> dict[str, dict]:
    """``{family: {type: {scenario: frames}}}`` from ``{type: {scenario: frames}}``.

    Raises:
        ValueError: a scenario that is not a clip of the dataset.
    """
    out: dict[str, dict] = {}
    for scenario_type, scenarios in predictions.items():
        for name, frames in scenarios.items():
            if name not in families:
                raise ValueError(f"{name!r} ({scenario_type}) is not a clip of the dataset")
            out.setdefault(families[name], {}).setdefault(scenario_type, {})[name] = frames
    return out


def read_predictions(method_dir: Path) -> dict[str, dict]:
    """``{type: {scenario: {frame: {actor id: flagged}}}}`` of one method's ``{type}.json`` files, with int
    frames (:func:`~torchrl_riskworld.evaluation.prediction_files.load_predictions`), as every scorer reads
    them."""
    return {
        scenario_type: load_predictions(method_dir / f"{scenario_type}.json")
        for scenario_type in SCENARIO_TYPES
        if (method_dir / f"{scenario_type}.json").is_file()
    }


def family_scores(results: str | os.PathLike, data: str | os.PathLike) -> dict[str, dict[str, dict]]:
    """``{split: {method: {family: metrics}}}`` (:func:`~torchrl_riskworld.evaluation.clip_scoring.score`'s
    metrics) for every ``results/{split}/{method}/`` that holds predictions, with every family together
    under :data:`EVERY_FAMILY`.

    Raises:
        FileNotFoundError: no predictions under ``results``, or ``data`` holds no clips.
    """
    families = clip_families(data)
    out: dict[str, dict[str, dict]] = {}
    for method_dir in sorted(Path(results).glob("*/*/")):
        predictions = read_predictions(method_dir)
        if not predictions:
            continue
        split, method = method_dir.parent.name, method_dir.name
        parts = split_by_family(predictions, families)
        scores = {family: score(part, data) for family, part in sorted(parts.items())}
        out.setdefault(split, {})[method] = {**scores, EVERY_FAMILY: score(predictions, data)}
    if not out:
        raise FileNotFoundError(f"{results}: no predictions ({{split}}/{{method}}/{{type}}.json)")
    return out


def family_table(split: str, by_method: Mapping[str, Mapping[str, Mapping]]) -> str:
    """A markdown table of one split: All-F1 per family and method, then over every family [%]."""
    families = sorted({family for scores in by_method.values() for family in scores} - {EVERY_FAMILY})
    families.append(EVERY_FAMILY)
    header = ["method", *(f"{family} All-F1" for family in families)]
    lines = [f"### {split}", "", table_row(header), table_rule(len(header))]
    for method, scores in by_method.items():
        lines.append(
            table_row(
                [method, *(format_percent(scores.get(f, {}).get("all", {}).get("f1")) for f in families)]
            )
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """The command line: print the tables (and write ``--json``); returns 0."""
    args: FamilyScoresArgs = parse_args(argv)
    scores = family_scores(args.results, args.data)
    print("\n\n".join(family_table(split, by_method) for split, by_method in scores.items()))
    if args.json is not None:
        write_json_atomic(args.json, scores)
    return 0


__all__ = [
    "EVERY_FAMILY",
    "UNKNOWN",
    "clip_families",
    "family_scores",
    "family_table",
    "main",
    "read_predictions",
    "split_by_family",
]


if __name__ == "__main__":
    sys.exit(run_main(main))
