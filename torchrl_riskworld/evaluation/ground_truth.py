"""RiskBench's ground truth: which (frame, actor) pairs are positive, read from its metadata directory.

:func:`load_metadata` reads ``GT_risk``, ``GT_critical_point`` and ``behavior`` into one
:class:`ScenarioTruth` per scenario; the rules (first risk id, ids modulo 65536, windows per type)
are in ``docs/metrics.md``. :mod:`~torchrl_riskworld.evaluation.metrics` re-exports every name.

Examples:
    >>> same_actor("70000", 4464), split_scenario_key("10_i-1_1_c_f_f_1_rl_ClearSunset_low_")[1]
    (True, 'ClearSunset_low_')
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchrl_riskworld.data.dataset_dir import check_complete
from torchrl_riskworld.data.json_io import read_json
from torchrl_riskworld.keys import SCENARIO_TYPES

__all__ = [
    "ID_MODULUS",
    "NON_INTERACTIVE",
    "ScenarioTruth",
    "check_scenario_type",
    "load_json",
    "load_metadata",
    "same_actor",
    "split_scenario_key",
]

#: Actor ids are 16-bit instance ids in RiskBench: compared modulo this value.
ID_MODULUS = 65536

#: Types whose risk actor is positive over its behaviour window (needs ``behavior/{type}.json``).
_WINDOWED = ("interactive", "obstacle")
#: Types whose risk actor is positive over the whole clip.
_WHOLE_CLIP = ("collision",)
#: The type without a risk actor; the only one with a false-alarm rate and without PIC.
NON_INTERACTIVE = "non-interactive"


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


# --- loading ----------------------------------------------------------------------------------


def load_json(path: str | os.PathLike) -> Any:
    """Read a JSON file, within the bounds of :func:`~torchrl_riskworld.data.json_io.read_json`.

    Raises:
        FileNotFoundError: the file does not exist (the message names it).
        ValueError: the file is not valid JSON, or larger, deeper or with larger numbers than the bounds
            (the message names it).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    return read_json(path, error=ValueError)


def _load_mapping(path: Path) -> dict:
    data = load_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


def check_scenario_type(scenario_type: str) -> None:
    """Raise ``ValueError`` unless ``scenario_type`` is one of
    :data:`~torchrl_riskworld.keys.SCENARIO_TYPES`."""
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
        IncompleteDatasetError: ``metadata_dir`` is a dataset the generator has not finished.
        ValueError: a file is not valid JSON or does not have the expected structure.
    """
    check_scenario_type(scenario_type)
    root = Path(metadata_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"no such metadata directory: {root}")
    check_complete(root)  # an interrupted generator's dataset has no metadata yet: say so, and how to resume
    risk_path = root / "GT_risk" / f"{scenario_type}.json"
    risks = _load_mapping(risk_path)
    critical: dict = {}
    critical_path = root / "GT_critical_point" / f"{scenario_type}.json"
    if scenario_type != NON_INTERACTIVE:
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
        if scenario_type == NON_INTERACTIVE:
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
