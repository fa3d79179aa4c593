"""What a scenario recipe returns: a scene to build, triggers to fire, and who the risk actors are."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from torchrl_riskworld.data.scenarios.roads import (
    VEHICLE_CLASSES,
    Layout,
    build_road,
    place_obstacle,
    place_vehicle,
    place_walker,
    randomise_driver,
)

FRAME_PERIOD = 0.05  # [s], one simulation step
EGO_PERCEPTION_RANGE = (60.0, 90.0)  # [m], drawn per scene


class Rejected(Exception):
    """A simulated scene does not show what its recipe intended (e.g. a cut-in that caused no
    interaction, or a second actor interfering); the generator draws another one."""


@dataclass(frozen=True)
class Decision:
    """A look-alike scene's decision: the shared manoeuvre's onset and the decision frame t_d [frames],
    the cue's ramp [frames] (the branches part over t_d … t_d + ramp) and the branch taken."""

    onset: int
    frame: int
    ramp: int
    branch: str

    @property
    def cue_end(self) -> int:
        """The frame at which the branch's cue is complete."""
        return self.frame + self.ramp


@dataclass
class Event:
    """The annotation of a simulated clip, in frame indices of the full recording.

    Attributes:
        risk_objects: the annotated risk actors (highway-env objects), the main one first.
        interval: (a, b), inclusive, or None for non-interactive: the labelled window.
        reaction: (a, b) of the ego's reaction (interactive, obstacle); the labelled window opens
            earlier than it with anticipation labels
            (:func:`~torchrl_riskworld.data.labels.anticipation_window`).
        critical: the critical frame, or None.
        window: (first, last) frames of the recording to keep as the clip.
        family: the scene's manoeuvre family (``Script.family``).
        density: the scene's traffic density (``traffic.DENSITIES``), "" where it has no traffic model.
        decision: a look-alike scene's :class:`Decision` (``Script.decision``), else None.
        decision_actor: the look-alike actor's id (the risk actor of its risky branch, the actor that
            gives the manoeuvre up in its negative one), else None.
    """

    risk_objects: list
    interval: tuple[int, int] | None
    critical: int | None
    window: tuple[int, int]
    family: str = ""
    density: str = ""
    reaction: tuple[int, int] | None = None
    decision: Decision | None = None
    decision_actor: int | None = None


@dataclass
class Script:
    """A scene, built at env reset, and the frame callbacks that script it.

    Recipes fill it while building: ``ego`` (the IDM-driven ego), ``risk`` (the actors the
    recipe intends as risk sources, main first), ``family`` (the manoeuvre family drawn),
    ``onset`` (the first frame of the risk actor's scripted manoeuvre, if it has one: the ego's
    reaction is looked for from there on), ``decision`` (a look-alike scene's :class:`Decision`,
    :mod:`~torchrl_riskworld.data.scenarios.lookalike`), ``clip_window`` (the frames a look-alike scene
    keeps as its clip, drawn from t_d the same way in both branches; None: the type's annotation places
    it), ``triggers`` (frame -> callbacks) and ``conditions`` (callbacks waiting for a condition on the
    scene, :meth:`when`).

    Args:
        layout: the road layout.
        rng: the recipe's random generator (seeded per clip).
        num_frames: frames to simulate after the initial one (more where a look-alike window needs it:
            :attr:`run_frames`).
        place: called with the script once the road exists; places every vehicle and object.
        novel: draw the held-out manoeuvre families and parameter ranges (``test_novel``).
    """

    layout: Layout
    rng: np.random.Generator
    num_frames: int
    place: Callable[[Script], None]
    novel: bool = False
    ego: object = None
    family: str = ""
    density: str = ""
    onset: int = 0
    decision: Decision | None = None
    clip_window: tuple[int, int] | None = None
    risk: list = field(default_factory=list)
    walkers: list = field(default_factory=list)
    triggers: dict[int, list[Callable[[], None]]] = field(default_factory=dict)
    conditions: list[tuple[Callable[[], bool], Callable[[], None]]] = field(default_factory=list)
    road: object = None

    @property
    def run_frames(self) -> int:
        """The frames to simulate: ``num_frames``, or more where a look-alike clip's window ends later."""
        return self.num_frames if self.clip_window is None else max(self.num_frames, self.clip_window[1] + 1)

    def build(self, env) -> None:
        """The Simulation's scene builder: road, then vehicles, then the ego as controlled vehicle."""
        build_road(env, self.layout)
        self.road = env.road
        self.risk, self.triggers, self.conditions, self.family, self.density, self.onset = (
            [],
            {},
            [],
            "",
            "",
            0,
        )
        self.walkers, self.decision, self.clip_window = [], None, None
        self.place(self)
        if self.ego is None:
            raise RuntimeError("the recipe placed no ego")
        # The ego looks as far as a driver does, not as far as IDM's gap term (which brakes for a
        # cone 180 m ahead): what it reacts to, and when, is then a driver's reaction.
        self.ego.perception_range = self.uniform(*EGO_PERCEPTION_RANGE)
        env.controlled_vehicles = [self.ego]

    def at(self, frame: int, callback: Callable[[], None]) -> None:
        """Run ``callback`` just before simulating ``frame``."""
        self.triggers.setdefault(frame, []).append(callback)

    def when(self, condition: Callable[[], bool], callback: Callable[[], None]) -> None:
        """Run ``callback`` once, just before simulating the first frame at which ``condition()`` holds."""
        self.conditions.append((condition, callback))

    def on_frame(self, frame: int) -> None:
        for walker in self.walkers:
            walker.walk(FRAME_PERIOD)
        for callback in self.triggers.get(frame, []):
            callback()
        waiting = []
        for condition, callback in self.conditions:
            if condition():
                callback()
            else:
                waiting.append((condition, callback))
        self.conditions = waiting

    # Shorthands for the recipes.
    def vehicle(self, lane_index, s, speed, *, kind: str = "car", driver: bool = True, **kwargs):
        """An IDM vehicle of class ``kind`` (:data:`~roads.VEHICLE_CLASSES`) with its own driver
        parameters (``driver``: drawn by :func:`~roads.randomise_driver`)."""
        size = VEHICLE_CLASSES[kind]
        if size is not None:
            (low, high), width = size
            kwargs.setdefault("length", self.uniform(low, high))
            kwargs.setdefault("width", width)
        vehicle = place_vehicle(self.road, lane_index, s, speed, **kwargs).vehicle
        if driver:
            randomise_driver(vehicle, self.rng)
        if kind == "motorcycle":
            vehicle.riskworld_category = "motorcycle"
        return vehicle

    def obstacle(self, lane_index, s, lateral=0.0, **kwargs):
        return place_obstacle(self.road, lane_index, s, lateral, **kwargs)

    def walker(self, position, heading: float, *, speed: float, distance: float, start: int | None, **kwargs):
        """A pedestrian or cyclist (:func:`~roads.place_walker`) that starts walking at frame ``start`` (None:
        never)."""
        walker = place_walker(self.road, position, heading, speed=speed, distance=distance, **kwargs)
        self.walkers.append(walker)
        if start is not None:

            def go() -> None:
                walker.speed = walker.cruise_speed

            self.at(start, go)
        return walker

    def uniform(self, low: float, high: float) -> float:
        return float(self.rng.uniform(low, high))

    def draw(self, train: tuple[float, float], novel: tuple[float, float]) -> float:
        """A parameter drawn from its training range, or from its held-out range for ``test_novel`` scenes."""
        return self.uniform(*(novel if self.novel else train))

    def choose(self, families: dict[str, float], novel: dict[str, float] | None = None) -> str:
        """Draw this scene's manoeuvre family (name -> weight) and record it; ``novel``: the weights for
        ``test_novel`` scenes (held-out families included). Sets :attr:`family`."""
        table = novel if self.novel and novel is not None else families
        names = list(table)
        weights = np.array([table[name] for name in names], dtype=float)
        self.family = names[int(self.rng.choice(len(names), p=weights / weights.sum()))]
        return self.family
