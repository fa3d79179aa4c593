"""A scripted highway-env simulation that records a clip in the library's format.

highway-env is used for its roads, its IDM/MOBIL driver models, its physics and its top-down renderer;
every vehicle is placed by the scenario recipes. One env step is one 50 ms frame (20 Hz). The highway-env
facts this module relies on (renderer, colours, ids, handedness): ``docs/data.md``, "Generating a dataset".
"""

from __future__ import annotations

import logging
import math
import os
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import clip_from_rows

_CATEGORY = {name: index for index, name in enumerate(keys.OBJECT_CATEGORIES)}
TRUCK_LENGTH = 6.5  # [m], longer vehicles are "truck"
VEHICLE_COLOUR = (100, 200, 255)
OBSTACLE_COLOUR = (200, 200, 60)


def import_highway_env():
    """Import highway-env with a renderer that works headless; a clear error when it is missing."""
    driver = os.environ.get("SDL_VIDEODRIVER")
    if driver == "dummy":
        raise RuntimeError("SDL_VIDEODRIVER=dummy renders black frames: unset it or use 'offscreen'")
    os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import gymnasium
        import highway_env
    except ImportError as err:  # pragma: no cover - depends on the installation
        raise ImportError("clip generation needs highway-env: pip install 'highway-env>=1.12'") from err
    gymnasium.logger.min_level = 40
    # A vehicle placed exactly at a lane's end may first be snapped to the next segment; highway-env
    # then warns once per step that its route "does not start after current road" and follows it anyway.
    logging.getLogger("highway_env.road.road").setLevel(logging.ERROR)
    _neutral_colours()
    return highway_env


@cache
def _neutral_colours() -> None:
    # Process-wide, on purpose: the generator owns its worker processes.
    from highway_env.road.graphics import RoadObjectGraphics
    from highway_env.vehicle.graphics import VehicleGraphics

    VehicleGraphics.get_color = classmethod(lambda cls, vehicle, transparent=False: VEHICLE_COLOUR)
    RoadObjectGraphics.get_color = classmethod(lambda cls, obj, transparent=False: OBSTACLE_COLOUR)


@cache
def _road_only(env_cls: type) -> type:
    # None of the env's own traffic: the scene builder makes the road and places every vehicle.
    # The builder travels in the config: the env's constructor already calls reset().
    class RoadOnly(env_cls):
        def _reset(self) -> None:
            self.controlled_vehicles = []
            self.config["scene_builder"](self)
            if not self.controlled_vehicles:
                raise RuntimeError("the scene builder placed no ego (env.controlled_vehicles is empty)")

        def _reward(self, action) -> float:
            return 0.0

    RoadOnly.__name__ = f"RoadOnly{env_cls.__name__}"
    return RoadOnly


@dataclass
class _Frame:
    ego: tuple
    actors: dict[int, tuple]  # actor id -> (x, y, heading, vx, vy, length, width, category)
    boxes: dict[int, tuple]  # actor id -> (x1, y1, x2, y2, visible)
    rgb: np.ndarray | None


@dataclass
class Simulation:
    """Run a scene frame by frame and record the ego and every actor within ``radius``.

    Args:
        env_class: a highway-env env class providing the road (e.g. ``HighwayEnv``).
        env_config: its config (frequencies are forced to 20 Hz).
        build_scene: called with the env at reset; builds ``env.road`` and places the ego
            (``env.controlled_vehicles = [ego]``) and every other vehicle and object.
        seed: the env's seed.
        render: record RGB frames and pixel boxes.
        radius: actors farther than this from the ego are not recorded [m].
        image_size: frame size [px].
        scaling: renderer scale [px/m].
    """

    env_class: type
    env_config: dict
    build_scene: Callable
    seed: int
    render: bool = True
    radius: float = 50.0
    image_size: int = 256
    scaling: float = 2.5
    frames: list[_Frame] = field(default_factory=list, init=False)
    callbacks: list[Callable[[int], None]] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        import_highway_env()
        self._id_rng = np.random.default_rng(zlib.crc32(f"actor-ids:{self.seed}".encode()))
        self._used_ids: set[int] = set()
        config = dict(self.env_config)
        config.update(
            simulation_frequency=20,
            policy_frequency=20,
            screen_width=self.image_size,
            screen_height=self.image_size,
            scaling=self.scaling,
            centering_position=[0.5, 0.5],
            offscreen_rendering=True,
            show_trajectories=False,
            duration=10_000,
        )
        config["scene_builder"] = self.build_scene
        env_cls = _road_only(self.env_class)
        self.env = env_cls(config=config, render_mode="rgb_array" if self.render else None)
        self.env.reset(seed=self.seed)
        self.env.observation_type.observe = lambda: None  # the recorder reads the road directly
        self.dt = 1.0 / 20
        self._previous = None
        self._record()

    @property
    def ego(self):
        return self.env.vehicle

    @property
    def road(self):
        return self.env.road

    @property
    def frame(self) -> int:
        """Index of the last recorded frame."""
        return len(self.frames) - 1

    def actor_id(self, obj) -> int:
        """The stable per-clip id of a road object: a random 16-bit id, drawn on first request."""
        if getattr(obj, "_riskworld_id", None) is None:
            actor = int(self._id_rng.integers(1, 1 << 16))
            while actor in self._used_ids:
                actor = int(self._id_rng.integers(1, 1 << 16))
            self._used_ids.add(actor)
            obj._riskworld_id = actor
        return obj._riskworld_id

    def run(self, num_frames: int, until: Callable[[Simulation], bool] | None = None) -> None:
        """Step ``num_frames`` frames (or until ``until(self)`` is true), calling the callbacks first."""
        for _ in range(num_frames):
            for callback in self.callbacks:
                callback(self.frame + 1)
            self.env.step(1)  # IDM-driven ego: the action is ignored
            self._record()
            if until is not None and until(self):
                break

    def _record(self) -> None:
        ego = self.ego
        speed = float(ego.speed)
        heading = float(ego.heading)
        if self._previous is None:
            acceleration = float(ego.action.get("acceleration", 0.0)) if getattr(ego, "action", None) else 0.0
            yaw_rate = 0.0
        else:
            acceleration = (speed - self._previous[0]) / self.dt
            yaw_rate = math.remainder(heading - self._previous[1], 2 * math.pi) / self.dt
        self._previous = (speed, heading)
        ego_state = (
            float(ego.position[0]),
            -float(ego.position[1]),
            -heading,
            speed,
            acceleration,
            -yaw_rate,
            float(ego.LENGTH),
            float(ego.WIDTH),
        )
        rgb = self.env.render() if self.render else None
        surface = self.env.viewer.sim_surface if self.render else None
        actors, boxes = {}, {}
        for obj in [*self.road.vehicles, *self.road.objects]:
            if obj is ego or not getattr(obj, "solid", True):
                continue
            if np.linalg.norm(obj.position - ego.position) > self.radius:
                continue
            actor = self.actor_id(obj)
            velocity = np.asarray(obj.velocity)
            length = float(obj.LENGTH)
            category = _CATEGORY[
                getattr(obj, "riskworld_category", None) or self._default_category(obj, length)
            ]
            actors[actor] = (
                float(obj.position[0]),
                -float(obj.position[1]),
                -float(obj.heading),
                float(velocity[0]),
                -float(velocity[1]),
                length,
                float(obj.WIDTH),
                category,
            )
            if surface is not None:
                boxes[actor] = self._pixel_box(surface, obj)
        self.frames.append(_Frame(ego_state, actors, boxes, rgb))

    @staticmethod
    def _default_category(obj, length: float) -> str:
        # Recipes tag walkers, motorcycles and parked cars (``riskworld_category``); the rest by type and
        # size.
        if obj.__class__.__name__ == "Obstacle":
            return "obstacle"
        return "truck" if length > TRUCK_LENGTH else "car"

    def _pixel_box(self, surface, obj) -> tuple:
        corners = np.array([surface.pos2pix(x, y) for x, y in obj.polygon()[:4]], dtype=np.float32)
        x1, y1 = corners.min(0)
        x2, y2 = corners.max(0)
        size = self.image_size
        cx1, cy1, cx2, cy2 = (min(max(v, 0.0), size) for v in (x1, y1, x2, y2))
        return cx1, cy1, cx2, cy2, bool(cx2 > cx1 and cy2 > cy1)

    def to_clip(self, first: int = 0, last: int | None = None) -> TensorDict:
        """The recorded frames ``first..last`` (inclusive) as a clip TensorDict (see ``keys.CLIP_*``).

        Actor slots are the actors seen in those frames, ordered by id; frame numbers start at 1
        for the first recorded frame of the simulation.
        """
        last = self.frame if last is None else last
        frames = self.frames[first : last + 1]
        ids = sorted({actor for frame in frames for actor in frame.actors})
        slot = {actor: m for m, actor in enumerate(ids)}
        T, M = len(frames), len(ids)
        actor_values = torch.zeros(T, M, 8)
        present = torch.zeros(T, M, dtype=torch.bool)
        box = torch.zeros(T, M, 4)
        visible = torch.zeros(T, M, dtype=torch.bool)
        for t, frame in enumerate(frames):
            for actor, values in frame.actors.items():
                present[t, slot[actor]] = True
                actor_values[t, slot[actor]] = torch.tensor(values)
                if actor in frame.boxes:
                    *xyxy, shown = frame.boxes[actor]
                    box[t, slot[actor]] = torch.tensor(xyxy)
                    visible[t, slot[actor]] = shown
        ego = torch.tensor([frame.ego for frame in frames], dtype=torch.float32)  # [T, 8]
        td = clip_from_rows(
            torch.arange(first, last + 1) + 1,
            ego,
            torch.tensor(ids, dtype=torch.int64),
            present,
            actor_values,
            box,
            visible,
        )
        if self.render:
            td.set(keys.CLIP_RGB, torch.from_numpy(np.stack([frame.rgb for frame in frames])))
        return td

    def close(self) -> None:
        self.env.close()
