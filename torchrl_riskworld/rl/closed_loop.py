"""Closed-loop driving of command policies on the highway env, with 95 % intervals.

:func:`drive_episode` runs one scene of :func:`~torchrl_riskworld.rl.make_highway_env` (or the env
under a transform) with a policy that picks a command of ``rl.env.ACTIONS`` per frame from the
current observation and the frame history; :func:`summarise_episodes` reports the collision rate
(Wilson interval), the mean speed and the distance driven (percentile-bootstrap intervals of the
mean over episodes). ``examples/imagination_policy.py`` compares policies with them.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_riskworld import keys
from torchrl_riskworld.rl.env import FOLLOW
from torchrl_riskworld.rl.world import FrameHistory

_SPEED = keys.EGO_STATE_FIELDS.index("speed")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for z = 1.96); (0, 1) for n = 0.

    Examples:
        >>> [round(v, 3) for v in wilson_interval(0, 10)]
        [0.0, 0.278]
        >>> [round(v, 3) for v in wilson_interval(5, 10)]
        [0.237, 0.763]
    """
    if not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}, {n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_interval(
    values: list[float], *, level: float = 0.95, resamples: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``values`` (seeded: the same values give the same
    interval).

    Examples:
        >>> bootstrap_interval([3.0, 3.0, 3.0])
        (3.0, 3.0)
        >>> lo, hi = bootstrap_interval([0.0, 1.0, 2.0, 3.0, 4.0])
        >>> 0.0 <= lo < 2.0 < hi <= 4.0
        True
    """
    if not values:
        return math.nan, math.nan
    data = np.asarray(values, dtype=np.float64)
    draws = np.random.default_rng(seed).integers(0, len(data), size=(resamples, len(data)))
    means = data[draws].mean(axis=1)
    alpha = (1.0 - level) / 2
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


Policy = Callable[[TensorDictBase, FrameHistory], int]


@torch.no_grad()
def drive_episode(env, policy: Policy, *, seed: int, history: FrameHistory) -> dict:
    """One scene (``env.reset(seed=seed)``) driven by ``policy`` until the ego crashes or the episode ends.

    Before every step the frame is appended to ``history`` (cleared at the reset), then
    ``policy(observation, history)`` returns the command.

    Returns:
        ``{"seed", "crashed", "frames", "distance" [m] (the ego's world-frame path length),
        "mean_speed" [m/s] (over the frames after each step), "overrides" (frames not ``follow``)}``.
    """
    td = env.reset(seed=seed)  # one scene build (set_seed would build one, reset another)
    history.clear()
    distance, speeds, overrides = 0.0, [], 0
    while True:
        history.append(*(td.get(key) for key in (keys.WORLD_EGO, keys.WORLD_OBJECTS, keys.OBJECT_ID)))
        command = int(policy(td, history))
        overrides += int(command != FOLLOW)
        before = td.get(keys.WORLD_EGO)[:2]
        after = env.step(td.set("action", torch.tensor(command))).get("next")
        distance += float(torch.linalg.vector_norm(after.get(keys.WORLD_EGO)[:2] - before))
        speeds.append(float(after.get(keys.EGO_STATE)[_SPEED]))
        if bool(after.get("done")):
            return {
                "seed": seed,
                "crashed": bool(after.get(keys.CRASHED)),
                "frames": len(speeds),
                "distance": distance,
                "mean_speed": sum(speeds) / len(speeds),
                "overrides": overrides,
            }
        td = after


def summarise_episodes(episodes: list[dict]) -> dict:
    """Collision rate, mean speed [m/s] and distance [m] of episodes, each with its 95 % interval.

    The speed is each episode's mean speed averaged over episodes (so that every scene weighs the
    same, and the interval is over scenes); ``override_rate`` is the share of frames not ``follow``.
    """
    n = len(episodes)
    crashes = sum(e["crashed"] for e in episodes)
    speeds = [e["mean_speed"] for e in episodes]
    distances = [e["distance"] for e in episodes]
    frames = sum(e["frames"] for e in episodes)
    return {
        "episodes": n,
        "collisions": crashes,
        "collision_rate": crashes / n if n else math.nan,
        "collision_rate_ci": list(wilson_interval(crashes, n)),
        "mean_speed": float(np.mean(speeds)) if n else math.nan,
        "mean_speed_ci": list(bootstrap_interval(speeds)),
        "distance": float(np.mean(distances)) if n else math.nan,
        "distance_ci": list(bootstrap_interval(distances)),
        "override_rate": sum(e["overrides"] for e in episodes) / max(frames, 1),
    }
