"""Which scenarios and frames of a generated dataset a set of RiskBench predictions covers.

RiskBench's metrics count whatever (frame, actor) pairs a predictions file lists. Checked against the
dataset the predictions were made for (``python -m torchrl_riskworld.evaluation.metrics --data DIR``),
a frame outside its clip or a scenario that is no clip of the dataset is an error (it would count
pairs that never happened), and the scenarios and frames the dataset has but the predictions skip
are reported: predictions that cover half a split score as if the split were that half.

Examples:
    >>> spans = {"interactive": {"a": ClipSpan("test", 1, 3)}, "collision": {"c": ClipSpan("test", 1, 2)}}
    >>> report = coverage({"interactive": {"a": {1: {}, 2: {}}}}, spans)
    >>> report.missing_scenarios, report.missing_frames
    ({'collision': ['c']}, {'interactive': {'a': [3]}})
    >>> check_coverage({"interactive": {"a": {4: {}}}}, spans)
    Traceback (most recent call last):
    ValueError: interactive scenario 'a': frame 4 is outside its clip's frames [1, 3]
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import CLIPS_DIR, load_annotation, load_clip

#: ``{type: {scenario: {frame: {actor_id: flag}}}}``, frames as ints (``metrics.load_predictions``).
PredictionsByType = Mapping[str, Mapping[str, Mapping[int, Mapping]]]


@dataclass(frozen=True)
class ClipSpan:
    """Where a clip sits: its split and its first and last frame numbers (inclusive)."""

    split: str | None
    first: int
    last: int


@dataclass
class Coverage:
    """What a set of predictions lacks or has too much of, against a dataset (every list sorted).

    Attributes:
        missing_scenarios: ``{type: [scenario]}``, clips of the splits checked without predictions.
        missing_frames: ``{type: {scenario: [frame]}}``, clip frames a predicted scenario does not list.
        extra_scenarios: ``{type: [scenario]}``, predicted scenarios that are no clip of that type and splits.
        extra_frames: ``{type: {scenario: [frame]}}``, predicted frames outside their clip.
        splits: the splits checked.
    """

    missing_scenarios: dict[str, list[str]] = field(default_factory=dict)
    missing_frames: dict[str, dict[str, list[int]]] = field(default_factory=dict)
    extra_scenarios: dict[str, list[str]] = field(default_factory=dict)
    extra_frames: dict[str, dict[str, list[int]]] = field(default_factory=dict)
    splits: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        """Counts for a results file: ``{"splits", "missing_scenarios", "missing_frames"}`` and the lists."""
        return {
            "splits": self.splits,
            "missing_scenarios": {t: names for t, names in self.missing_scenarios.items()},
            "missing_frames": {
                t: {s: len(f) for s, f in frames.items()} for t, frames in self.missing_frames.items()
            },
        }

    def lines(self) -> list[str]:
        """One readable line per type with something missing (for stderr)."""
        out = []
        for scenario_type in keys.SCENARIO_TYPES:
            names = self.missing_scenarios.get(scenario_type, [])
            frames = self.missing_frames.get(scenario_type, {})
            if names:
                shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
                out.append(
                    f"{scenario_type}: {len(names)} scenario(s) of {'/'.join(self.splits)} not predicted "
                    f"({shown})"
                )
            if frames:
                total = sum(len(f) for f in frames.values())
                out.append(
                    f"{scenario_type}: {total} frame(s) of {len(frames)} predicted scenario(s) not listed"
                )
        return out


def clip_spans(data: str | os.PathLike) -> dict[str, dict[str, ClipSpan]]:
    """``{type: {scenario: ClipSpan}}`` of every clip of a generated dataset (``DIR/clips/{type}/{name}/``).

    Raises:
        FileNotFoundError: ``data`` holds no ``clips/`` directory.
        CorruptClipError: a clip is unreadable (the message names its file).
    """
    root = Path(data) / CLIPS_DIR
    if not root.is_dir():
        raise FileNotFoundError(
            f"{data}: no {CLIPS_DIR}/ directory (is it a dataset directory of data.generate?)"
        )
    spans: dict[str, dict[str, ClipSpan]] = {t: {} for t in keys.SCENARIO_TYPES}
    for directory in sorted(root.glob("*/[!.]*")):
        annotation = load_annotation(directory)
        frames = load_clip(directory)[0].get(keys.CLIP_FRAME)
        spans[annotation.scenario_type][annotation.name] = ClipSpan(
            annotation.split, int(frames[0]), int(frames[-1])
        )
    return spans


def _predicted_splits(
    predictions: PredictionsByType, spans: Mapping[str, Mapping[str, ClipSpan]]
) -> list[str]:
    found = {
        spans[t][s].split for t, scenarios in predictions.items() for s in scenarios if s in spans.get(t, {})
    }
    return sorted(split for split in found if split is not None)


def _what_clip(name: str, spans: Mapping[str, Mapping[str, ClipSpan]]) -> str:
    for scenario_type, clips in spans.items():
        if name in clips:
            return f"a clip of type {scenario_type} in split {clips[name].split}"
    return "no clip of the dataset"


def coverage(
    predictions: PredictionsByType,
    spans: Mapping[str, Mapping[str, ClipSpan]],
    splits: Iterable[str] | None = None,
) -> Coverage:
    """Compare predictions with a dataset's clips (:func:`clip_spans`) of ``splits``.

    Args:
        predictions: ``{type: {scenario: {frame: ...}}}``; a type without a file may be absent.
        spans: the dataset's clips.
        splits: the splits the predictions are for (None: those of the predicted scenarios).
    """
    splits = _predicted_splits(predictions, spans) if splits is None else sorted(set(splits))
    report = Coverage(splits=splits)
    for scenario_type in keys.SCENARIO_TYPES:
        clips = {name: span for name, span in spans.get(scenario_type, {}).items() if span.split in splits}
        predicted = predictions.get(scenario_type, {})
        if missing := sorted(set(clips) - set(predicted)):
            report.missing_scenarios[scenario_type] = missing
        if extra := sorted(set(predicted) - set(clips)):
            report.extra_scenarios[scenario_type] = extra
        for name in sorted(set(predicted) & set(clips)):
            span, frames = clips[name], set(predicted[name])
            if outside := sorted(t for t in frames if not span.first <= t <= span.last):
                report.extra_frames.setdefault(scenario_type, {})[name] = outside
            if skipped := sorted(set(range(span.first, span.last + 1)) - frames):
                report.missing_frames.setdefault(scenario_type, {})[name] = skipped
    return report


def check_coverage(
    predictions: PredictionsByType,
    spans: Mapping[str, Mapping[str, ClipSpan]],
    splits: Iterable[str] | None = None,
) -> Coverage:
    """:func:`coverage`, raising on what would count pairs that do not exist.

    Raises:
        ValueError: a predicted frame lies outside its clip, or a predicted scenario is no clip of its
            type in ``splits`` (the message names the first of them and how many there are).
    """
    report = coverage(predictions, spans, splits)
    for scenario_type, scenarios in report.extra_frames.items():
        name, frames = next(iter(scenarios.items()))
        span = spans[scenario_type][name]
        more = sum(map(len, scenarios.values())) - 1
        raise ValueError(
            f"{scenario_type} scenario {name!r}: frame {frames[0]} is outside its clip's frames "
            f"[{span.first}, {span.last}]{f' (and {more} more such frames)' if more else ''}"
        )
    for scenario_type, names in report.extra_scenarios.items():
        more = f" (and {len(names) - 1} more)" if len(names) > 1 else ""
        raise ValueError(
            f"{scenario_type} scenario {names[0]!r}{more} is {_what_clip(names[0], spans)}: not among "
            f"the {scenario_type} clips of the splits {report.splits}"
        )
    return report


__all__ = ["ClipSpan", "Coverage", "PredictionsByType", "check_coverage", "clip_spans", "coverage"]
