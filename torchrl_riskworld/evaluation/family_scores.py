"""RiskBench's metrics per behaviour family, from predictions an evaluation command wrote.

``evaluation.baselines --out DIR`` (and ``python -m torchrl_riskworld.evaluation --out DIR``) store each
method's predictions as ``DIR/{split}/{method}/{type}.json``. A look-alike set holds each family in both
branches (its risky clips ``interactive``, its negative ones ``non-interactive``), so a family's All-F1,
pooled over its two types, says how well a method tells that family's branches apart.
:func:`family_scores` splits the predictions by the family in each clip's annotation
(``extra["family"]``, ``"unknown"`` where absent) and scores each part with
:func:`~torchrl_riskworld.evaluation.clip_scoring.score`.

``frames="decision"`` scores only each look-alike clip's *decision span* (:func:`decision_span`): from
t_d to the end of the branch's cue, and in a risky clip not from the ego's reaction on. Those are the
frames in which the branches have parted while the cue is still growing and the ego has not reacted:
the frames that test anticipation. The decision-span tables add the :func:`branch_blind` row, the
chance level there. CLI::

    python -m torchrl_riskworld.evaluation.family_scores --data DIR --results RUN [--frames decision]
        [--json FILE]
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.family_scores_args import FamilyScoresArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import ClipAnnotation, load_annotation
from torchrl_riskworld.evaluation.clip_scoring import clip_directories, score
from torchrl_riskworld.evaluation.prediction_files import load_predictions
from torchrl_riskworld.evaluation.tables import format_percent, table_row, table_rule
from torchrl_riskworld.keys import SCENARIO_TYPES

#: The family of a clip whose annotation names none.
UNKNOWN = "unknown"
#: The key of the scores over every family together (the split's own scores).
EVERY_FAMILY = "(all families)"
#: Which frames of each clip are scored: all of them, or a look-alike clip's :func:`decision_span`.
FRAMES = ("all", "decision")
#: The row of :func:`branch_blind`'s predictions in a decision-span table.
BRANCH_BLIND = "(branch-blind: decision actor flagged throughout)"


def clip_annotations(data: str | os.PathLike) -> dict[str, ClipAnnotation]:
    """``{scenario name: annotation}`` of every clip of a dataset."""
    annotations = (load_annotation(directory) for directory in clip_directories(data))
    return {annotation.name: annotation for annotation in annotations}


def clip_families(data: str | os.PathLike) -> dict[str, str]:
    """``{scenario name: family}`` of every clip of a dataset."""
    return {
        name: str(annotation.extra.get("family") or UNKNOWN)
        for name, annotation in clip_annotations(data).items()
    }


def decision_span(annotation: ClipAnnotation) -> tuple[int, int] | None:
    """The clip frames [t_d, e] (from 1, inclusive) of a look-alike clip's decision span; None for a clip
    that records no decision and cue (``extra["decision_frame"]``, ``extra["cue_end_frame"]``).

    e is the cue's last frame, and in a clip whose ego reacts (``extra["reaction"]``) at most the frame
    before the reaction: e < t_d (an empty span) where the ego reacts at t_d.

    Examples:
        >>> extra = {"decision_frame": 40, "cue_end_frame": 60, "reaction": [52, 90]}
        >>> decision_span(ClipAnnotation("s", "interactive", [7], [40, 90], [40, 90], 60, extra=extra))
        (40, 51)
    """
    first, last = annotation.extra.get("decision_frame"), annotation.extra.get("cue_end_frame")
    if first is None or last is None:
        return None
    reaction = annotation.extra.get("reaction")
    if reaction is not None:
        last = min(int(last), int(reaction[0]) - 1)
    return int(first), int(last)


def within_spans(
    predictions: Mapping[str, Mapping], spans: Mapping[str, tuple[int, int] | None]
) -> dict[str, dict]:
    """``predictions`` (``{type: {scenario: {frame: ...}}}``) keeping the frames inside each scenario's span.

    Raises:
        ValueError: a scenario without a span (not a look-alike clip, or generated before clips recorded
            the cue's end).
    """
    out: dict[str, dict] = {}
    for scenario_type, scenarios in predictions.items():
        for name, frames in scenarios.items():
            span = spans.get(name)
            if span is None:
                raise ValueError(
                    f"{name!r} has no decision span: not a look-alike clip, or one generated before "
                    "annotations recorded extra['cue_end_frame'] (regenerate the set)"
                )
            kept = {frame: flags for frame, flags in frames.items() if span[0] <= int(frame) <= span[1]}
            out.setdefault(scenario_type, {})[name] = kept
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


def branch_blind(
    scenarios: Mapping[str, Iterable[str]], annotations: Mapping[str, ClipAnnotation]
) -> dict[str, dict]:
    """The predictions of a method that knows each clip's decision actor but not its branch: the actor
    flagged on every frame of the clip's decision span (its :func:`decision_span`), nothing else.

    Scored on the decision spans, it is the chance level there of a method that finds the manoeuvring
    actor but cannot tell the branches apart (a precision of the risky clips' share of span frames).

    Args:
        scenarios: ``{type: scenario names}``.
        annotations: every clip's (:func:`clip_annotations`).
    """
    out: dict[str, dict] = {}
    for scenario_type, names in scenarios.items():
        for name in names:
            annotation = annotations[name]
            first, last = decision_span(annotation) or (1, 0)
            actor = str(annotation.extra.get("decision_actor"))
            out.setdefault(scenario_type, {})[name] = {t: {actor: True} for t in range(first, last + 1)}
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


def family_scores(
    results: str | os.PathLike, data: str | os.PathLike, frames: str = "all"
) -> dict[str, dict[str, dict]]:
    """``{split: {method: {family: metrics}}}`` (:func:`~torchrl_riskworld.evaluation.clip_scoring.score`'s
    metrics) for every ``results/{split}/{method}/`` that holds predictions, with every family together
    under :data:`EVERY_FAMILY`; ``frames`` (one of :data:`FRAMES`) says which frames are scored.

    Raises:
        FileNotFoundError: no predictions under ``results``, or ``data`` holds no clips.
        ValueError: an unknown ``frames``; with ``"decision"``, a clip without a decision span.
    """
    if frames not in FRAMES:
        raise ValueError(f"frames must be one of {FRAMES}, got {frames!r}")
    annotations = clip_annotations(data)
    families = {name: str(a.extra.get("family") or UNKNOWN) for name, a in annotations.items()}
    spans = {name: decision_span(annotation) for name, annotation in annotations.items()}
    out: dict[str, dict[str, dict]] = {}
    for method_dir in sorted(Path(results).glob("*/*/")):
        predictions = read_predictions(method_dir)
        if not predictions:
            continue
        if frames == "decision":
            predictions = within_spans(predictions, spans)
        split, method = method_dir.parent.name, method_dir.name
        if frames == "decision" and split not in out:  # the chance row, on the split's scenarios
            out[split] = {BRANCH_BLIND: _by_family(branch_blind(predictions, annotations), families, data)}
        out.setdefault(split, {})[method] = _by_family(predictions, families, data)
    if not out:
        raise FileNotFoundError(f"{results}: no predictions ({{split}}/{{method}}/{{type}}.json)")
    return out


def _by_family(predictions: Mapping[str, Mapping], families: Mapping[str, str], data) -> dict:
    # {family: metrics} of each family's part of the predictions, and of all of them.
    parts = split_by_family(predictions, families)
    scores = {family: score(part, data) for family, part in sorted(parts.items())}
    return {**scores, EVERY_FAMILY: score(predictions, data)}


def family_table(split: str, by_method: Mapping[str, Mapping[str, Mapping]]) -> str:
    """A markdown table of one split: All-F1 per family and method, then over every family [%]; "-" where
    the scored frames hold no positive."""
    families = sorted({family for scores in by_method.values() for family in scores} - {EVERY_FAMILY})
    families.append(EVERY_FAMILY)
    header = ["method", *(f"{family} All-F1" for family in families)]
    lines = [f"### {split}", "", table_row(header), table_rule(len(header))]
    for method, scores in by_method.items():
        lines.append(table_row([method, *(format_percent(_all_f1(scores.get(f, {}))) for f in families)]))
    return "\n".join(lines)


def _all_f1(metrics: Mapping) -> float | None:
    # All-F1, or None ("-") where the frames scored hold no positive (no risky clip of the family in the
    # split, or spans of a set labelled at the reaction): F1 is not defined there.
    every = metrics.get("all", {})
    return every.get("f1") if every.get("TP", 0) + every.get("FN", 0) else None


def main(argv: list[str] | None = None) -> int:
    """The command line: print the tables (and write ``--json``); returns 0."""
    args: FamilyScoresArgs = parse_args(argv)
    scores = family_scores(args.results, args.data, args.frames)
    print("\n\n".join(family_table(split, by_method) for split, by_method in scores.items()))
    if args.json is not None:
        write_json_atomic(args.json, scores)
    return 0


__all__ = [
    "BRANCH_BLIND",
    "EVERY_FAMILY",
    "FRAMES",
    "UNKNOWN",
    "branch_blind",
    "clip_annotations",
    "clip_families",
    "decision_span",
    "family_scores",
    "family_table",
    "main",
    "read_predictions",
    "split_by_family",
    "within_spans",
]


if __name__ == "__main__":
    sys.exit(run_main(main))
