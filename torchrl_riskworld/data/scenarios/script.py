"""What a scenario recipe returns: a scene to build, triggers to fire, and who the risk actors are."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from torchrl_riskworld.data.scenarios.roads import Layout, build_road, place_obstacle, place_vehicle


class Rejected(Exception):
    """A simulated scene does not show what its recipe intended (e.g. a cut-in that caused no
    interaction, or a second actor interfering); the generator draws another one."""


@dataclass
class Event:
    """The annotation of a simulated clip, in frame indices of the full recording.

    Attributes:
        risk_objects: the annotated risk actors (highway-env objects), the main one first.
        interval: (a, b), inclusive, or None for non-interactive.
        critical: the critical frame, or None.
        window: (first, last) frames of the recording to keep as the clip.
    """

    risk_objects: list
    interval: tuple[int, int] | None
    critical: int | None
    window: tuple[int, int]


@dataclass
class Script:
    """A scene, built at env reset, and the frame callbacks that script it.

    Recipes fill it while building: ``ego`` (the IDM-driven ego), ``risk`` (the actors the
    recipe intends as risk sources, main first), ``triggers`` (frame -> callbacks) and
    ``conditions`` (callbacks waiting for a condition on the scene, :meth:`when`).

    Args:
        layout: the road layout.
        rng: the recipe's random generator (seeded per clip).
        num_frames: frames to simulate after the initial one.
        place: called with the script once the road exists; places every vehicle and object.
    """

    layout: Layout
    rng: np.random.Generator
    num_frames: int
    place: Callable[[Script], None]
    ego: object = None
    risk: list = field(default_factory=list)
    triggers: dict[int, list[Callable[[], None]]] = field(default_factory=dict)
    conditions: list[tuple[Callable[[], bool], Callable[[], None]]] = field(default_factory=list)
    road: object = None

    def build(self, env) -> None:
        """The Simulation's scene builder: road, then vehicles, then the ego as controlled vehicle."""
        build_road(env, self.layout)
        self.road = env.road
        self.risk, self.triggers, self.conditions = [], {}, []
        self.place(self)
        if self.ego is None:
            raise RuntimeError("the recipe placed no ego")
        env.controlled_vehicles = [self.ego]

    def at(self, frame: int, callback: Callable[[], None]) -> None:
        """Run ``callback`` just before simulating ``frame``."""
        self.triggers.setdefault(frame, []).append(callback)

    def when(self, condition: Callable[[], bool], callback: Callable[[], None]) -> None:
        """Run ``callback`` once, just before simulating the first frame at which ``condition()`` holds."""
        self.conditions.append((condition, callback))

    def on_frame(self, frame: int) -> None:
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
    def vehicle(self, lane_index, s, speed, **kwargs):
        return place_vehicle(self.road, lane_index, s, speed, **kwargs).vehicle

    def obstacle(self, lane_index, s, lateral=0.0, **kwargs):
        return place_obstacle(self.road, lane_index, s, lateral, **kwargs)

    def uniform(self, low: float, high: float) -> float:
        return float(self.rng.uniform(low, high))
