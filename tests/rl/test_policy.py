import math

import pytest
import torch
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.modules.planners import CEMPlanner

from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.rl import ACTIONS, BRAKE, FOLLOW, KEEP_LANE
from torchrl_riskworld.rl.closed_loop import bootstrap_interval, summarise_episodes, wilson_interval
from torchrl_riskworld.rl.model_based import ObjectImaginationEnv
from torchrl_riskworld.rl.policy import (
    CommandImaginationEnv,
    CommandPolicy,
    PlannerCommandPolicy,
    PolicyReward,
    command_actions,
    make_actor,
    make_policy_reward,
    nearest_command,
    train_imagination_policy,
)

CFG = RiskWorldConfig.tiny(action_dim=2, use_world_features=False)


@pytest.fixture
def model():
    torch.manual_seed(0)
    return make_riskworld(CFG).eval()


def scenes(batch_size: int, seed: int = 0):
    return make_dummy_batch(CFG, [batch_size], generator=torch.Generator().manual_seed(seed))


def test_command_actions_per_command_and_clamped():
    ego = torch.tensor([[20.0, -1.5, 0.05], [10.0, 9.0, -3.0]])  # speed, acceleration, yaw rate
    actions = command_actions(ego, brake_deceleration=6.0)
    assert actions.shape == (2, len(ACTIONS), 2)
    assert actions[0, FOLLOW].tolist() == pytest.approx([-1.5, 0.05])  # the IDM's latest decision, held
    assert actions[0, BRAKE].tolist() == [-6.0, 0.0]
    assert actions[0, KEEP_LANE].tolist() == pytest.approx([-1.5, 0.0])
    assert actions[1, FOLLOW].tolist() == [6.0, -1.0]  # clamped to the imagination's bounds


def test_nearest_command_snaps_and_prefers_follow_on_ties():
    commands = command_actions(torch.tensor([15.0, 1.0, 0.0]))  # follow = keep_lane = (1, 0)
    action = torch.tensor([[1.0, 0.0], [-5.0, 0.0], [1.0, 0.4], [-2.0, 0.0]])  # -2 is nearer 1 than -6
    assert nearest_command(action, commands.expand(4, 3, 2)).tolist() == [FOLLOW, BRAKE, FOLLOW, FOLLOW]
    turning = command_actions(torch.tensor([15.0, 1.0, 0.5]))  # follow turns, keep_lane does not
    assert nearest_command(torch.tensor([1.0, 0.1]), turning).item() == KEEP_LANE


def test_policy_reward_terms_by_hand():
    reward = PolicyReward(
        progress_weight=2.0,
        risk_weight=1.0,
        proximity_weight=3.0,
        safe_distance=4.0,
        collision_penalty=7.0,
        max_steps=2,
        terminate_on_contact=True,
    )
    mask = torch.tensor([[True, True], [False, False]])
    r, terminated, truncated, done = reward(
        torch.tensor([[0.5], [1.0]]),
        torch.tensor([[0.2, 0.6], [0.9, 0.9]]),
        torch.tensor([[3.0, 10.0], [0.0, 0.0]]),
        torch.tensor([[True, False], [True, True]]),
        mask,
        torch.tensor([[2], [1]]),
    )
    # row 0: 2 * 0.5 - 0.6 - 3 * (1 - 3 / 4) - 7; row 1: no valid candidate, only progress
    assert r.squeeze(-1).tolist() == pytest.approx([1.0 - 0.6 - 0.75 - 7.0, 2.0])
    assert terminated.squeeze(-1).tolist() == [True, False] and truncated.squeeze(-1).tolist() == [
        True,
        False,
    ]
    assert done.squeeze(-1).tolist() == [True, False]
    empty = reward(
        torch.ones(1, 1),
        torch.zeros(1, 0),
        torch.zeros(1, 0),
        torch.zeros(1, 0, dtype=torch.bool),
        torch.zeros(1, 0, dtype=torch.bool),
        torch.ones(1, 1, dtype=torch.int64),
    )
    assert empty[0].item() == 2.0
    with pytest.raises(ValueError):
        PolicyReward(safe_distance=0.0, max_steps=1)


def test_command_env_specs_and_brake_equals_the_continuous_env(model):
    scene = scenes(3)
    env = CommandImaginationEnv(model, scene=scene, batch_size=[3])
    check_env_specs(env)
    plain = ObjectImaginationEnv(
        model, scene=scene, batch_size=[3], reward_module=make_policy_reward(max_steps=CFG.horizon)
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        start = env.reset()
        commands = start.get(keys.IMAGINED_COMMANDS)
        assert commands.shape == (3, len(ACTIONS), 2)
        assert torch.equal(commands, command_actions(scene.get(keys.EGO_STATE)))
        one_hot = torch.zeros(3, len(ACTIONS))
        one_hot[:, BRAKE] = 1.0
        stepped = env.step(start.set("action", one_hot)).get("next")
        reference = plain.step(plain.reset().set("action", commands[:, BRAKE])).get("next")
    for key in (keys.IMAGINED_XY, keys.IMAGINED_CURVE, keys.IMAGINED_EGO_SPEED, "reward"):
        torch.testing.assert_close(stepped.get(key), reference.get(key))
    assert torch.equal(stepped.get(keys.IMAGINED_COMMANDS), commands)  # held over the imagination


def test_actor_draws_straight_through_one_hots(model):
    env = CommandImaginationEnv(model, scene=scenes(4), batch_size=[4])
    actor = make_actor(16)
    with set_exploration_type(ExplorationType.RANDOM):
        action = actor(env.reset()).get("action")
    assert action.shape == (4, len(ACTIONS)) and action.requires_grad
    torch.testing.assert_close(
        action.detach().sum(-1), torch.ones(4)
    )  # one-hot, to rounding (straight-through)
    action[:, BRAKE].sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_training_updates_the_actor_and_leaves_the_world_model_alone(model):
    before = {name: p.clone() for name, p in model.named_parameters()}
    trained = train_imagination_policy(
        model, lambda b: scenes(b, seed=int(torch.randint(100, ()))), steps=3, batch_size=4, hidden_dim=16
    )
    assert len(trained.history) == 3
    row = trained.history[-1]
    assert {"loss_actor", "loss_value", "reward", "share_follow", "share_brake", "share_keep_lane"} <= set(
        row
    )
    assert math.isfinite(row["loss_actor"]) and math.isfinite(row["loss_value"])
    assert sum(row[f"share_{name}"] for name in ACTIONS) == pytest.approx(1.0)
    for name, p in model.named_parameters():
        assert torch.equal(p, before[name]) and p.requires_grad  # frozen while training, restored after
    fresh = make_actor(16)
    assert any(
        not torch.equal(a, b) for a, b in zip(trained.actor.parameters(), fresh.parameters(), strict=True)
    )
    with pytest.raises(ValueError, match="terminate_on_contact"):
        train_imagination_policy(
            model, scenes, steps=1, batch_size=2, reward_kwargs={"terminate_on_contact": True}
        )


def test_command_policies_on_one_window(model):
    window = scenes(1)
    learned = CommandPolicy(
        make_actor(16), CommandImaginationEnv(model, num_objects=CFG.max_objects, batch_size=[])
    )
    command = learned(window)
    assert command.shape == (1,) and command.dtype == torch.int64 and 0 <= int(command) < len(ACTIONS)
    planner_env = ObjectImaginationEnv(
        model,
        num_objects=CFG.max_objects,
        batch_size=[],
        reward_module=make_policy_reward(max_steps=CFG.horizon),
    )
    torch.manual_seed(0)
    cem = PlannerCommandPolicy(
        CEMPlanner(planner_env, planning_horizon=CFG.horizon, optim_steps=2, num_candidates=8, top_k=2)
    )
    command = cem(window)
    assert command.shape == (1,) and 0 <= int(command) < len(ACTIONS)
    with pytest.raises(ValueError, match="one window"):
        cem(scenes(2))


def test_intervals_and_summary_by_hand():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert bootstrap_interval([2.0, 2.0]) == (2.0, 2.0)
    assert bootstrap_interval([1.0, 5.0, 9.0]) == bootstrap_interval([1.0, 5.0, 9.0])  # seeded
    episodes = [
        {"crashed": True, "frames": 10, "distance": 100.0, "mean_speed": 10.0, "overrides": 5},
        {"crashed": False, "frames": 30, "distance": 300.0, "mean_speed": 20.0, "overrides": 0},
    ]
    row = summarise_episodes(episodes)
    assert row["collision_rate"] == 0.5 and row["collisions"] == 1 and row["episodes"] == 2
    assert row["mean_speed"] == 15.0 and row["distance"] == 200.0 and row["override_rate"] == 5 / 40
    lo, hi = row["distance_ci"]
    assert 100.0 <= lo <= 200.0 <= hi <= 300.0
