"""The library's highway-env scenarios as a TorchRL environment with RiskWorld-schema observations.

Each episode is one scripted scene of a RiskBench scenario type, built by the generator's own recipes and
stepped at 20 Hz; the action (``follow``, ``brake``, ``keep_lane``) is a command on top of the recipe's
IDM/MOBIL ego. Observations follow ``docs/schema.md`` plus the world-frame rows the monitor keeps;
episodes, perception, actions, reward and observation are described in ``docs/rl.md``.

Examples:
    >>> from torchrl.envs import check_env_specs
    >>> env = make_highway_env(scenario="interactive", family="highway", max_objects=6, seed=0)
    >>> check_env_specs(env)
    >>> rollout = env.rollout(3)
    >>> rollout["next", "objects", "state"].shape, rollout["next", "world", "object_state"].shape
    (torch.Size([3, 6, 14]), torch.Size([3, 6, 8]))
    >>> env.close()
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache, partial

import numpy as np
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.perception import (
    DEFAULT_CAMERA,
    CameraConfig,
    camera_perception,
    check_perception,
)
from torchrl_riskworld.data.scenarios.episode import (
    SCENARIO_MODULES,
    GenerationFailed,
    accepted_scene_seed,
    generate_clip,
    open_scene,
)
from torchrl_riskworld.data.scenarios.roads import SPLITS, layouts_in
from torchrl_riskworld.data.scenarios.script import Rejected
from torchrl_riskworld.data.scenarios.simulation import Simulation, import_highway_env
from torchrl_riskworld.data.windows import observation_windows
from torchrl_riskworld.rl.world import EGO_DIM, OBJECT_DIM, world_rows

#: Action names, by index.
ACTIONS = ("follow", "brake", "keep_lane")
FOLLOW, BRAKE, KEEP_LANE = range(len(ACTIONS))
BRAKE_DECELERATION = 6.0  # [m/s²], a firm emergency brake (highway-env's IDM ACC_MAX)
REWARD_SPEED = 30.0  # [m/s], speed worth a reward of 1 per step (the highway speed limit)
COLLISION_PENALTY = 10.0  # reward lost on the step the ego crashes


class HighwayScenarioEnv:
    """A gymnasium env running the library's scripted scenes; build it with :func:`highway_gym_env`.

    (gymnasium and highway-env are optional dependencies: :func:`highway_gym_env` adds
    ``gymnasium.Env`` as a base class on first use, so this module imports without them.)

    Args:
        scenario: the scenario type, a key of ``SCENARIO_MODULES``.
        family: road family, several (one drawn per episode), or None for every family with a recipe.
        split: ``"train"``, ``"val"`` or ``"test"`` (held-out maps).
        max_objects: N, candidate slots of the observation.
        radius: candidate radius around the ego [m], at most the simulation's recording radius (50 m).
        max_steps: episode length before truncation [frames]; default the scenario type's simulated length.
        brake_deceleration: deceleration of the ``brake`` action [m/s²].
        reward_speed: speed worth a reward of 1 per step [m/s].
        collision_penalty: reward lost when the ego crashes.
        seed: seeds the episode draws (``reset(seed=...)`` reseeds).
        max_attempts: scenes drawn per reset before giving up (a recipe may refuse a draw that does
            not fit the layout).
        accepted_only: draw only scenes the dataset generator accepts: each reset runs
            :func:`~torchrl_riskworld.data.scenarios.episode.generate_clip` (unrendered, 1-3 s) for
            the drawn seed and builds the scene it kept, so an interactive episode is one whose
            plain IDM ego yields without a collision and a collision episode one whose plain ego
            crashes into the scripted actor (the label checks of ``docs/data.md``). False: the
            recipe's raw draw, which the generator might have rejected (faster).
        perception: ``"camera"`` (default): the candidates are the actors ``camera`` detects in the
            frame (field of view, range, occlusion, dropped detections), at their noisy detected
            positions and velocities, as in generated clips; ``"oracle"``: every recorded actor, exact.
        camera: the camera of ``perception="camera"`` (its draws are seeded by the scene).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: str = "collision",
        *,
        family: str | Sequence[str] | None = None,
        split: str = "test",
        max_objects: int = 16,
        radius: float = 50.0,
        max_steps: int | None = None,
        brake_deceleration: float = BRAKE_DECELERATION,
        reward_speed: float = REWARD_SPEED,
        collision_penalty: float = COLLISION_PENALTY,
        seed: int | None = None,
        max_attempts: int = 30,
        accepted_only: bool = False,
        perception: str = "camera",
        camera: CameraConfig = DEFAULT_CAMERA,
    ):
        from gymnasium import spaces

        check_perception(perception)
        self.perception, self.camera = perception, camera
        self._camera_generator: torch.Generator | None = None
        if scenario not in SCENARIO_MODULES:
            raise ValueError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIO_MODULES)}")
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
        self.module = SCENARIO_MODULES[scenario]
        if family is None:
            families = tuple(self.module.RECIPES)
        else:
            families = (family,) if isinstance(family, str) else tuple(family)
        for name in families:
            if name not in self.module.RECIPES:
                raise ValueError(
                    f"no {scenario} recipe for road family {name!r}; choose from "
                    f"{sorted(self.module.RECIPES)}"
                )
            if not layouts_in(name, split):
                raise ValueError(f"road family {name!r} has no {split} layout")
        if not isinstance(max_objects, int) or max_objects < 1:
            raise ValueError(f"max_objects must be an int >= 1, got {max_objects!r}")
        if not 0 < radius <= Simulation.radius:  # the simulation records actors within its own radius
            raise ValueError(f"radius must lie in (0, {Simulation.radius}] m, got {radius!r}")
        if not brake_deceleration > 0 or not reward_speed > 0:
            raise ValueError("brake_deceleration and reward_speed must be > 0")
        self.scenario, self.families, self.split = scenario, families, split
        self.max_objects, self.radius = max_objects, float(radius)
        self.max_steps = self.module.NUM_FRAMES if max_steps is None else int(max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps!r}")
        self.brake_deceleration, self.reward_speed = float(brake_deceleration), float(reward_speed)
        self.collision_penalty, self.max_attempts = float(collision_penalty), int(max_attempts)
        self.accepted_only = bool(accepted_only)
        N, F_obj, F_ego = max_objects, len(keys.OBJECT_STATE_FIELDS), len(keys.EGO_STATE_FIELDS)
        real = partial(spaces.Box, low=-np.inf, high=np.inf, dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                keys.OBJECTS: spaces.Dict(
                    {
                        "state": real(shape=(N, F_obj)),
                        "mask": spaces.Box(low=0, high=1, shape=(N,), dtype=np.bool_),
                        "id": spaces.Box(low=-1, high=np.iinfo(np.int64).max, shape=(N,), dtype=np.int64),
                    }
                ),
                keys.EGO: spaces.Dict({"state": real(shape=(F_ego,))}),
                keys.WORLD: spaces.Dict(
                    {
                        keys.WORLD_EGO[-1]: real(shape=(EGO_DIM,)),
                        keys.WORLD_OBJECTS[-1]: real(shape=(N, OBJECT_DIM)),
                    }
                ),
            }
        )
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.sim: Simulation | None = None
        self.layout = None
        self.scene_seed: int | None = None
        self.steps = 0
        if seed is not None:
            super().reset(seed=seed)  # gymnasium.Env.reset seeds self.np_random and nothing else

    # --- gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Draw a layout and a scene (from ``np_random``) and build it; returns ``(observation, info)``."""
        super().reset(seed=seed)
        self._close_sim()
        reasons = []
        for _ in range(self.max_attempts):
            family = self.families[int(self.np_random.integers(len(self.families)))]
            layouts = layouts_in(family, self.split)
            layout = layouts[int(self.np_random.integers(len(layouts)))]
            seed = int(self.np_random.integers(2**31))
            try:
                seed_of_scene = self._accepted_scene(layout, seed) if self.accepted_only else seed
                _, sim = open_scene(self.scenario, layout, seed_of_scene, render=False)
            except (Rejected, GenerationFailed) as reason:
                reasons.append(f"{layout.layout_id} seed {seed}: {str(reason).splitlines()[0]}")
                continue
            _take_commands(sim.ego)
            self.sim, self.layout, self.scene_seed, self.steps = sim, layout, seed_of_scene, 0
            self._camera_generator = torch.Generator().manual_seed(seed_of_scene)
            return self._observation(), self._info()
        raise RuntimeError(
            f"no {self.scenario} scene could be built in {self.max_attempts} draws:\n  "
            + "\n  ".join(reasons)
        )

    def step(self, action):
        """Apply the command for one 50 ms frame; returns ``(obs, reward, terminated, truncated, info)``."""
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        command = int(action)
        if not 0 <= command < len(ACTIONS):
            raise ValueError(f"action must be in [0, {len(ACTIONS)}) ({', '.join(ACTIONS)}), got {action!r}")
        ego = self.sim.ego
        ego.command, ego.brake_deceleration = command, self.brake_deceleration
        self.sim.run(1)
        self.steps += 1
        crashed = bool(ego.crashed)
        reward = float(ego.speed) / self.reward_speed - (self.collision_penalty if crashed else 0.0)
        truncated = not crashed and self.steps >= self.max_steps
        return self._observation(), reward, crashed, truncated, self._info()

    def close(self) -> None:
        self._close_sim()

    # --- internals ------------------------------------------------------------------------------
    def _accepted_scene(self, layout, seed: int) -> int:
        # The generator's clip for this seed: the sub-seed of the scene it accepted.
        return accepted_scene_seed(generate_clip(self.scenario, layout, seed, render=False)[1])

    def _close_sim(self) -> None:
        if self.sim is not None:
            self.sim.close()
            self.sim = None

    def _info(self) -> dict:
        ego = self.sim.ego
        # numpy values: TorchRL's info reader reads arrays
        return {
            "crashed": np.array(bool(ego.crashed)),
            "speed": np.array(float(ego.speed), dtype=np.float32),
            "layout": self.layout.layout_id,
            "scene_seed": self.scene_seed,
        }

    def _observation(self) -> dict:
        sim = self.sim
        clip = sim.to_clip(sim.frame, sim.frame)
        if self.perception == "camera":
            clip = _as_detected(clip, camera_perception(clip, self.camera, generator=self._camera_generator))
        window = observation_windows(
            clip, history_len=1, max_objects=self.max_objects, radius=self.radius, perception="oracle"
        )[0]
        ids = window.get(keys.OBJECT_ID)  # [N], -1 padding
        world_ego, world_objects = world_rows(clip, 0, ids)
        return {
            keys.OBJECTS: {
                "state": window.get(keys.OBJECT_STATE).numpy().astype(np.float32),
                "mask": window.get(keys.OBJECT_MASK).numpy(),
                "id": ids.numpy(),
            },
            keys.EGO: {"state": window.get(keys.EGO_STATE).numpy().astype(np.float32)},
            keys.WORLD: {
                keys.WORLD_EGO[-1]: world_ego.numpy(),
                keys.WORLD_OBJECTS[-1]: world_objects.numpy(),
            },
        }


def _as_detected(clip, detections: dict):
    # A one-frame clip of what the camera detects, at the detected positions and velocities: the
    # world rows (and so RiskMonitor's history) then hold what the camera saw, nothing else.
    detected = detections[keys.CLIP_ACTOR_DETECTED]  # [1, M]
    clip = clip.clone()
    clip.set(keys.CLIP_ACTOR_PRESENT, clip.get(keys.CLIP_ACTOR_PRESENT) & detected)
    for key, observed in (
        (keys.CLIP_ACTOR_XY, keys.CLIP_ACTOR_OBSERVED_XY),
        (keys.CLIP_ACTOR_VELOCITY, keys.CLIP_ACTOR_OBSERVED_VELOCITY),
    ):
        value = clip.get(key)
        clip.set(key, torch.where(detected.unsqueeze(-1), detections[observed].to(value.dtype), value))
    return clip


@cache
def _gym_class() -> type:
    import_highway_env()  # also gymnasium's quiet logger and a headless renderer
    import gymnasium

    return type(
        "HighwayScenarioEnv", (HighwayScenarioEnv, gymnasium.Env), {"__doc__": HighwayScenarioEnv.__doc__}
    )


def highway_gym_env(scenario: str = "collision", **kwargs) -> HighwayScenarioEnv:
    """A :class:`HighwayScenarioEnv` (a ``gymnasium.Env``); keyword arguments are its constructor's."""
    return _gym_class()(scenario, **kwargs)


# --- the commanded ego ---------------------------------------------------------------------------


def _take_commands(ego) -> None:
    # The recipe's ego, as placed (its state and blind spots kept), now also obeying env commands.
    ego.__class__ = _commanded_class(type(ego))
    ego.command, ego.brake_deceleration = FOLLOW, BRAKE_DECELERATION


@cache
def _commanded_class(base: type) -> type:
    """``base`` (the recipe's IDM driver) obeying ``self.command`` on top of its own decisions."""

    class CommandedVehicle(base):
        command: int = FOLLOW
        brake_deceleration: float = BRAKE_DECELERATION

        def act(self, action=None):
            if self.command == FOLLOW or self.crashed:
                return super().act(action)
            # brake and keep_lane: no new lane change, and an unfinished one (another lane of the same
            # road; a route's next segment is not a lane change) returns to the current lane
            target, current = self.target_lane_index, self.lane_index
            if target is not None and current is not None and target[:2] == current[:2]:
                self.target_lane_index = current
            enabled, self.enable_lane_change = self.enable_lane_change, False
            try:
                super().act(action)
            finally:
                self.enable_lane_change = enabled
            if self.command == BRAKE:
                # at least the brake's deceleration (the IDM may ask for more), but never backwards:
                # no more than what stops the vehicle within this 50 ms frame
                stop = -max(float(self.speed), 0.0) * 20.0
                self.action["acceleration"] = max(
                    min(float(self.action["acceleration"]), -self.brake_deceleration), stop
                )

    CommandedVehicle.__name__ = f"Commanded{base.__name__}"
    return CommandedVehicle


def make_highway_env(
    scenario: str = "collision",
    *,
    family: str | Sequence[str] | None = None,
    split: str = "test",
    seed: int | None = None,
    max_objects: int = 16,
    radius: float = 50.0,
    max_steps: int | None = None,
    device: torch.device | str | None = None,
    **kwargs,
):
    """The scenario env wrapped for TorchRL (:class:`~torchrl.envs.GymWrapper`, categorical actions).

    Args:
        scenario, family, split, max_objects, radius, max_steps: see :class:`HighwayScenarioEnv`.
        seed: seeds the episode draws; batched envs (``SerialEnv``/``ParallelEnv``) get one seed
            per worker from their own ``set_seed``.
        device: where the env's tensors live.
        **kwargs: other :class:`HighwayScenarioEnv` arguments (``brake_deceleration``, ...).

    Returns:
        a ``GymWrapper`` with batch size []: observation keys as in the module docstring,
        ``"action"`` int64 in ``[0, 3)`` (:data:`ACTIONS`), ``"reward"``, ``"done"``,
        ``"terminated"``, ``"truncated"`` and ``keys.CRASHED``.
    """
    from torchrl.data import Categorical
    from torchrl.envs import GymWrapper
    from torchrl.envs.gym_like import default_info_dict_reader

    gym_env = highway_gym_env(
        scenario,
        family=family,
        split=split,
        seed=seed,
        max_objects=max_objects,
        radius=radius,
        max_steps=max_steps,
        **kwargs,
    )
    env = GymWrapper(gym_env, categorical_action_encoding=True, device=device)
    # TorchRL's spec conversion renames every nested "state" to "observation" (its name for a lone
    # state vector) while its observation reader renames only a top-level one: restore the schema's names.
    spec = env.observation_spec.clone()
    for group in (keys.OBJECTS, keys.EGO):
        spec[group, "state"] = spec[group].pop("observation")
    env.observation_spec = spec
    reader = default_info_dict_reader([keys.CRASHED], spec=[Categorical(2, shape=(), dtype=torch.bool)])
    env.set_info_dict_reader(reader)
    return env


__all__ = [
    "ACTIONS",
    "BRAKE",
    "FOLLOW",
    "KEEP_LANE",
    "HighwayScenarioEnv",
    "highway_gym_env",
    "make_highway_env",
]
