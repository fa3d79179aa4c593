"""RiskBench metrics, computed the way the benchmark computes them (DESIGN §6; docs/metrics.md).

Predictions are per frame and per actor, one JSON file per scenario type::

    {scenario_key: {frame_str: {actor_id_str: bool}}}

Ground truth comes from a RiskBench metadata directory: ``GT_risk/{type}.json``
(``{scenario_key: [id_str, ...]}``, ``[null]`` for non-interactive),
``GT_critical_point/{type}.json`` (``{scenario_key: frame}``) and, for interactive and obstacle,
``behavior/{type}.json`` (``{basic: {variant: [start, end]}}``, see :func:`split_scenario_key`).

A (frame, actor) pair has positive truth when the actor is the scenario's *first* ``GT_risk`` id
(compared modulo 65536, :func:`same_actor`) and the frame lies inside the type's window: the
inclusive behaviour window for interactive and obstacle, the whole clip for collision, never for
non-interactive. Flagged positive pairs are TP, unflagged ones FN; flagged other pairs are FP,
unflagged ones TN. Counts are pooled over every pair of every scenario of a type (micro), and
"all" pools the confusion counts of the types evaluated. The per-type summary also holds PIC
(an F1 that weighs frames near the critical frame most), FA (the false-alarm rate, non-interactive
only) and the consistency over the last 1, 2 and 3 s before the critical frame.

Rates are fractions in [0, 1] (RiskBench prints them as percentages with two decimals); PIC is
the raw value (RiskBench prints one decimal).

Predictions are read strictly: a flag is a JSON boolean (``true``/``false``; ``0.01``, ``"false"``, ``NaN``
or ``1`` are refused, naming scenario, frame and actor), frame keys are decimal integers, and a key
listed twice, or two frame keys that are one number (``"1"`` and ``"0001"``), or two actor ids that are
one number, are an error rather than letting the later entry win.

Command line::

    python -m torchrl_riskworld.evaluation.metrics --predictions DIR --metadata DIR [--out FILE]
    python -m torchrl_riskworld.evaluation.metrics --predictions DIR --data DIR [--split S ...]

``--data`` (a generated dataset, also the default ``--metadata``) checks the predictions against its
clips (:mod:`~torchrl_riskworld.evaluation.coverage`): a frame outside its clip is an error, and the
scenarios and frames of the split(s) that the predictions skip are reported on stderr and under
``"coverage"`` in the output.

The module also has the horizon-wise Brier score of a temporal risk curve and its persistence
baseline (pure torch).

Examples:
    >>> precision_recall_f1(tp=3, fp=1, fn=1)  # doctest: +ELLIPSIS
    (0.74999..., 0.74999..., 0.74999...)
    >>> same_actor("70000", 4464), same_actor("4464", 70000), same_actor("4465", 4464)
    (True, True, False)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchrl_riskworld.cli import option, parse_dataclass, run_main
from torchrl_riskworld.data.atomic import write_text_atomic
from torchrl_riskworld.data.clip import SPLITS
from torchrl_riskworld.evaluation.coverage import check_coverage, clip_spans
from torchrl_riskworld.keys import SCENARIO_TYPES

__all__ = [
    "CONSISTENCY_SECONDS",
    "EPS",
    "FPS",
    "ID_MODULUS",
    "MetricsArgs",
    "PIC_LOG_EPS",
    "ScenarioTruth",
    "brier_score",
    "evaluate_directory",
    "evaluate_type",
    "load_json",
    "load_metadata",
    "load_predictions",
    "main",
    "persistence_forecast",
    "precision_recall_f1",
    "run_metrics",
    "same_actor",
    "split_scenario_key",
]

#: Actor ids are 16-bit instance ids in RiskBench: compared modulo this value.
ID_MODULUS = 65536
#: The guard RiskBench adds to every denominator of recall, precision, F1 and accuracy.
EPS = 1e-5
#: The guard inside PIC's logarithm.
PIC_LOG_EPS = 1e-8
#: RiskBench frame rate [frames / s].
FPS = 20
#: The horizons of the consistency metric [s].
CONSISTENCY_SECONDS = (1, 2, 3)

#: Types whose risk actor is positive over its behaviour window (needs ``behavior/{type}.json``).
_WINDOWED = ("interactive", "obstacle")
#: Types whose risk actor is positive over the whole clip.
_WHOLE_CLIP = ("collision",)
#: The type without a risk actor; the only one with a false-alarm rate and without PIC.
_NON_INTERACTIVE = "non-interactive"


@dataclass(frozen=True)
class ScenarioTruth:
    """The ground truth of one scenario, as the metrics read it.

    Attributes:
        risk_key: the first ``GT_risk`` id exactly as written (consistency looks this key up);
            None for non-interactive scenarios.
        risk_id: ``int(risk_key)``, matched modulo 65536 by :func:`same_actor`; None when there is
            no risk actor.
        window: inclusive [start, end] frames in which the risk actor is positive; None means the
            whole clip (collision) when there is a risk actor.
        critical_frame: T, the ``GT_critical_point`` frame; None for non-interactive scenarios.
    """

    risk_key: str | None
    risk_id: int | None
    window: tuple[int, int] | None
    critical_frame: int | None

    def positive(self, frame: int, actor_id: str | int) -> bool:
        """Whether the pair (frame, actor) has positive truth.

        Examples:
            >>> truth = ScenarioTruth("7", 7, (10, 20), 15)
            >>> truth.positive(10, "7"), truth.positive(21, "7"), truth.positive(15, "8")
            (True, False, False)
        """
        if self.risk_id is None or not same_actor(actor_id, self.risk_id):
            return False
        return self.window is None or self.window[0] <= frame <= self.window[1]


# --- small rules --------------------------------------------------------------------------------


def split_scenario_key(key: str) -> tuple[str, str]:
    """Split a scenario key ``<basic>_<Weather>_<density>_`` into (basic, variant).

    The variant is the last three ``_``-separated parts (the key ends with ``_``, so the last
    part is empty); the basic scenario is the rest.

    Examples:
        >>> split_scenario_key("10_i-1_1_c_f_f_1_rl_ClearSunset_low_")
        ('10_i-1_1_c_f_f_1_rl', 'ClearSunset_low_')
    """
    parts = key.split("_")
    return "_".join(parts[:-3]), "_".join(parts[-3:])


def same_actor(actor_id: str | int, risk_id: int) -> bool:
    """RiskBench's id rule: ``int(actor_id) % 65536`` or that plus 65536 equals ``risk_id``.

    Note that, as in RiskBench, a risk id ≥ 131072 matches no actor, not even itself.

    Examples:
        >>> same_actor("131073", 65537), same_actor(131072, 131072)
        (True, False)
    """
    reduced = int(actor_id) % ID_MODULUS
    return reduced == risk_id or reduced + ID_MODULUS == risk_id


def precision_recall_f1(tp: int, fp: int, fn: int) -> tuple[float, float, float]:
    """Precision TP/(TP+FP+ε), recall TP/(TP+FN+ε) and F1 2PR/(P+R+ε), ε = 1e-5, as RiskBench.

    Examples:
        >>> precision_recall_f1(0, 0, 0)
        (0.0, 0.0, 0.0)
    """
    precision = tp / (tp + fp + EPS)
    recall = tp / (tp + fn + EPS)
    return precision, recall, 2 * precision * recall / (precision + recall + EPS)


# --- loading ----------------------------------------------------------------------------------


def load_json(path: str | os.PathLike) -> Any:
    """Read a JSON file.

    Raises:
        FileNotFoundError: the file does not exist (the message names it).
        ValueError: the file is not valid JSON (the message names it).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with path.open(encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc


def _load_mapping(path: Path) -> dict:
    data = load_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


def _check_type(scenario_type: str) -> None:
    if scenario_type not in SCENARIO_TYPES:
        raise ValueError(f"unknown scenario type {scenario_type!r}; expected one of {SCENARIO_TYPES}")


def load_metadata(metadata_dir: str | os.PathLike, scenario_type: str) -> dict[str, ScenarioTruth]:
    """Read the ground truth of one scenario type from a RiskBench metadata directory.

    Files read: ``GT_risk/{type}.json`` (every type), ``GT_critical_point/{type}.json`` (every
    type but non-interactive) and ``behavior/{type}.json`` (interactive and obstacle). Only the
    first ``GT_risk`` id counts (obstacle scenarios list up to six).

    Args:
        metadata_dir: the directory holding ``GT_risk/``, ``GT_critical_point/`` and ``behavior/``.
        scenario_type: one of :data:`torchrl_riskworld.keys.SCENARIO_TYPES`.

    Returns:
        ``{scenario_key: ScenarioTruth}`` for every scenario of ``GT_risk``. A scenario whose
        critical frame or behaviour window is missing is left out (evaluating a prediction for it
        then raises ``ValueError``).

    Raises:
        FileNotFoundError: a needed metadata file (or the directory) is missing.
        ValueError: a file is not valid JSON or does not have the expected structure.
    """
    _check_type(scenario_type)
    root = Path(metadata_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"no such metadata directory: {root}")
    risk_path = root / "GT_risk" / f"{scenario_type}.json"
    risks = _load_mapping(risk_path)
    critical: dict = {}
    critical_path = root / "GT_critical_point" / f"{scenario_type}.json"
    if scenario_type != _NON_INTERACTIVE:
        critical = _load_mapping(critical_path)
    behavior: dict = {}
    behavior_path = root / "behavior" / f"{scenario_type}.json"
    if scenario_type in _WINDOWED:
        behavior = _load_mapping(behavior_path)

    truths = {}
    for key, ids in risks.items():
        if not isinstance(ids, list):
            raise ValueError(f"{risk_path}: {key!r} should map to a list of ids, got {ids!r}")
        first = ids[0] if ids else None
        if scenario_type == _NON_INTERACTIVE:
            truths[key] = ScenarioTruth(None, None, None, None)
            continue
        risk_id = None
        if first is not None:
            try:
                risk_id = int(first)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{risk_path}: {key!r} has a non-integer risk id {first!r}") from exc
        if key not in critical:
            continue
        frame = critical[key]
        if isinstance(frame, bool) or not isinstance(frame, int):
            raise ValueError(f"{critical_path}: {key!r} should map to an integer frame, got {frame!r}")
        window = None
        if scenario_type in _WINDOWED:
            basic, variant = split_scenario_key(key)
            variants = behavior.get(basic)
            span = variants.get(variant) if isinstance(variants, dict) else None
            if span is None:
                continue
            if not (isinstance(span, list) and len(span) == 2 and all(isinstance(v, int) for v in span)):
                raise ValueError(
                    f"{behavior_path}: {basic!r}/{variant!r} should be [start, end], got {span!r}"
                )
            window = (span[0], span[1])
        truths[key] = ScenarioTruth(None if first is None else str(first), risk_id, window, frame)
    return truths


class _Pairs(list):
    """A JSON object as read from a predictions file: its (key, value) pairs in file order, repeats kept."""


def _items(value: Any) -> list[tuple[Any, Any]] | None:
    # The entries of a JSON object (a _Pairs) or of a mapping given in memory; None for anything else.
    if isinstance(value, _Pairs):
        return list(value)
    return list(value.items()) if isinstance(value, Mapping) else None


def load_predictions(path: str | os.PathLike) -> dict[str, dict[int, dict[str, bool]]]:
    """Read a predictions file ``{scenario: {frame_str: {actor_id_str: bool}}}``, strictly.

    Frame keys become ints (padded or not); actor keys stay strings.

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: not valid JSON, not of the expected nesting, a flag that is not a JSON boolean, or a
            key given twice (also after normalisation: frames ``"1"`` and ``"0001"``); the message names
            the file, and the scenario, frame and actor where it applies.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with path.open(encoding="utf-8") as f:
            raw = json.load(f, object_pairs_hook=_Pairs)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc
    if not isinstance(raw, _Pairs):
        raise ValueError(f"{path}: expected a JSON object at the top level, got {type(raw).__name__}")
    return _normalise_predictions(raw, str(path))


_DECIMAL = re.compile(r"[0-9]+")


def _frame_number(frame: object) -> int | None:
    # "12", "0012" or 12; None for anything else ("1.0", " 1", "-1", True, 1.5)
    if isinstance(frame, str):
        return int(frame) if _DECIMAL.fullmatch(frame) else None
    return frame if isinstance(frame, int) and not isinstance(frame, bool) and frame >= 0 else None


def _actor_number(actor: object) -> int | None:
    if isinstance(actor, bool):
        return None
    try:
        return int(actor)
    except (TypeError, ValueError):
        return None


def _normalise_predictions(raw: Mapping | _Pairs, source: str) -> dict[str, dict[int, dict[str, bool]]]:
    out: dict[str, dict[int, dict[str, bool]]] = {}
    for scenario, frames in _items(raw):
        entries = _items(frames)
        if entries is None:
            raise ValueError(f"{source}: scenario {scenario!r} should map frames to {{actor: bool}}")
        if scenario in out:
            raise ValueError(f"{source}: scenario {scenario!r} is listed twice")
        out[scenario] = _normalise_frames(entries, f"{source}: scenario {scenario!r}")
    return out


def _normalise_frames(entries: list[tuple[Any, Any]], where: str) -> dict[int, dict[str, bool]]:
    parsed: dict[int, dict[str, bool]] = {}
    spelled: dict[int, object] = {}
    for frame, actors in entries:
        t = _frame_number(frame)
        if t is None:
            raise ValueError(f"{where} has a frame key {frame!r} that is not a non-negative decimal integer")
        if t in parsed:
            raise ValueError(f"{where} lists frame {t} twice (as {spelled[t]!r} and {frame!r})")
        pairs = _items(actors)
        if pairs is None:
            raise ValueError(f"{where}, frame {frame!r} should map actors to bools")
        flags: dict[str, bool] = {}
        numbers: dict[int, object] = {}
        for actor, flag in pairs:
            number = _actor_number(actor)
            if number is None:
                raise ValueError(f"{where} has a non-integer actor id {actor!r}")
            if number in numbers:
                raise ValueError(f"{where}, frame {frame!r} lists actor {number} twice (as {numbers[number]!r} "
                                 f"and {actor!r})")  # fmt: skip
            if not isinstance(flag, bool):
                raise ValueError(f"{where}, frame {frame!r}, actor {actor!r}: the flag {flag!r} is not a JSON "
                                 "boolean (true or false)")  # fmt: skip
            numbers[number] = actor
            flags[str(actor)] = flag
        parsed[t], spelled[t] = flags, frame
    return parsed


# --- metrics ----------------------------------------------------------------------------------


def _scenario_pic(frames: Mapping[int, Mapping[str, bool]], truth: ScenarioTruth) -> float:
    """Σ_{t ≤ T} −exp(−(T − t)) log(F1_t + 1e-8) over the frames that list at least one actor."""
    total = 0.0
    horizon = truth.critical_frame
    for t, actors in frames.items():
        if not actors or t > horizon:
            continue
        tp = fp = fn = 0
        for actor, flagged in actors.items():
            if truth.positive(t, actor):
                tp += flagged
                fn += not flagged
            else:
                fp += flagged
        f1 = precision_recall_f1(tp, fp, fn)[2]
        total -= math.exp(-(horizon - t)) * math.log(f1 + PIC_LOG_EPS)
    return total


def _scenario_consistent(
    frames: Mapping[int, Mapping[str, bool]], truth: ScenarioTruth, seconds: int
) -> bool:
    """No ``False`` for the exact risk key in frames T − 20·s + 1 .. T (missing entries allowed)."""
    horizon = truth.critical_frame
    for t in range(horizon - FPS * seconds + 1, horizon + 1):
        if frames.get(t, {}).get(truth.risk_key, True) is False:
            return False
    return True


def evaluate_type(
    predictions: Mapping | str | os.PathLike,
    scenario_type: str,
    metadata: Mapping[str, ScenarioTruth] | str | os.PathLike,
) -> dict[str, Any]:
    """Every RiskBench metric of one scenario type.

    Args:
        predictions: ``{scenario: {frame: {actor_id: bool}}}`` (frame keys str or int), or the path
            of such a JSON file.
        scenario_type: one of :data:`torchrl_riskworld.keys.SCENARIO_TYPES`.
        metadata: the output of :func:`load_metadata` for this type, or a metadata directory.

    Returns:
        A dict with ``TP``, ``FP``, ``FN``, ``TN`` (ints), ``precision``, ``recall``, ``f1``,
        ``accuracy`` (fractions), ``PIC`` (None for non-interactive and for an empty prediction
        set), ``FA`` (non-interactive only) and ``consistency_1s``/``2s``/``3s`` (fractions; None
        for non-interactive).

        - accuracy = (TP + TN) / (TP + TN + FP + FN + 1e-5).
        - PIC = (1/#scenarios) Σ_s Σ_{t ≤ T_s} −exp(−(T_s − t)) log(F1_t + 1e-8) over the frames
          that list at least one actor; F1_t uses that frame's pairs and the 1e-5 guards.
        - FA = (#frames listing ≥ 1 actor with any actor flagged) / (#frames listing ≥ 1 actor),
          0 when there is no such frame.
        - consistency_k = (1 + #consistent scenarios) / (1 + #scenarios), a scenario being
          consistent when no frame T − 20k + 1 .. T flags its exact risk id ``False``.

    Raises:
        ValueError: a predicted scenario is absent from the metadata (the message names it), an
            unknown type, or malformed predictions.
        FileNotFoundError: a path given does not exist.

    Examples:
        >>> truth = {"s": ScenarioTruth("7", 7, None, 2)}  # collision: positive over the whole clip
        >>> out = evaluate_type({"s": {"1": {"7": True, "8": False}, "2": {"7": False}}}, "collision", truth)
        >>> out["TP"], out["FN"], out["FP"], out["TN"]
        (1, 1, 0, 1)
    """
    _check_type(scenario_type)
    if isinstance(predictions, str | os.PathLike):
        predictions = load_predictions(predictions)
    else:
        predictions = _normalise_predictions(predictions, "predictions")
    if isinstance(metadata, str | os.PathLike):
        metadata = load_metadata(metadata, scenario_type)
    missing = [s for s in predictions if s not in metadata]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise ValueError(
            f"scenario {missing[0]!r}{more} of the {scenario_type} predictions is not in the {scenario_type} "
            "metadata (GT_risk, GT_critical_point or behavior)"
        )

    non_interactive = scenario_type == _NON_INTERACTIVE
    tp = fp = fn = tn = 0
    listed_frames = alarm_frames = 0
    pic_sum = 0.0
    consistent = dict.fromkeys(CONSISTENCY_SECONDS, 1)  # RiskBench's counters start at 1/1
    for scenario, frames in predictions.items():
        truth = metadata[scenario]
        for t, actors in frames.items():
            for actor, flagged in actors.items():
                if truth.positive(t, actor):
                    tp += flagged
                    fn += not flagged
                else:
                    fp += flagged
                    tn += not flagged
            if actors:
                listed_frames += 1
                alarm_frames += any(actors.values())
        if not non_interactive:
            pic_sum += _scenario_pic(frames, truth)
            for seconds in CONSISTENCY_SECONDS:
                consistent[seconds] += _scenario_consistent(frames, truth, seconds)

    precision, recall, f1 = precision_recall_f1(tp, fp, fn)
    n = len(predictions)
    out: dict[str, Any] = {
        "TP": tp,
        "FP": fp,
        "FN": fn,
        "TN": tn,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "accuracy": (tp + tn) / (tp + tn + fp + fn + EPS),
        "PIC": None if non_interactive or n == 0 else pic_sum / n,
    }
    if non_interactive:
        out["FA"] = alarm_frames / listed_frames if listed_frames else 0.0
    for seconds in CONSISTENCY_SECONDS:
        out[f"consistency_{seconds}s"] = None if non_interactive else consistent[seconds] / (n + 1)
    return out


def evaluate_directory(predictions_dir: str | os.PathLike, metadata_dir: str | os.PathLike) -> dict[str, Any]:
    """Evaluate every ``{type}.json`` present in a predictions directory.

    Args:
        predictions_dir: holds any of ``interactive.json``, ``collision.json``, ``obstacle.json``,
            ``non-interactive.json``.
        metadata_dir: a RiskBench metadata directory (see :func:`load_metadata`).

    Returns:
        ``{type: evaluate_type(...), ..., "all": {"f1", "TP", "FP", "FN", "TN"}}``, "all" pooling
        the confusion counts of the types present.

    Raises:
        FileNotFoundError: the directory is missing or holds none of the four files, or a needed
            metadata file is missing.
        ValueError: as :func:`evaluate_type` and :func:`load_predictions`.
    """
    root = Path(predictions_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"no such predictions directory: {root}")
    present = [t for t in SCENARIO_TYPES if (root / f"{t}.json").is_file()]
    if not present:
        names = ", ".join(f"{t}.json" for t in SCENARIO_TYPES)
        raise FileNotFoundError(f"no prediction file ({names}) in {root}")
    results: dict[str, Any] = {}
    for scenario_type in present:
        predictions = load_predictions(root / f"{scenario_type}.json")
        results[scenario_type] = evaluate_type(
            predictions, scenario_type, load_metadata(metadata_dir, scenario_type)
        )
    pooled = {name: sum(results[t][name] for t in present) for name in ("TP", "FP", "FN", "TN")}
    results["all"] = {"f1": precision_recall_f1(pooled["TP"], pooled["FP"], pooled["FN"])[2], **pooled}
    return results


# --- temporal risk curve ------------------------------------------------------------------------


def brier_score(prob: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Horizon-wise Brier score: the mean of (prob − target)² over the masked-in entries of each step.

    Args:
        prob: predicted risk R_{t+k} in [0, 1].
        target: target risk R*_{t+k} in [0, 1] (binary or soft).
        mask: True where the entry counts (e.g. valid object and logged future step); all when None.

    Shapes:
        prob, target, mask: [*, H]. Returns [H] float; NaN at a step with no masked-in entry.

    Examples:
        >>> import torch
        >>> prob = torch.tensor([[0.5, 1.0], [0.0, 0.0]])
        >>> target = torch.tensor([[1.0, 1.0], [0.0, 1.0]])
        >>> brier_score(prob, target, torch.tensor([[True, True], [True, False]]))
        tensor([0.1250, 0.0000])
    """
    if prob.shape != target.shape:
        raise ValueError(f"prob {tuple(prob.shape)} and target {tuple(target.shape)} differ in shape")
    if prob.dim() == 0:
        raise ValueError("prob needs a horizon dimension H (shape [*, H])")
    if mask is None:
        mask = torch.ones_like(prob, dtype=torch.bool)
    elif mask.shape != prob.shape:
        raise ValueError(f"mask {tuple(mask.shape)} and prob {tuple(prob.shape)} differ in shape")
    dtype = prob.dtype if prob.is_floating_point() else torch.get_default_dtype()
    error = (prob.to(dtype) - target.to(dtype)).square()
    mask = mask.to(torch.bool).reshape(-1, prob.shape[-1])  # [M, H]
    error = torch.where(
        mask, error.reshape(-1, prob.shape[-1]), torch.zeros((), dtype=dtype, device=prob.device)
    )
    count = mask.sum(0)  # [H]
    return error.sum(0) / count.to(dtype)  # 0/0 = NaN where no entry counts


def persistence_forecast(current_prob: Tensor, horizon: int) -> Tensor:
    """Persistence baseline of the temporal risk curve: R_{t+k} = r_t for k = 1..H.

    Args:
        current_prob: the current risk r_t.
        horizon: H ≥ 1.

    Shapes:
        current_prob: [*]. Returns [*, H] (a new tensor, not a view).

    Examples:
        >>> import torch
        >>> persistence_forecast(torch.tensor([0.2, 0.9]), 3)
        tensor([[0.2000, 0.2000, 0.2000],
                [0.9000, 0.9000, 0.9000]])
    """
    if horizon < 1:
        raise ValueError(f"horizon must be ≥ 1, got {horizon}")
    return current_prob.unsqueeze(-1).expand(*current_prob.shape, horizon).clone()


# --- command line ---------------------------------------------------------------------------------


@dataclass(kw_only=True)
class MetricsArgs:
    """The metrics command's options; every field is a command-line flag (``--field-name``)."""

    predictions: Path = option(help="directory of {type}.json predictions", metavar="DIR")
    metadata: Path | None = option(
        None,
        "RiskBench metadata directory holding GT_risk/, GT_critical_point/ and behavior/ (default: --data)",
        metavar="DIR",
    )
    data: Path | None = option(
        None,
        "the generated dataset the predictions are for: frames outside a clip are an error, the "
        "scenarios and frames of the split(s) not predicted are reported",
        metavar="DIR",
    )
    split: list[str] | None = option(
        None,
        "with --data: the split(s) the predictions are for (default: those of the predicted scenarios)",
        nargs="+",
        choices=SPLITS,
    )
    out: Path | None = option(None, "also write the JSON here (atomically)", metavar="FILE")


_PROG = "python -m torchrl_riskworld.evaluation.metrics"
_DESCRIPTION = (
    "RiskBench risk-identification metrics (TP/FP/FN/TN, precision, recall, F1, accuracy, PIC, "
    "FA, consistency over the last 1/2/3 s), computed as the benchmark computes them. Reads "
    "whichever of interactive.json, collision.json, obstacle.json and non-interactive.json "
    "the predictions directory holds, each {scenario: {frame: {actor_id: bool}}}."
)
_EPILOG = (
    "Output: JSON {type: {...}, 'all': {f1, TP, FP, FN, TN}}; rates are fractions in [0, 1]. "
    "PIC and consistency are null for non-interactive; FA is given for non-interactive only. "
    "See docs/metrics.md."
)


def run_metrics(args: MetricsArgs) -> dict:
    """:func:`evaluate_directory` as ``args`` say, with the coverage report under ``--data``; prints the JSON.

    Raises:
        ValueError: neither ``metadata`` nor ``data``, or ``split`` without ``data``.
    """
    if args.metadata is None and args.data is None:
        raise ValueError("give --metadata DIR (RiskBench metadata) or --data DIR (a generated dataset)")
    if args.split is not None and args.data is None:
        raise ValueError("--split needs --data")
    results = evaluate_directory(args.predictions, args.metadata or args.data)
    if args.data is not None:
        predictions = {
            t: load_predictions(Path(args.predictions) / f"{t}.json") for t in results if t != "all"
        }
        report = check_coverage(predictions, clip_spans(args.data), args.split)
        for line in report.lines():
            print(f"{_PROG}: warning: {line}", file=sys.stderr)
        results["coverage"] = report.summary()
    text = json.dumps(results, indent=2) + "\n"
    if args.out is not None:
        write_text_atomic(args.out, text)
    sys.stdout.write(text)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    parser_kwargs = dict(
        prog=_PROG, description=_DESCRIPTION, epilog=_EPILOG, formatter_class=argparse.HelpFormatter
    )
    run_metrics(parse_dataclass(MetricsArgs, argv, **parser_kwargs))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
