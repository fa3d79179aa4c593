"""How early a method flags the risk actor, against the ego's reaction to it.

A generated clip's annotation keeps the ego's reaction ``[r, b]`` (``extra["reaction"]``) beside its
labelled window ``[a, b]``; with anticipation labels (``generate --lead``) a ≤ r, and the frames
[a, r) are the ones before the ego reacts, where only a method that foresees the risk can flag it.
Per type, :func:`anticipation` reports the risk actor's recall before and during the reaction and
the time of the first flag relative to r (docs/results/benchmark.md, "Anticipation").

Examples:
    >>> phases = {"s": (3, 5, 6, 7)}  # labelled from frame 3, reaction 5..6, risk actor 7
    >>> flags = {"s": {3: {"7": False}, 4: {"7": True}, 5: {"7": True}, 6: {"7": False}}}
    >>> row = clip_anticipation(flags, phases)
    >>> row["pre_reaction_recall"], row["reaction_recall"], row["median_lead_s"]
    (0.5, 0.5, 0.05)
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Mapping
from pathlib import Path

from torchrl_riskworld.data.clip_format import CLIPS_DIR, ClipAnnotation, load_annotation
from torchrl_riskworld.evaluation.metrics import same_actor

#: ``{scenario: (a, r, b, risk id)}``: labelled window [a, b], reaction from r.
Phases = dict[str, tuple[int, int, int, int]]


def reaction_phases(annotations: list[ClipAnnotation]) -> dict[str, Phases]:
    """``{type: Phases}`` of the windowed clips whose annotation records the ego's reaction."""
    out: dict[str, Phases] = {}
    for annotation in annotations:
        reaction = annotation.extra.get("reaction")
        if reaction is None or annotation.behavior_window is None or not annotation.risk_actor_ids:
            continue
        a, b = annotation.behavior_window
        out.setdefault(annotation.scenario_type, {})[annotation.name] = (
            a,
            int(reaction[0]),
            b,
            int(annotation.risk_actor_ids[0]),
        )
    return out


def _flagged(frame_flags: Mapping[str, bool] | None, risk_id: int) -> bool:
    return any(bool(v) and same_actor(k, risk_id) for k, v in (frame_flags or {}).items())


def clip_anticipation(
    predictions: Mapping[str, Mapping[int, Mapping[str, bool]]], phases: Phases, fps: int = 20
) -> dict:
    """Recall of the risk actor over [a, r) and over [r, b], and the first flag's lead on r.

    Args:
        predictions: ``{scenario: {frame: {actor id: flagged}}}`` of one type; a frame or actor
            not listed is not flagged.
        phases: the type's :func:`reaction_phases`.
        fps: frames per second.

    Returns:
        ``reaction_clips`` (scored), ``anticipated`` (clips with a < r), ``pre_reaction_recall`` (None when
        no clip has a < r), ``reaction_recall``, ``flagged_before_reaction`` (share of the
        anticipated clips whose risk actor is flagged at some frame of [a, r)) and
        ``median_lead_s``: over the clips flagged in [a, b], the median of (r - first flag) / fps
        (negative: first flagged after the reaction began; None when no clip is flagged).
    """
    pre = [0, 0]  # flagged, frames
    during = [0, 0]
    early, anticipated, leads = 0, 0, []
    for name, (a, r, b, risk_id) in phases.items():
        frames = predictions.get(name, {})
        flags = [_flagged(frames.get(t), risk_id) for t in range(a, b + 1)]
        before, after = flags[: r - a], flags[r - a :]
        pre[0], pre[1] = pre[0] + sum(before), pre[1] + len(before)
        during[0], during[1] = during[0] + sum(after), during[1] + len(after)
        if before:
            anticipated += 1
            early += any(before)
        if any(flags):
            leads.append((r - (a + flags.index(True))) / fps)
    return {
        "reaction_clips": len(phases),
        "anticipated": anticipated,
        "pre_reaction_recall": pre[0] / pre[1] if pre[1] else None,
        "reaction_recall": during[0] / during[1] if during[1] else None,
        "flagged_before_reaction": early / anticipated if anticipated else None,
        "median_lead_s": statistics.median(leads) if leads else None,
    }


def anticipation(
    predictions: Mapping[str, Mapping],
    data: str | os.PathLike,
    annotations: list[ClipAnnotation] | None = None,
) -> dict[str, dict]:
    """:func:`clip_anticipation` per windowed type of ``predictions`` (``{type: {scenario: frames}}``).

    ``annotations``: the dataset's (default: read from ``data``'s clips; a RiskBench metadata
    directory without clips gives ``{}``).
    """
    if annotations is None:
        root = Path(data) / CLIPS_DIR
        annotations = [load_annotation(d) for d in sorted(root.glob("*/[!.]*"))] if root.is_dir() else []
    phases = reaction_phases(annotations)
    return {
        scenario_type: clip_anticipation(
            predictions[scenario_type],
            {n: p for n, p in phases[scenario_type].items() if n in predictions[scenario_type]},
        )
        for scenario_type in phases
        if predictions.get(scenario_type)
    }
