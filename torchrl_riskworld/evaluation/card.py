"""The evaluation rows of a dataset card: how far distance and present-frame rules get, and a data audit.

:func:`range_card` scores the Range rules per split; :func:`audit_card` checks that no present-frame
rule reproduces the labels (the TTC rule at its val τ, the probe, against the future-aware
reference), how risk actors sit in ids, slots and the camera's view, and the behaviour families.
``python -m torchrl_riskworld.data.generate --stats DIR`` prints both (the one import of
``evaluation`` from ``data``, lazy; docs/data.md).

Examples:
    >>> card = {"test": {"clips": 3, "range5": {"name": "Range (5m)", "f1": 0.4, "fa": 0.0,
    ...                                         "f1_per_type": {}}}}
    >>> print(format_range_card(card).splitlines()[2])
    | test | 3 | 40.0 | 0.0 |
"""

from __future__ import annotations

import os
import statistics
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.evaluation.baselines import (
    BASELINES,
    predict,
    reported_splits,
    score,
    split_loader,
)
from torchrl_riskworld.evaluation.clip_scoring import TEST_SPLITS, LoadedClip, pair_targets, predictions_of
from torchrl_riskworld.evaluation.family_scores import decision_span, split_by_family, within_spans
from torchrl_riskworld.evaluation.metrics import ID_MODULUS
from torchrl_riskworld.evaluation.probe import HISTORY_FRAMES, PresentFrameProbe
from torchrl_riskworld.evaluation.reaction_reference import ReactionReference
from torchrl_riskworld.evaluation.rules import FutureReference, TTCRule
from torchrl_riskworld.geometry import distance

#: The distance rules of the card (keys of ``BASELINES``).
RANGE_METHODS = ("range5", "range10")
SPLITS = ("train", "val", *TEST_SPLITS)


def range_card(
    dataset_dir: str | os.PathLike,
    *,
    splits: Sequence[str] = SPLITS,
    methods: Sequence[str] = RANGE_METHODS,
) -> dict:
    """All-F1 and false-alarm rate of the Range rules on every split of a dataset.

    Args:
        dataset_dir: a generated or converted dataset (``clips/`` and RiskBench metadata).
        splits: the splits to score; a split without clips is left out of the result.
        methods: keys of :data:`~torchrl_riskworld.evaluation.baselines.BASELINES`.

    Returns:
        ``{split: {"clips": count, method: {"name", "f1", "fa", "f1_per_type"}}}``: ``f1`` pools
        the four types like RiskBench's "All" column; ``fa`` is the non-interactive false-alarm
        rate (None when the split has no non-interactive clip); rates are fractions in [0, 1].

    Raises:
        FileNotFoundError: no clips or no metadata file in ``dataset_dir``.
        KeyError: an unknown method.
    """
    card: dict = {}
    for split in splits:
        row: dict = {}
        for method in methods:
            baseline = BASELINES[method]
            predictions = predict(baseline, dataset_dir, split)
            clips = sum(len(scenarios) for scenarios in predictions.values())
            if not clips:
                break
            metrics = score(predictions, dataset_dir)
            row["clips"] = clips
            row[method] = {
                "name": baseline.name,
                "f1": metrics["all"]["f1"],
                "fa": metrics.get("non-interactive", {}).get("FA"),
                "f1_per_type": {t: m["f1"] for t, m in metrics.items() if t != "all"},
            }
        if row:
            card[split] = row
    return card


def _percent(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def format_range_card(card: Mapping[str, Mapping]) -> str:
    """A markdown table of :func:`range_card`: one row per split, F1 and FA [%] per method."""
    methods = [key for row in card.values() for key in row if key != "clips"]
    methods = list(dict.fromkeys(methods))
    names = {m: next(row[m]["name"] for row in card.values() if m in row) for m in methods}
    header = ["split", "clips"] + [f"{names[m]} {what}" for m in methods for what in ("F1", "FA")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for split, row in card.items():
        cells = [split, str(row["clips"])]
        for method in methods:
            metrics = row.get(method, {})
            cells += [_percent(metrics.get("f1")), _percent(metrics.get("fa"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- the data audit --------------------------------------------------------------------------------


def _clip_facts(clip, annotation, perception: str) -> dict:
    # One clip's risk-actor facts: id and slot, and per frame of its window whether it is present,
    # perceived, and the nearest perceived actor.
    facts = {"family": annotation.extra.get("family", "unknown")}
    ids = clip.get(keys.CLIP_ACTOR_ID)[0]
    if not annotation.risk_actor_ids:
        return facts
    risk = annotation.risk_actor_ids[0]
    slots = torch.nonzero((ids % ID_MODULUS) == risk % ID_MODULUS).flatten().tolist()
    facts |= {
        "risk_id": risk,
        "smallest_id": bool(ids.numel()) and risk == int(ids.min()),
        "slot0": slots[:1] == [0],
    }
    if not slots:
        return facts
    slot = slots[0]
    mask, xy, _ = perceived(clip, perception)
    window = pair_targets(clip, annotation)[:, slot]  # [T]: frames in the risk actor's window
    present = window & clip.get(keys.CLIP_ACTOR_PRESENT)[:, slot]
    listed = window & mask[:, slot]  # the positive pairs RiskBench scores
    gap = distance(xy.float(), clip.get(keys.CLIP_EGO_XY).float().unsqueeze(1)).masked_fill(
        ~mask, float("inf")
    )
    nearest = listed & (gap.argmin(dim=1) == slot)
    return facts | {
        "window_present": int(present.sum()),
        "window_perceived": int((present & mask[:, slot]).sum()),
        "positive_pairs": int(listed.sum()),
        "nearest": int(nearest.sum()),
    }


def _share(part: int, whole: int) -> float | None:
    return part / whole if whole else None


def risk_actor_statistics(clips: list[LoadedClip], perception: str = "camera") -> dict:
    """Risk-actor facts of a group of clips (one type and split).

    Returns:
        ``{"clips", "families": {family: clips}, "risk_clips", "smallest_id", "slot0", "risk_id":
        {"min", "median", "max"} | None, "positive_pairs", "nearest", "window_present", "perceived"}``:
        ``smallest_id`` / ``slot0``: shares of the clips with a risk actor whose risk actor has the
        clip's smallest actor id / sits in slot 0; ``nearest``: share of the positive (frame, risk
        actor) pairs in which it is the nearest perceived actor; ``perceived``: share of the frames
        of its window in which it is present (ground truth) that the camera perceives it in.
    """
    facts = [_clip_facts(clip, annotation, perception) for clip, annotation in clips]
    risky = [f for f in facts if "risk_id" in f]
    total = defaultdict(int)
    for f in risky:
        for name in ("window_present", "window_perceived", "positive_pairs", "nearest"):
            total[name] += f.get(name, 0)
    ids = [f["risk_id"] for f in risky]
    return {
        "clips": len(facts),
        "families": dict(sorted(Counter(f["family"] for f in facts).items())),
        "risk_clips": len(risky),
        "smallest_id": _share(sum(f["smallest_id"] for f in risky), len(risky)),
        "slot0": _share(sum(f["slot0"] for f in risky), len(risky)),
        "risk_id": {"min": min(ids), "median": statistics.median(ids), "max": max(ids)} if ids else None,
        "positive_pairs": total["positive_pairs"],
        "nearest": _share(total["nearest"], total["positive_pairs"]),
        "window_present": total["window_present"],
        "perceived": _share(total["window_perceived"], total["window_present"]),
    }


#: The audit's rows (keys of ``baselines.METHODS``), in the headroom table's order.
AUDIT_METHODS = ("reaction_future", "future", "ttc", "probe", "history_probe")


def _fit_audit_methods(clips, dataset_dir, perception: str) -> tuple[dict, str | None]:
    # The TTC rule, the two references and (with scikit-learn) the probes, fitted on train / val.
    methods = {
        "ttc": TTCRule.fit(clips, dataset_dir, perception=perception),
        "future": FutureReference.fit(clips, dataset_dir, perception=perception),
        "reaction_future": ReactionReference.fit(clips, dataset_dir, perception=perception),
    }
    try:
        methods["probe"] = PresentFrameProbe.fit(clips, dataset_dir, perception=perception)
        methods["history_probe"] = PresentFrameProbe.fit_history(clips, dataset_dir, perception=perception)
    except ImportError as error:
        return methods, str(error)
    return methods, None


def family_headroom(predictions: dict[str, dict], clips: Sequence[LoadedClip], dataset_dir) -> dict:
    """Per look-alike family, each method's All-F1 over all frames and over the decision spans.

    Args:
        predictions: ``{method key: {type: {scenario: frames}}}`` on ``clips``.

    Returns:
        ``{family: {"all_frames": {key: f1}, "decision_span": {key: f1 or None}}}`` (None where the family's
        spans hold no positive frame: a set whose labels open at the reaction, ``--lead 0``); ``{}`` when
        ``clips`` are not look-alike clips that record their decision span.
    """
    spans = {annotation.name: decision_span(annotation) for _, annotation in clips}
    if not spans or any(span is None for span in spans.values()):
        return {}
    families = {annotation.name: str(annotation.extra.get("family")) for _, annotation in clips}
    out: dict = {}
    for key, method_predictions in predictions.items():
        parts = split_by_family(method_predictions, families)
        for family, part in sorted(parts.items()):
            row = out.setdefault(family, {"all_frames": {}, "decision_span": {}})
            row["all_frames"][key] = score(part, dataset_dir)["all"]["f1"]
            span = score(within_spans(part, spans), dataset_dir)["all"]
            # None where the spans hold no positive frame (a set labelled at the reaction, --lead 0): no F1.
            row["decision_span"][key] = span["f1"] if span["TP"] + span["FN"] else None
    return out


def decision_placement(clips: Sequence[LoadedClip], history_frames: int = HISTORY_FRAMES) -> dict:
    """Where t_d sits in each look-alike family's clips, per branch: the check that a clip's frame number
    does not tell the branch (the two branches' clips must place t_d alike).

    Returns:
        ``{family: {branch: {"clips", "min", "median", "max", "truncated"}}}``: t_d's clip frame (from 1)
        and the share of clips that hold fewer than ``history_frames`` frames up to it (a history window
        cut short there); ``{}`` on clips that record no decision frame.
    """
    frames: dict = defaultdict(lambda: defaultdict(list))
    for _, annotation in clips:
        if "decision_frame" in annotation.extra:
            family, branch = str(annotation.extra.get("family")), str(annotation.extra.get("branch"))
            frames[family][branch].append(int(annotation.extra["decision_frame"]))
    return {
        family: {
            branch: {
                "clips": len(f),
                "min": min(f),
                "median": statistics.median(f),
                "max": max(f),
                "truncated": _share(sum(frame < history_frames for frame in f), len(f)),
            }
            for branch, f in sorted(by_branch.items())
        }
        for family, by_branch in sorted(frames.items())
    }


def _ttc_rows(metrics: dict) -> dict:
    # Per type: the positive pairs and the share of them the TTC rule flags, and its precision.
    rows = {}
    for scenario_type in keys.SCENARIO_TYPES[:3]:
        m = metrics.get(scenario_type)
        if m is not None:
            positives = m["TP"] + m["FN"]
            rows[scenario_type] = {
                "positive_pairs": positives,
                "reproduced": _share(m["TP"], positives),
                "precision": _share(m["TP"], m["TP"] + m["FP"]),
            }
    return rows


def audit_card(
    dataset_dir: str | os.PathLike, *, perception: str = "camera", splits: Sequence[str] = SPLITS
) -> dict:
    """The data audit of a dataset: do present-frame rules reproduce its labels, and how do risk actors sit?

    The TTC rule (τ chosen on val), the present-frame and history probes (trained on train, η on val;
    left out without scikit-learn) and the two references that read the logged future (the reaction
    reference and the box-gap one, chosen on val) are scored on every
    split of ``splits`` that has clips; on a look-alike set also per family, over every frame and over
    the decision spans (:func:`family_headroom`).

    Returns:
        ``{"perception", "parameters": {method: chosen}, "probe_missing": reason | None, "splits":
        {split: {"all_f1": {key: f1 or None for key in AUDIT_METHODS}, "ttc": {type: {"positive_pairs",
        "reproduced", "precision"}}, "types": {type: risk_actor_statistics}, "families":
        family_headroom, "decision_frames": decision_placement}}}``; rates are fractions.

    Raises:
        FileNotFoundError: no clips or no metadata. ValueError: no clip in train or val.
    """
    clips = split_loader(dataset_dir)
    methods, probe_missing = _fit_audit_methods(clips, dataset_dir, perception)
    card = {
        "perception": perception,
        "parameters": {k: m.parameters for k, m in methods.items()},
        "probe_missing": probe_missing,
        "splits": {},
    }
    for split in reported_splits(clips, splits):
        predictions = {key: predictions_of(method, clips(split)) for key, method in methods.items()}
        by_key = {key: score(p, dataset_dir) for key, p in predictions.items()}
        by_type = defaultdict(list)
        for clip, annotation in clips(split):
            by_type[annotation.scenario_type].append((clip, annotation))
        card["splits"][split] = {
            "all_f1": {key: by_key[key]["all"]["f1"] if key in by_key else None for key in AUDIT_METHODS},
            "ttc": _ttc_rows(by_key["ttc"]),
            "types": {
                t: risk_actor_statistics(by_type[t], perception) for t in keys.SCENARIO_TYPES if by_type[t]
            },
            "families": family_headroom(predictions, clips(split), dataset_dir),
            "decision_frames": decision_placement(clips(split)),
        }
    return card


def _table(header: list[str], rows: list[list[str]]) -> str:
    return "\n".join(
        ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        + ["| " + " | ".join(row) + " |" for row in rows]
    )


#: Column headers of the headroom tables, one per :data:`AUDIT_METHODS` key.
_AUDIT_LABELS = [
    "Reaction reference",
    "Future-aware reference",
    "TTC rule",
    "Present-frame probe",
    "History probe",
]

#: Column headers of the audit's risk-actor table.
_ACTOR_COLUMNS = [
    "type",
    "split",
    "clips",
    "smallest id",
    "slot 0",
    "risk id min / median / max",
    "nearest perceived",
    "perceived in window",
]


def _actor_rows(splits: Mapping) -> tuple[list[list[str]], list[list[str]]]:
    # The risk-actor rows (types with a risk actor) and the behaviour-family rows (every type).
    actors, families = [], []
    for split, entry in splits.items():
        for t, row in entry["types"].items():
            families.append([t, split, ", ".join(f"{name} {n}" for name, n in row["families"].items())])
            if not row["risk_clips"]:
                continue
            ids = row["risk_id"]
            span = "-" if ids is None else f"{ids['min']} / {ids['median']:g} / {ids['max']}"
            shares = [_percent(row[name]) for name in ("smallest_id", "slot0")]
            actors.append(
                [
                    t,
                    split,
                    str(row["risk_clips"]),
                    *shares,
                    span,
                    _percent(row["nearest"]),
                    _percent(row["perceived"]),
                ]
            )
    return actors, families


def format_audit_card(card: Mapping) -> str:
    """Markdown tables of :func:`audit_card`: the TTC rule against the labels, the headroom, risk actors,
    families.

    Examples:
        >>> types = {"collision": {"clips": 1, "families": {"unknown": 1}, "risk_clips": 1,
        ...     "smallest_id": 1.0,
        ...          "slot0": 0.0, "risk_id": {"min": 7, "median": 7, "max": 7}, "positive_pairs": 4,
        ...          "nearest": 0.5, "window_present": 4, "perceived": 1.0}}
        >>> split = {"all_f1": {"ttc": 0.2, "future": 0.9, "probe": None}, "types": types,
        ...          "ttc": {"collision": {"positive_pairs": 4, "reproduced": 0.25, "precision": 1.0}}}
        >>> card = {"parameters": {"ttc": {"tau": 2.0}}, "probe_missing": None, "splits": {"test": split}}
        >>> print(format_audit_card(card).splitlines()[4])
        | collision | test | 4 | 25.0 | 100.0 |
    """
    splits = card["splits"]
    ttc = [
        [t, split, str(row["positive_pairs"]), _percent(row["reproduced"]), _percent(row["precision"])]
        for split, entry in splits.items()
        for t, row in entry["ttc"].items()
    ]
    headroom = [
        [split, *(_percent(e["all_f1"].get(key)) for key in AUDIT_METHODS)] for split, e in splits.items()
    ]
    family_rows = [
        [split, family, frames, *(_percent(row[frames].get(key)) for key in AUDIT_METHODS)]
        for split, e in splits.items()
        for family, row in e.get("families", {}).items()
        for frames in ("all_frames", "decision_span")
    ]
    placement = [
        [
            split,
            family,
            branch,
            str(f["clips"]),
            f"{f['min']} / {f['median']:g} / {f['max']}",
            _percent(f["truncated"]),
        ]
        for split, e in splits.items()
        for family, by_branch in e.get("decision_frames", {}).items()
        for branch, f in by_branch.items()
    ]
    actors, families = _actor_rows(splits)
    parts = [
        f"TTC rule at τ = {card['parameters']['ttc'].get('tau'):g} s (chosen on val) against the labels: the "
        "share "
        "of positive (frame, risk actor) pairs it flags [%]:",
        "",
        _table(["type", "split", "positive pairs", "reproduced by the TTC rule", "TTC rule precision"], ttc),
        "",
        "Headroom, All-F1 [%] (the reference reads the logged future, the others frame t only; parameters "
        "chosen "
        "on val, the probe trained on train):",
        "",
        _table(["split", *_AUDIT_LABELS], headroom),
        "",
        "Risk actors: ids and slots (shares of clips), nearest perceived actor (share of positive pairs), "
        "perceived by the camera (share of window frames with the actor present) [%]:",
        "",
        _table(_ACTOR_COLUMNS, actors),
        "",
        "Behaviour families (clips):",
        "",
        _table(["type", "split", "families"], families),
    ]
    if family_rows:
        parts += [
            "",
            "Look-alike families, All-F1 [%] over every frame and over the decision spans (from t_d to the "
            "cue's end, before the ego reacts; '-' where the spans hold no positive frame, as in a set "
            "labelled at the reaction, --lead 0):",
            "",
            _table(["split", "family", "frames", *_AUDIT_LABELS], family_rows),
        ]
    if placement:
        parts += [
            "",
            "Where t_d sits in the clips (both branches should place it alike): its clip frame, and the "
            f"share of clips holding fewer than {HISTORY_FRAMES} frames up to it (a history cut short) [%]:",
            "",
            _table(
                ["split", "family", "branch", "clips", "t_d frame min / median / max", "truncated"], placement
            ),
        ]
    if card.get("probe_missing"):
        parts += ["", f"Probe left out: {card['probe_missing']}"]
    return "\n".join(parts)
