"""What a clip is about: :class:`ClipAnnotation` (RiskBench's terms), the splits, :class:`CorruptClipError`.

An annotation is checked when built and when read from its JSON object (:meth:`ClipAnnotation.from_dict`
names a field of the wrong JSON type); ``data.clip_format`` writes and reads it with its clip.

Examples:
    >>> ClipAnnotation(name="a_1", scenario_type="collision", risk_actor_ids=[3]).type_index
    1
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from torchrl_riskworld import keys

#: A dataset's splits: by map (train / val / test, as RiskBench splits by town) and ``test_novel``, on the
#: test maps with manoeuvre families and parameter ranges that no other split has.
SPLITS = ("train", "val", "test", "test_novel")
#: The splits every results table reports.
TEST_SPLITS = ("test", "test_novel")


class CorruptClipError(ValueError):
    """A clip on disk is unreadable or inconsistent; the message names the file."""


@dataclass
class ClipAnnotation:
    """What a clip is about, in RiskBench's terms.

    Attributes:
        name: scenario key, unique in a dataset (RiskBench style ``<basic>_<variant>``).
        scenario_type: one of ``keys.SCENARIO_TYPES``.
        risk_actor_ids: annotated risk actors, the first one is the one the metrics use
            (empty for non-interactive; obstacle clips may list several).
        event_interval: [a, b] frames of the event (a = b for a collision's impact), or None.
        behavior_window: [start, end] inclusive frames in which the risk actor counts as positive
            for interactive and obstacle clips (RiskBench's ``behavior``); None otherwise.
        critical_frame: the frame RiskBench's PIC is anchored at, or None (non-interactive).
        road_family: e.g. ``"highway"``, ``"merge"``, ``"intersection"``, ``"roundabout"``.
        layout_id: road family + geometry parameters; the unit of the train/val/test split.
        split: one of :data:`SPLITS` (None until assigned).
        seed: generator seed of the clip, if generated.
        fps: frames per second.
        source: ``"highway-env"`` or ``"riskbench"``.
        extra: anything else worth keeping (free-form, JSON-serialisable).
    """

    name: str
    scenario_type: str
    risk_actor_ids: list[int] = field(default_factory=list)
    event_interval: list[int] | None = None
    behavior_window: list[int] | None = None
    critical_frame: int | None = None
    road_family: str = ""
    layout_id: str = ""
    split: str | None = None
    seed: int | None = None
    fps: int = 20
    source: str = "highway-env"
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scenario_type not in keys.SCENARIO_TYPES:
            raise ValueError(
                f"scenario_type must be one of {keys.SCENARIO_TYPES}, got {self.scenario_type!r}"
            )
        has_risk = self.scenario_type != "non-interactive"
        if has_risk and not self.risk_actor_ids:
            raise ValueError(f"{self.name}: a {self.scenario_type} clip needs at least one risk actor")
        if not has_risk and self.risk_actor_ids:
            raise ValueError(f"{self.name}: a non-interactive clip has no risk actor")
        for name in ("event_interval", "behavior_window"):
            interval = getattr(self, name)
            if interval is not None and (len(interval) != 2 or interval[0] > interval[1]):
                raise ValueError(
                    f"{self.name}: {name} must be [start, end] with start <= end, got {interval}"
                )
        if self.split is not None and self.split not in SPLITS:
            raise ValueError(f"{self.name}: split must be one of {SPLITS}, got {self.split!r}")

    @property
    def type_index(self) -> int:
        """Index of the scenario type in ``keys.SCENARIO_TYPES`` (the ``scenario_type`` key's value)."""
        return keys.SCENARIO_TYPES.index(self.scenario_type)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict) -> ClipAnnotation:
        """An annotation from its JSON object; a field of the wrong JSON type is a ``ValueError`` naming
        it."""
        if not isinstance(values, dict):
            raise ValueError(f"an annotation is a JSON object, got {_describe(values)}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown annotation fields {sorted(unknown)}")
        missing = [name for name in ("name", "scenario_type") if name not in values]
        if missing:
            raise ValueError(f"missing annotation fields {missing}")
        for name, value in values.items():
            accepts, expected = _FIELD_TYPES[name]
            if not accepts(value):
                raise ValueError(f"field {name!r} must be {expected}, got {_describe(value)}")
        return cls(**values)


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_frame_pair(value) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(map(_is_int, value))


#: What each annotation field may hold in JSON: (test, description for the error).
_FIELD_TYPES = {
    "name": (lambda v: isinstance(v, str) and v != "", "a non-empty string"),
    "scenario_type": (lambda v: isinstance(v, str), "a string"),
    "risk_actor_ids": (lambda v: isinstance(v, list) and all(map(_is_int, v)), "a list of integer actor ids"),
    "event_interval": (lambda v: v is None or _is_frame_pair(v), "null or [start, end], two integer frames"),
    "behavior_window": (lambda v: v is None or _is_frame_pair(v), "null or [start, end], two integer frames"),
    "critical_frame": (lambda v: v is None or _is_int(v), "null or an integer frame"),
    "road_family": (lambda v: isinstance(v, str), "a string"),
    "layout_id": (lambda v: isinstance(v, str), "a string"),
    "split": (lambda v: v is None or isinstance(v, str), "null or a split name"),
    "seed": (lambda v: v is None or _is_int(v), "null or an integer"),
    "fps": (lambda v: _is_int(v) and v > 0, "a positive integer"),
    "source": (lambda v: isinstance(v, str), "a string"),
    "extra": (lambda v: isinstance(v, dict), "a JSON object"),
}


_JSON_TYPES = {
    str: "a string",
    bool: "a boolean",
    int: "an integer",
    float: "a number",
    list: "a list",
    dict: "an object",
    type(None): "null",
}


def _describe(value) -> str:
    # `'104' (a string)`, `['1'] (a list of a string)`: what a JSON value is, for an error message.
    kind = _JSON_TYPES.get(type(value), type(value).__name__)
    if isinstance(value, list) and value:
        kinds = sorted({_JSON_TYPES.get(type(item), type(item).__name__) for item in value})
        kind += " of " + " and ".join(kinds)
    text = repr(value)
    return f"{text if len(text) <= 60 else text[:57] + '...'} ({kind})"
