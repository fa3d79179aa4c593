"""The imagination env: TorchRL specs, agreement with the model's own rollout, reward, termination, MPC
scoring."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.rl.model_based import (
    IMAGINED_BELIEF,
    IMAGINED_CONTACT,
    IMAGINED_CURVE,
    IMAGINED_DIST,
    IMAGINED_EGO_HEADING,
    IMAGINED_EGO_SPEED,
    IMAGINED_PROGRESS,
    IMAGINED_RISK,
    IMAGINED_STEP,
    IMAGINED_XY,
    ImaginationReward,
    ObjectImaginationEnv,
    imagined_contact,
    imagined_progress,
    imagined_return,
    score_action_sequences,
)

CFG = RiskWorldConfig.tiny(action_dim=2, use_world_features=False, position_decoding="absolute")
H, N = CFG.horizon, CFG.max_objects


def make_model(cfg=CFG, seed=0):
    torch.manual_seed(seed)
    return make_riskworld(cfg).eval()


def make_scene(batch=(1,), seed=0, cfg=CFG):
    return make_dummy_batch(cfg, list(batch), generator=torch.Generator().manual_seed(seed)).exclude(
        keys.TARGET, keys.FEATURES
    )


def far_scene(speed=20.0):
    """One scene (batch []) whose candidates are 1 km away (no contact), the ego at ``speed`` [m/s]."""
    scene = make_scene()
    state = scene.get(keys.OBJECT_STATE).clone()
    state[..., 0] = 1000.0
    scene.set(keys.OBJECT_STATE, state)
    ego = scene.get(keys.EGO_STATE).clone()
    ego[..., 0] = speed
    return scene.set(keys.EGO_STATE, ego)[0]


def silence_step_head(model, *, xy=(1000.0, 0.0), curve_logit=-30.0):
    """Make the step head decode a fixed position [m] and curve logit for every belief."""
    head = model.heads.module.step
    last = [m for m in head.net.modules() if isinstance(m, torch.nn.Linear)][-1]
    scale = head.position_scale
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([xy[0] / scale, xy[1] / scale, 0.0, curve_logit]))


# --- TorchRL's contract ----------------------------------------------------------------------


@pytest.mark.parametrize("batch_size", [[], [3]])
@pytest.mark.parametrize("rollout", ["rssm", "gru"])
def test_check_env_specs(batch_size, rollout):
    model = make_model(CFG.replace(rollout=rollout))
    env = ObjectImaginationEnv(model, scene=make_scene(), batch_size=batch_size)
    check_env_specs(env, break_when_any_done="both")
    td = env.rollout(H + 2, break_when_any_done=False)
    assert td.batch_size == (*batch_size, H + 2)
    assert td["next", IMAGINED_XY].shape == (*batch_size, H + 2, N, 2)
    assert td["next", "reward"].shape == (*batch_size, H + 2, 1)


def test_reset_with_a_window_and_partial_resets():
    env = ObjectImaginationEnv(make_model(), num_objects=N)
    with pytest.raises(ValueError, match="no scene"):
        env.reset()
    window = make_scene([2])
    td = env.reset(window.clone())
    assert td.batch_size == (2,) and (td[IMAGINED_STEP] == 0).all() and not td["done"].any()
    # the window became the scene: a reset without one starts there again
    torch.testing.assert_close(env.reset(TensorDict({}, [2]))[IMAGINED_BELIEF], td[IMAGINED_BELIEF])
    with pytest.raises(ValueError, match="broadcast"):
        env.reset(TensorDict({}, [3]))


def test_refuses_models_that_cannot_imagine_under_actions():
    with pytest.raises(ValueError, match="action-conditioned"):
        ObjectImaginationEnv(make_model(CFG.replace(action_dim=0)), scene=make_scene())
    with pytest.raises(ValueError, match="recurrent rollout"):
        ObjectImaginationEnv(make_model(CFG.replace(action_dim=0, rollout="none")), scene=make_scene())
    with pytest.raises(ValueError, match="2 values"):
        ObjectImaginationEnv(make_model(), scene=make_scene(), action_low=(-1.0,), action_high=(1.0,))
    bad = make_scene()
    bad.set(keys.OBJECT_MASK, bad.get(keys.OBJECT_MASK).float())
    with pytest.raises(TypeError, match="bool"):
        ObjectImaginationEnv(make_model(), scene=bad)


# --- imagination = the model's own rollout under the same actions ----------------------------


@pytest.mark.parametrize("decoding", ["absolute", "kinematic"])
def test_imagined_steps_are_the_models_rollout_under_the_same_actions(decoding):
    model = make_model(CFG.replace(position_decoding=decoding))
    if decoding == "kinematic":  # a residual that is not zero, so that the comparison reads it
        with torch.no_grad():
            model.heads.module.step.net.net[-1].weight.normal_(0.0, 0.1)
    scene = make_scene([2], seed=3)
    actions = torch.stack(
        (torch.linspace(-4.0, 2.0, H), 0.1 * torch.sin(torch.arange(H).float())), -1
    )  # [H, 2]
    actions = torch.stack((actions, actions.flip(0)))  # [2, H, 2]
    with torch.no_grad():
        reference = model(scene.clone().set(keys.EGO_FUTURE_ACTION, actions))
        env = ObjectImaginationEnv(model, scene=scene, collision_penalty=0.0)
        td = env.reset()
        mask = scene.get(keys.OBJECT_MASK)
        for k in range(1, H + 1):
            td = env.step(td.set("action", actions[:, k - 1]))["next"]
            assert (td[IMAGINED_STEP] == k).all()
            close = dict(atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(td[IMAGINED_BELIEF], reference[keys.BELIEF][:, :, k - 1], **close)
            torch.testing.assert_close(td[IMAGINED_XY], reference[keys.PRED_XY][:, :, k - 1], **close)
            torch.testing.assert_close(td[IMAGINED_DIST], reference[keys.PRED_DIST][:, :, k - 1], **close)
            curve = torch.sigmoid(reference[keys.CURVE_LOGIT][:, :, k - 1]) * mask
            torch.testing.assert_close(td[IMAGINED_CURVE], curve, **close)
    # after H steps the pooled risk is the model's own risk score r_t
    torch.testing.assert_close(
        td[IMAGINED_RISK], torch.sigmoid(reference[keys.RISK_LOGIT]) * mask, atol=1e-5, rtol=1e-5
    )


def test_padding_and_other_scenes_change_nothing():
    model = make_model()
    scene = make_scene([1], seed=5)
    mask = scene.get(keys.OBJECT_MASK)[0]
    assert not mask.all()
    noisy = scene.clone()
    state, history = noisy.get(keys.OBJECT_STATE).clone(), noisy.get(keys.OBJECT_HISTORY).clone()
    state[0, ~mask] = 7.0
    history[0, ~mask] = -3.0
    noisy.set(keys.OBJECT_STATE, state).set(keys.OBJECT_HISTORY, history)
    action = torch.tensor([[-2.0, 0.05]])
    with torch.no_grad():
        outs = [
            ObjectImaginationEnv(model, scene=s).rollout(3, lambda td: td.set("action", action))
            for s in (scene, noisy)
        ]
    for key in (IMAGINED_BELIEF, IMAGINED_XY, IMAGINED_CURVE, IMAGINED_RISK):
        torch.testing.assert_close(outs[0]["next", key], outs[1]["next", key])
        assert (outs[0]["next", key][:, :, ~mask] == 0).all(), key
    # rows of one batch are imagined independently: a scene expanded to 4 rows gives 4 equal rows
    with torch.no_grad():
        wide = ObjectImaginationEnv(model, scene=scene, batch_size=[4]).rollout(
            3, lambda td: td.set("action", action.expand(4, 2))
        )
    torch.testing.assert_close(wide["next", IMAGINED_XY], outs[0]["next", IMAGINED_XY].expand(4, -1, -1, -1))


def test_sampled_imagination_differs_between_rows():
    model = make_model()
    model.rollout.module.sample = True
    env = ObjectImaginationEnv(model, scene=make_scene(), batch_size=[2])
    with torch.no_grad():
        td = env.rollout(2)
    mask = td[keys.OBJECT_MASK][0, 0]
    assert not torch.allclose(
        td["next", IMAGINED_BELIEF][0][:, mask], td["next", IMAGINED_BELIEF][1][:, mask]
    )


def test_imagination_follows_the_exploration_type():
    model = make_model()  # eval mode
    env = ObjectImaginationEnv(model, scene=make_scene(), batch_size=[2])
    mask = make_scene()[keys.OBJECT_MASK][0]

    def coast(td):  # the same action in both rows: only sampling can tell them apart
        return td.set("action", torch.zeros(2, 2))

    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = env.rollout(2, coast)
    assert not torch.allclose(
        td["next", IMAGINED_BELIEF][0][:, mask], td["next", IMAGINED_BELIEF][1][:, mask]
    )
    model.train()  # training mode alone would sample
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        first, second = env.rollout(2, coast), env.rollout(2, coast)
    assert torch.equal(first["next", IMAGINED_BELIEF], second["next", IMAGINED_BELIEF])
    assert torch.equal(first["next", IMAGINED_BELIEF][0], first["next", IMAGINED_BELIEF][1])


def test_one_window_is_encoded_once_for_any_batch():
    model = make_model()
    env = ObjectImaginationEnv(model, scene=make_scene(), batch_size=[5])
    rows = []
    model.encoder.module.register_forward_hook(
        lambda module, args, out: rows.append(out.shape[0] if out.dim() > 2 else 1)
    )
    with torch.no_grad():
        td = env.reset()
    assert rows == [1] and td.batch_size == (5,)
    torch.testing.assert_close(td[IMAGINED_BELIEF], td[IMAGINED_BELIEF][:1].expand_as(td[IMAGINED_BELIEF]))


# --- ego kinematics, contact, reward, termination: closed form --------------------------------


def test_imagined_progress_closed_form():
    # 20 m/s for 2 s at 0 m/s² moves 40 m; braking at -5 m/s² from 10 m/s stops after 10 m, in 2 s
    speed, travelled = torch.tensor([20.0, 10.0]), torch.zeros(2)
    for _ in range(40):
        step, speed = imagined_progress(speed, torch.tensor([0.0, -5.0]), 0.05)
        travelled += step
    torch.testing.assert_close(travelled, torch.tensor([40.0, 10.0]))
    torch.testing.assert_close(speed, torch.tensor([20.0, 0.0]))
    # a stop inside a step: 0.1 m/s at -5 m/s² stops after 0.02 s, 1 mm further
    torch.testing.assert_close(
        imagined_progress(torch.tensor(0.1), torch.tensor(-5.0), 0.05)[0], torch.tensor(0.001)
    )


def test_imagined_contact():
    footprint = torch.tensor([4.0, 2.0, 0.0]).expand(1, 4, 3)
    xy = torch.tensor([[[4.4, 0.0], [4.6, 0.0], [0.0, 1.9], [0.0, 2.1]]])  # half sizes sum to 4.5 m and 2 m
    contact = imagined_contact(
        xy, footprint, torch.ones(1, 4, dtype=torch.bool), torch.zeros(1, 1), ego_length=5.0, ego_width=2.0
    )
    assert contact.tolist() == [[True, False, True, False]]
    # the ego turned by 90° (half sizes 1 m along x, 2.5 m along y): 4.6 m ahead is clear, 3 m aside touches
    turned = imagined_contact(
        torch.tensor([[[4.6, 0.0], [0.0, 3.0]]]),
        footprint[:, :2],
        torch.ones(1, 2, dtype=torch.bool),
        torch.full((1, 1), torch.pi / 2),
        ego_length=5.0,
        ego_width=2.0,
    )
    assert turned.tolist() == [[False, True]]
    padded = imagined_contact(
        xy, footprint, torch.zeros(1, 4, dtype=torch.bool), torch.zeros(1, 1), ego_length=5.0, ego_width=2.0
    )
    assert not padded.any()


def test_reward_is_progress_without_risk_or_contact():
    model = make_model()
    silence_step_head(model, curve_logit=-30.0)  # candidates 1 km ahead, no risk
    env = ObjectImaginationEnv(model, scene=far_scene(20.0), risk_weight=1.0, progress_weight=2.0)
    with torch.no_grad():
        td = env.rollout(100, lambda td: td.set("action", torch.tensor([-5.0, 0.2])))
    assert td.batch_size == (H,)  # truncated after H steps, not before
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
    assert not td["next", "done"][:-1].any()
    speeds = 20.0 - 5.0 * 0.05 * torch.arange(1, H + 1)
    torch.testing.assert_close(td["next", IMAGINED_EGO_SPEED].squeeze(-1), speeds)
    progress = (speeds + 0.25 / 2) * 0.05  # mean speed of each step × Δt
    torch.testing.assert_close(td["next", IMAGINED_PROGRESS].squeeze(-1), progress)
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), 2.0 * progress, atol=1e-6, rtol=0)
    torch.testing.assert_close(
        td["next", IMAGINED_EGO_HEADING].squeeze(-1), 0.2 * 0.05 * torch.arange(1, H + 1)
    )


def test_contact_terminates_with_the_penalty():
    model = make_model()
    silence_step_head(model, xy=(0.0, 0.0), curve_logit=0.0)  # every candidate decoded onto the ego, σ = 0.5
    env = ObjectImaginationEnv(model, scene=far_scene(10.0), risk_weight=3.0, collision_penalty=50.0)
    with torch.no_grad():
        td = env.rollout(5, lambda td: td.set("action", torch.zeros(2)))
    assert td.batch_size == (1,)  # the first imagined step touches: done
    assert td["next", "terminated"].item() and td["next", "done"].item()
    mask = td[keys.OBJECT_MASK][0]
    assert torch.equal(td["next", IMAGINED_CONTACT][0], mask)
    torch.testing.assert_close(td["next", "reward"], torch.tensor([[10.0 * 0.05 - 3.0 * 0.5 - 50.0]]))
    # the observation at reset is the observed scene: far away, no contact
    assert not td[IMAGINED_CONTACT].any() and (td[IMAGINED_DIST][0][mask] > 900).all()


def test_reward_module_counts_only_valid_candidates():
    reward = ImaginationReward(progress_weight=1.0, risk_weight=2.0, collision_penalty=10.0, max_steps=4)
    mask = torch.tensor([[True, False], [True, True]])
    contact = torch.tensor([[False, True], [True, False]])  # a padded contact does not count
    r, terminated, truncated, done = reward(
        torch.ones(2, 1), torch.tensor([[0.25, 1.0], [0.5, 0.0]]), contact, mask, torch.tensor([[4], [1]])
    )
    torch.testing.assert_close(r, torch.tensor([[0.5], [-10.0]]))
    assert terminated.tolist() == [[False], [True]] and truncated.tolist() == [[True], [False]]
    assert done.tolist() == [[True], [True]]
    with pytest.raises(ValueError, match="risk_weight"):
        ImaginationReward(progress_weight=1.0, risk_weight=-1.0, collision_penalty=0.0, max_steps=1)


# --- MPC scoring ------------------------------------------------------------------------------


def test_imagined_return_stops_at_the_first_done():
    reward = torch.tensor([[1.0, 2.0, 4.0, 8.0], [1.0, 1.0, 1.0, 1.0]]).unsqueeze(-1)
    done = torch.tensor([[False, True, False, True], [False, False, False, False]]).unsqueeze(-1)
    td = TensorDict({("next", "reward"): reward, ("next", "done"): done}, [2, 4])
    assert imagined_return(td).tolist() == [3.0, 4.0]


def test_score_action_sequences_ranks_by_progress_when_nothing_is_risky():
    model = make_model()
    silence_step_head(model)
    env = ObjectImaginationEnv(model, scene=far_scene(20.0), risk_weight=1.0)
    accelerations = torch.tensor([-5.0, 0.0, 2.0])
    actions = torch.stack((accelerations, torch.zeros(3)), -1)  # [S, A]: constant actions
    with torch.no_grad():
        returns = score_action_sequences(env, far_scene(20.0), actions)
    seconds = H * 0.05
    expected = 20.0 * seconds + 0.5 * accelerations * seconds**2  # [m] driven over the horizon
    torch.testing.assert_close(returns, expected, atol=1e-4, rtol=0)
    # sequences: brake for one step, then accelerate (the last action repeats)
    sequence = torch.tensor([[[-5.0, 0.0], [2.0, 0.0]]])  # [1, L=2, A]
    with torch.no_grad():
        mixed = score_action_sequences(env, far_scene(20.0), sequence)
    speeds = [20.0 - 0.25] + [20.0 - 0.25 + 0.1 * k for k in range(1, H)]
    assert (
        abs(float(mixed) - sum((v + w) / 2 * 0.05 for v, w in zip([20.0, *speeds[:-1]], speeds, strict=True)))
        < 1e-4
    )
    with pytest.raises(ValueError, match="one window"):
        score_action_sequences(env, make_scene([2]), actions)


def test_a_risky_future_lowers_the_score():
    model = make_model()
    silence_step_head(model, curve_logit=30.0)  # σ = 1 at every step
    env = ObjectImaginationEnv(model, scene=far_scene(20.0), risk_weight=2.0)
    with torch.no_grad():
        returns = score_action_sequences(env, far_scene(20.0), torch.zeros(1, 2))
    torch.testing.assert_close(returns, torch.tensor([20.0 * H * 0.05 - 2.0 * H]), atol=1e-4, rtol=0)
