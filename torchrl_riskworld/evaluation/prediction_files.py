"""Predictions files ``{scenario: {frame_str: {actor_id_str: bool}}}``, read strictly.

A flag is a JSON boolean, a frame key a decimal integer, and no key may be given twice (also after
normalisation: frames ``"1"`` and ``"0001"``); every error names the scenario, frame and actor
(``docs/metrics.md``, "Inputs"). :mod:`~torchrl_riskworld.evaluation.metrics` re-exports
:func:`load_predictions`.

Examples:
    >>> normalise_predictions({"s": {"0012": {"7": True}}}, "predictions")
    {'s': {12: {'7': True}}}
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl_riskworld.data.json_io import read_json

__all__ = ["load_predictions", "normalise_predictions"]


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
        ValueError: not valid JSON or beyond the bounds of ``data.json_io.read_json`` (size, depth,
            64-bit integers), not of the expected nesting, a flag that is not a JSON boolean, or a key
            given twice (also after normalisation: frames ``"1"`` and ``"0001"``); the message names the
            file, and the scenario, frame and actor where it applies.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    raw = read_json(path, error=ValueError, object_pairs_hook=_Pairs)
    if not isinstance(raw, _Pairs):
        raise ValueError(f"{path}: expected a JSON object at the top level, got {type(raw).__name__}")
    return normalise_predictions(raw, str(path))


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


def normalise_predictions(raw: Mapping | _Pairs, source: str) -> dict[str, dict[int, dict[str, bool]]]:
    """Check and normalise predictions given in memory (or as read by :func:`load_predictions`).

    Frame keys become ints, actor keys stay strings; ``source`` starts every error message.
    """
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
                raise ValueError(
                    f"{where}, frame {frame!r} lists actor {number} twice (as {numbers[number]!r} "
                    f"and {actor!r})"
                )
            if not isinstance(flag, bool):
                raise ValueError(
                    f"{where}, frame {frame!r}, actor {actor!r}: the flag {flag!r} is not a JSON "
                    "boolean (true or false)"
                )
            numbers[number] = actor
            flags[str(actor)] = flag
        parsed[t], spelled[t] = flags, frame
    return parsed
