"""Plans scored in one forward equal the imagination env's scores; the warm-started planner's choices."""

import pytest
import torch

from tests.rl.plan_scenes import CFG, stopped_car_ahead
from torchrl_riskworld import keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.rl import BRAKE, FOLLOW
from torchrl_riskworld.rl.command_env import PolicyReward, make_policy_reward
from torchrl_riskworld.rl.model_based import ObjectImaginationEnv, score_action_sequences
from torchrl_riskworld.rl.plan_search import WarmStartPlanner, plan_returns

H = CFG.horizon
REWARD = dict(
    progress_weight=1.0, risk_weight=0.5, proximity_weight=1.0, safe_distance=5.0, collision_penalty=10.0
)


def kinematic_model(seed=0, residual=0.0):
    """An untrained kinematic model; ``residual`` > 0 gives its step head non-zero corrections."""
    torch.manual_seed(seed)
    model = make_riskworld(CFG).eval()
    if residual:
        with torch.no_grad():
            model.heads.module.step.net.net[-1].weight.normal_(0.0, residual)
    return model


def random_window(seed):
    generator = torch.Generator().manual_seed(seed)
    return make_dummy_batch(CFG, [1], num_objects=2, generator=generator).exclude(keys.TARGET, keys.FEATURES)


@pytest.mark.parametrize("terminate_on_contact", [False, True])
@pytest.mark.parametrize("scene", ["stopped car", "random"])
def test_one_forward_scores_equal_the_imagination_env(scene, terminate_on_contact):
    model = kinematic_model(residual=0.1)
    window = stopped_car_ahead(distance=30.0) if scene == "stopped car" else random_window(3)
    generator = torch.Generator().manual_seed(1)
    actions = torch.stack(
        (
            torch.empty(5, H).uniform_(-6.0, 3.0, generator=generator),
            0.2 * torch.randn(5, H, generator=generator),
        ),
        dim=-1,
    )  # [S, H, A]
    actions[0] = 0.0  # keep speed: reaches the stopped car
    kwargs = dict(REWARD, max_steps=H, terminate_on_contact=terminate_on_contact)
    env = ObjectImaginationEnv(
        model, num_objects=2, batch_size=[], reward_module=make_policy_reward(**kwargs)
    )
    with torch.no_grad():
        expected = score_action_sequences(env, window, actions)
    got = plan_returns(model, window, actions, PolicyReward(**kwargs))
    torch.testing.assert_close(got, expected, atol=1e-3, rtol=1e-5)
    if scene == "stopped car":  # keeping speed drives 60 m but meets the car: contact and proximity cost
        assert got[0] < 20.0 * H * 0.05 - REWARD["collision_penalty"]


def test_plan_returns_refusals():
    model = kinematic_model()
    reward = PolicyReward(max_steps=H)
    with pytest.raises(ValueError, match="one window"):
        plan_returns(model, random_window(0).expand(2).clone(), torch.zeros(1, H, 2), reward)
    with pytest.raises(ValueError, match=r"\[S, H, A\]"):
        plan_returns(model, random_window(0), torch.zeros(H, 2), reward)
    with pytest.raises(ValueError, match="future_action"):
        plan_returns(model, random_window(0), torch.zeros(1, H - 1, 2), reward)


@pytest.mark.parametrize("update", ["cem", "mppi"])
def test_the_planner_keeps_the_idm_unless_the_model_foresees_a_collision(update):
    model = kinematic_model()  # zero residual: the plans' own kinematics, the car stopped where it is
    reward = PolicyReward(**REWARD, max_steps=H)
    planner = WarmStartPlanner(model, reward, update=update, candidates=32, top_k=4, iterations=3)
    # a stopped car 40 m ahead of the ego at 20 m/s: keeping speed reaches it after 2 s, braking at 6 m/s²
    # stops 6.55 m short of it (tests/rl/test_plans.py)
    window = stopped_car_ahead(distance=40.0)
    ego = window.get(keys.EGO_STATE).clone()
    ego[0, 1:] = 0.0  # the IDM's latest action: keep speed, straight
    window.set(keys.EGO_STATE, ego)
    assert planner.manual_seed(0)(window).tolist() == [BRAKE]
    # the same car 200 m ahead: nothing to avoid within the 3 s horizon, and the IDM's plan is kept
    assert planner.manual_seed(0)(stopped_car_ahead(distance=200.0).set(keys.EGO_STATE, ego)).tolist() == [
        FOLLOW
    ]
    # the draws are the planner's own: the same seed plans the same
    torch.testing.assert_close(planner.manual_seed(5).plan(window), planner.manual_seed(5).plan(window))


def test_planner_refusals():
    model = kinematic_model()
    reward = PolicyReward(max_steps=H)
    with pytest.raises(ValueError, match="update"):
        WarmStartPlanner(model, reward, update="sgd")
    with pytest.raises(ValueError, match="top_k"):
        WarmStartPlanner(model, reward, candidates=4, top_k=8)
    with pytest.raises(ValueError, match="initial_std"):
        WarmStartPlanner(model, reward, initial_std=(1.0,))
    with pytest.raises(ValueError, match="action-conditioned"):
        WarmStartPlanner(make_riskworld(CFG.replace(action_dim=0)), reward)
    with pytest.raises(ValueError, match="one window"):
        WarmStartPlanner(model, reward)(random_window(0).expand(2).clone())
