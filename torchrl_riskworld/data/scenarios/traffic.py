"""Distractors: the surrounding traffic and the parked objects that make a distance rule insufficient.

Every clip, whatever its type, gets vehicles in the adjacent lanes (some alongside the ego, a
few metres away), traffic ahead and behind, trucks among them, and static objects on the
shoulder, off the ego's path. They drive IDM without lane changes unless asked, so that the only
interaction of a clip is the one its recipe scripts (the generator rejects clips where another
actor interferes).
"""

from __future__ import annotations

from torchrl_riskworld.data.scenarios.script import Script

LANE_WIDTH = 4.0  # [m], highway-env's default


def main_lanes(script: Script) -> list[tuple]:
    """The lane indices of the road the ego starts on (first road segment), left to right."""
    layout = script.layout
    lanes = layout.param("lanes")
    road = ("0", "1") if layout.family == "highway" else ("a", "b")
    return [(*road, index) for index in range(lanes)]


def populate(
    script: Script,
    ego_lane: tuple,
    ego_s: float,
    ego_speed: float,
    *,
    keep_clear: list[tuple[tuple, float, float]] = (),
    clear_ahead: float = 60.0,
    lane_change_probability: float = 0.0,
) -> None:
    """Fill the main lanes around the ego with IDM traffic.

    Args:
        script: the script being built.
        ego_lane, ego_s, ego_speed: where the ego starts [m], and its speed [m/s].
        keep_clear: (lane, s_min, s_max) stretches kept empty for the recipe's own actors.
        clear_ahead: the ego's lane is kept empty this far ahead of it [m].
        lane_change_probability: share of distractors allowed to change lanes (MOBIL).
    """
    rng = script.rng
    clear = [(ego_lane, ego_s - 35.0, ego_s + clear_ahead), *keep_clear]
    for lane in main_lanes(script):
        s = ego_s - 80.0 + rng.uniform(0.0, 15.0)
        while s < ego_s + 160.0:
            blocked = any(lane == c_lane and lo - 12.0 <= s <= hi + 12.0 for c_lane, lo, hi in clear)
            if not blocked:
                truck = rng.random() < 0.15
                same_lane = lane == ego_lane
                # Vehicles behind the ego in its own lane stay slower, so that no one drives into it.
                base = ego_speed - rng.uniform(2.0, 5.0) if same_lane and s < ego_s else ego_speed + rng.uniform(-6.0, 2.0)
                speed = max(12.0, base - (3.0 if truck else 0.0))
                script.vehicle(
                    lane, s, speed, target_speed=speed, lane_change=bool(rng.random() < lane_change_probability),
                    length=rng.uniform(10.0, 12.0) if truck else None, width=2.5 if truck else None,
                )  # fmt: skip
            s += rng.uniform(25.0, 60.0)


def shoulder_objects(script: Script, ego_s: float, count: tuple[int, int] = (0, 3)) -> None:
    """Parked objects on the shoulders, beside the road: near the ego's path but never on it."""
    rng = script.rng
    lanes = main_lanes(script)
    for _ in range(int(rng.integers(count[0], count[1] + 1))):
        left = rng.random() < 0.5
        lane = lanes[0] if left else lanes[-1]
        lateral = (LANE_WIDTH / 2 + rng.uniform(1.5, 3.0)) * (-1.0 if left else 1.0)
        script.obstacle(lane, ego_s + rng.uniform(-20.0, 140.0), lateral, size=rng.uniform(1.0, 2.5))
