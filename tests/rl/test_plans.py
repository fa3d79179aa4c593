"""Planner-conditioned rollouts: the candidate plans' actions and the model's answer on a hand-built scene."""

import pytest
import torch

from tests.rl.plan_scenes import CFG, stopped_car_ahead
from torchrl_riskworld import keys, make_riskworld
from torchrl_riskworld.geometry import ego_displacement
from torchrl_riskworld.rl.plans import (
    PLAN_MIN_DIST,
    PLAN_RISK,
    PLAN_XY,
    PLANS,
    plan_actions,
    risk_under_plans,
)


def test_plan_actions_drive_what_they_say():
    speed = torch.tensor([20.0, 10.0])
    actions = plan_actions(speed, horizon=80, dt=0.05, brake_deceleration=5.0)  # [2, 4, 80, 2]
    assert actions.shape == (2, len(PLANS), 80, 2)
    end = ego_displacement(speed.unsqueeze(-1).expand(2, 4), actions, 0.05)[..., -1, :]  # [2, 4, 2] after 4 s
    keep, brake, left, right = end.unbind(-2)
    torch.testing.assert_close(keep, torch.stack((speed * 4.0, torch.zeros(2)), -1))
    # braking at 5 m/s² stops after v²/2a (Euler steps: within one step's travel)
    assert torch.allclose(brake[:, 0], speed.square() / 10.0, atol=speed.max().item() * 0.05)
    torch.testing.assert_close(brake[:, 1], torch.zeros(2))
    torch.testing.assert_close(left[:, 1], torch.full((2,), 4.0), atol=0.05, rtol=0)  # a lane to the left
    torch.testing.assert_close(right[:, 1], -left[:, 1])
    # the lane change straightens the ego: its heading is back to 0 after the manoeuvre
    assert actions[..., 2, :, 1].sum(-1).abs().max() * 0.05 < 1e-5


def test_plan_actions_refusals():
    with pytest.raises(ValueError, match="unknown plans"):
        plan_actions(torch.tensor(10.0), horizon=4, dt=0.05, plans=("fly",))
    with pytest.raises(ValueError, match="> 0"):
        plan_actions(torch.tensor(10.0), horizon=4, dt=0.05, brake_deceleration=0.0)


def test_risk_under_plans_answers_a_hand_built_scene():
    # An untrained kinematic model decodes the plans' own kinematics (zero residual): a stopped car 40 m
    # ahead of an ego at 20 m/s is reached after 2 s at constant speed; braking at 6 m/s² the ego has
    # driven 0.05 · Σ_{j=0..59} (20 - 0.3 j) = 33.45 m after the 3 s horizon (Euler steps of 0.05 s), 6.55 m
    # short of it; a
    # lane change to the left is about 4 · (2/3 - sin(4π/3) / 2π) = 3.22 m sideways when the ego passes it
    # (3.17 m with the Euler steps, which move at the heading a step starts with: the ego's own path).
    torch.manual_seed(0)
    model = make_riskworld(CFG)
    window = stopped_car_ahead()
    actions = plan_actions(torch.tensor([20.0]), horizon=60, dt=0.05)
    answer = risk_under_plans(model, window, actions)
    assert answer.batch_size == (1, len(PLANS)) and model.training  # its mode is given back
    min_dist = answer[PLAN_MIN_DIST][0, :, 0]  # [P] the car, per plan
    keep, brake, left, right = min_dist.tolist()
    assert keep == pytest.approx(0.0, abs=1e-4)
    assert brake == pytest.approx(40.0 - 0.05 * (60 * 20 - 0.3 * 59 * 60 / 2), abs=1e-3)
    path = ego_displacement(torch.tensor(20.0), actions[0, 2], 0.05)  # [H, 2] the lane change's ego path
    assert left == pytest.approx((torch.tensor([40.0, 0.0]) - path).norm(dim=-1).min().item(), abs=1e-4)
    assert left == pytest.approx(3.22, abs=0.08) and right == pytest.approx(left, abs=1e-4)
    xy = answer[PLAN_XY][0, :, 0]  # [P, H, 2]
    assert xy[2, -1, 1] < -3.9 and xy[3, -1, 1] > 3.9  # the car ends up right of a left change, and so on
    # padding holds zeros
    assert (answer[PLAN_RISK][..., 1] == 0).all() and (answer[PLAN_XY][:, :, 1] == 0).all()


def test_risk_under_plans_needs_an_action_conditioned_model_and_plan_shaped_actions():
    window = stopped_car_ahead()
    with pytest.raises(ValueError, match="action-conditioned"):
        risk_under_plans(make_riskworld(CFG.replace(action_dim=0)), window, torch.zeros(1, 2, 60, 2))
    with pytest.raises(ValueError, match=r"\[\*B, P, H, A\]"):
        risk_under_plans(make_riskworld(CFG), window, torch.zeros(2, 60, 2))


def test_plan_shield_follows_until_the_model_foresees_an_urgent_object():
    from torchrl_riskworld.rl import BRAKE, FOLLOW
    from torchrl_riskworld.rl.plans import PlanShield

    torch.manual_seed(0)
    model = make_riskworld(CFG)
    # an untrained model's risk and time-to-risk mean nothing: fix them with the pool and step heads' biases
    heads = model.heads.module
    with torch.no_grad():
        heads.pool.net.net[-1].bias.fill_(30.0)  # σ(r) = 1 for every object under every plan
        heads.step.net.net[-1].bias[3] = 30.0  # the risk curve crosses at once: TTR = 0.05 s
    window = stopped_car_ahead()  # keeping speed (follow, the IDM's current acceleration 0) reaches it
    ego = window.get(keys.EGO_STATE).clone()
    ego[0, 1:] = 0.0  # no acceleration, no yaw rate: follow and keep_lane are both constant speed
    window.set(keys.EGO_STATE, ego)
    assert PlanShield(model, threshold=0.5)(window).tolist() == [BRAKE]  # braking keeps 6.55 m, the others 0
    with torch.no_grad():
        heads.pool.net.net[-1].bias.fill_(-30.0)  # nothing risky: follow
    assert PlanShield(model, threshold=0.5)(window).tolist() == [FOLLOW]
    # σ(r) is below η but the curve still crosses at once: triggered by the curve, the shield brakes
    assert PlanShield(model, threshold=0.5, trigger="curve")(window).tolist() == [BRAKE]
    with torch.no_grad():
        heads.step.net.net[-1].bias[3] = -30.0  # the curve never crosses: follow under either trigger
    assert PlanShield(model, threshold=0.5, trigger="curve")(window).tolist() == [FOLLOW]
    with pytest.raises(ValueError, match="trigger"):
        PlanShield(model, threshold=0.5, trigger="sound")
    with pytest.raises(ValueError, match="action-conditioned"):
        PlanShield(make_riskworld(CFG.replace(action_dim=0)), threshold=0.5)
