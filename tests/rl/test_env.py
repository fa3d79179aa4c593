import math
from functools import partial

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv, check_env_specs

from torchrl_riskworld import keys
from torchrl_riskworld.rl import BRAKE, FOLLOW, KEEP_LANE, make_highway_env
from torchrl_riskworld.rl.env import BRAKE_DECELERATION, COLLISION_PENALTY, REWARD_SPEED, highway_gym_env

FAST = dict(family="intersection", max_objects=4)  # few vehicles: ~10 ms a step


def test_specs_hold_and_the_schema_keys_are_there():
    env = make_highway_env(scenario="interactive", seed=0, **FAST)
    check_env_specs(env)
    td = env.reset()
    assert td.get(keys.OBJECT_STATE).shape == (4, len(keys.OBJECT_STATE_FIELDS))
    assert td.get(keys.OBJECT_MASK).dtype == torch.bool and td.get(keys.OBJECT_ID).dtype == torch.int64
    assert td.get(keys.EGO_STATE).shape == (len(keys.EGO_STATE_FIELDS),)
    assert td.get(keys.WORLD_EGO).shape == (8,) and td.get(keys.WORLD_OBJECTS).shape == (4, 8)
    assert env.action_spec.n == 3 and td.get(keys.CRASHED).dtype == torch.bool
    env.close()


def test_object_state_is_the_world_frame_seen_from_the_ego():
    env = make_highway_env(scenario="interactive", family="highway", max_objects=6, seed=1)
    td = env.rollout(15, lambda td: td.set("action", torch.tensor(FOLLOW)))
    env.close()
    frames = td.get("next")
    for t in (0, 14):
        frame = frames[t]
        mask, ids = frame.get(keys.OBJECT_MASK), frame.get(keys.OBJECT_ID)
        assert mask.any() and ((ids >= 0) == mask).all()
        ego, objects, state = (
            frame.get(keys.WORLD_EGO),
            frame.get(keys.WORLD_OBJECTS),
            frame.get(keys.OBJECT_STATE),
        )
        c, s = math.cos(ego[2]), math.sin(ego[2])
        d = objects[:, :2] - ego[:2]
        forward, left = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]  # rotate by -heading
        torch.testing.assert_close(state[mask, 0], forward[mask], atol=1e-4, rtol=0)
        torch.testing.assert_close(state[mask, 1], left[mask], atol=1e-4, rtol=0)
        torch.testing.assert_close(state[mask, 4], torch.cos(objects[mask, 2] - ego[2]), atol=1e-5, rtol=0)
        category = objects[mask, 7].long()
        assert (state[mask, 8:].argmax(-1) == category).all()
        distance = state[mask, :2].norm(dim=-1)
        assert (distance[1:] >= distance[:-1]).all() and (distance <= 50.0).all()  # nearest first, in radius
        assert (state[~mask] == 0).all() and (objects[~mask] == 0).all()
        torch.testing.assert_close(frame.get(keys.EGO_STATE)[0], ego[3])  # speed


def test_ids_are_stable_across_frames():
    env = make_highway_env(
        scenario="interactive", family="highway", max_objects=8, seed=2, perception="oracle"
    )
    frames = env.rollout(20, lambda td: td.set("action", torch.tensor(FOLLOW))).get("next")
    env.close()
    where = {}
    for t in range(20):
        for slot, actor in enumerate(frames[t].get(keys.OBJECT_ID).tolist()):
            if actor < 0:
                continue
            xy = frames[t].get(keys.WORLD_OBJECTS)[slot, :2]
            if actor in where and where[actor][0] == t - 1:
                assert (xy - where[actor][1]).norm() < 40.0 * 0.05  # at most 40 m/s for one 50 ms frame
            where[actor] = (t, xy)
    assert len(where) >= 3


def test_camera_candidates_are_detections_of_the_recorded_actors():
    def run(perception):
        env = make_highway_env(
            scenario="interactive", family="highway", max_objects=16, seed=2, perception=perception
        )
        frames = env.rollout(20, lambda td: td.set("action", torch.tensor(FOLLOW))).get("next")
        env.close()
        return frames

    camera, oracle = run("camera"), run("oracle")
    torch.testing.assert_close(camera[keys.WORLD_EGO], oracle[keys.WORLD_EGO])  # the same scene and ego
    seen = fewer = 0
    for t in range(20):
        ids = {a: s for s, a in enumerate(oracle[t].get(keys.OBJECT_ID).tolist()) if a >= 0}
        detected = [(s, a) for s, a in enumerate(camera[t].get(keys.OBJECT_ID).tolist()) if a >= 0]
        assert {a for _, a in detected} <= set(ids)  # only recorded actors are detected
        fewer += len(detected) < len(ids)
        ego = camera[t].get(keys.WORLD_EGO)
        heading = torch.stack((ego[2].cos(), ego[2].sin()))
        for slot, actor in detected:
            seen += 1
            cam_xy = camera[t].get(keys.WORLD_OBJECTS)[slot, :2]
            true_xy = oracle[t].get(keys.WORLD_OBJECTS)[ids[actor], :2]
            gap = (true_xy - ego[:2]).norm()
            assert (cam_xy - true_xy).norm() < 5 * (
                0.05 + 0.01 * gap
            ) * 2  # the camera's noise, 5 sigma per axis
            assert float((true_xy - ego[:2]) @ heading) > -5.0  # in front of the ego (a 120° field of view)
    assert seen > 0 and fewer > 0  # the camera misses some recorded actors (those behind, at least)
    with pytest.raises(ValueError, match="perception"):
        make_highway_env(scenario="interactive", perception="lidar")


def speeds(env, actions):
    out = []
    for action in actions:
        _, _, _, _, info = env.step(action)
        out.append(float(info["speed"]))
    return np.array(out)


def test_brake_decelerates_at_its_rate_and_stops_without_reversing():
    env = highway_gym_env("collision", seed=0, **FAST)
    env.reset()
    v0 = speeds(env, [FOLLOW] * 5)[-1]
    braking = speeds(env, [BRAKE] * 10)
    # 10 frames of 50 ms at BRAKE_DECELERATION (the IDM's own command is clipped to the same 6 m/s²)
    assert braking[-1] == pytest.approx(v0 - 10 * 0.05 * BRAKE_DECELERATION, abs=1e-6)
    stopped = speeds(env, [BRAKE] * 60)
    assert stopped.min() == 0.0 and stopped[-1] == 0.0
    env.close()


def test_keep_lane_abandons_a_lane_change_and_follow_does_not():
    env = highway_gym_env("interactive", family="highway", seed=0, max_objects=4)
    env.reset()
    ego = env.sim.ego
    road, lane = ego.lane_index[:2], ego.lane_index[2]
    lanes = len(env.sim.road.network.graph[road[0]][road[1]])
    other = (*road, lane + 1 if lane + 1 < lanes else lane - 1)
    ego.target_lane_index = other
    env.step(KEEP_LANE)
    assert ego.target_lane_index == ego.lane_index and ego.lane_index[2] == lane
    assert ego.enable_lane_change is False  # the recipe's setting is restored after the command
    env.close()


def test_the_blind_ego_crashes_in_a_collision_scene_and_the_episode_ends():
    env = highway_gym_env("collision", seed=0, **FAST)
    env.reset()
    terminated = truncated = False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(FOLLOW)
    assert terminated and not truncated and bool(info["crashed"]) and env.steps < env.max_steps
    assert reward == pytest.approx(float(info["speed"]) / REWARD_SPEED - COLLISION_PENALTY)
    env.close()


def test_accepted_only_builds_the_generators_scene():
    from torchrl_riskworld.data.scenarios.episode import generate_clip, scene_seed
    from torchrl_riskworld.data.scenarios.roads import layouts_in

    env = highway_gym_env("interactive", seed=1, accepted_only=True, **FAST)
    raw = highway_gym_env("interactive", seed=1, **FAST)
    drawn = []
    for _ in range(2):
        info = env.reset()[1]
        raw.reset()  # the same draws (layout, seed) without the generator
        layout = next(lay for lay in layouts_in(FAST["family"], "test") if lay.layout_id == info["layout"])
        seed = raw._info()["scene_seed"]
        _, annotation = generate_clip("interactive", layout, seed, render=False)
        assert info["scene_seed"] == scene_seed(seed, annotation.extra["attempts"] - 1)
        drawn.append(info["scene_seed"])
        # The plain IDM ego yields without a collision on an accepted interactive scene.
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(FOLLOW)
        assert truncated and not info["crashed"]
    assert drawn[0] != drawn[1]
    env.close(), raw.close()


def test_max_steps_truncates_and_seeds_reproduce_scenes():
    one, two = (highway_gym_env("interactive", seed=3, max_steps=4, **FAST) for _ in range(2))
    (a, info_a), (b, info_b) = one.reset(), two.reset()
    assert info_a["scene_seed"] == info_b["scene_seed"] and info_a["layout"] == info_b["layout"]
    for _ in range(4):
        a, _, _, truncated_a, _ = one.step(FOLLOW)
        b, _, _, _, _ = two.step(FOLLOW)
    assert truncated_a
    np.testing.assert_array_equal(
        a[keys.WORLD][keys.WORLD_OBJECTS[-1]], b[keys.WORLD][keys.WORLD_OBJECTS[-1]]
    )
    assert one.reset()[1]["scene_seed"] != info_a["scene_seed"]  # the next episode is another scene
    one.close(), two.close()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="unknown scenario"):
        highway_gym_env("crash")
    with pytest.raises(ValueError, match="road family"):
        highway_gym_env("collision", family="parking")
    with pytest.raises(ValueError, match="split"):
        highway_gym_env("collision", split="holdout")
    with pytest.raises(ValueError, match="radius"):
        highway_gym_env("collision", radius=80.0)
    env = highway_gym_env("collision", **FAST)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(FOLLOW)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(5)
    env.close()


def test_serial_env_of_two():
    env = SerialEnv(2, partial(make_highway_env, scenario="obstacle", **FAST))
    check_env_specs(env, seed=0)
    rollout = env.rollout(3)
    assert rollout.get(("next", *keys.OBJECT_STATE)).shape == (2, 3, 4, len(keys.OBJECT_STATE_FIELDS))
    assert not (rollout.get(("next", *keys.WORLD_EGO))[0] == rollout.get(("next", *keys.WORLD_EGO))[1]).all()
    env.close()


@pytest.mark.slow
def test_parallel_env_of_two():
    env = ParallelEnv(2, partial(make_highway_env, scenario="non-interactive", **FAST))
    try:
        env.set_seed(0)
        rollout = env.rollout(3)
        assert rollout.get(("next", *keys.OBJECT_ID)).shape == (2, 3, 4)
    finally:
        env.close()
