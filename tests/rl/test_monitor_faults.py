"""The monitor's fail-safe rule: an observation it cannot trust is reported *unknown* (flagged, the worst case
in every output, counted), never as "no risk"; and its offline scoring of logged steps."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv, check_env_specs

from tests.rl.scripted_frames import ScriptedFrames, closed_form_model
from torchrl_riskworld import keys
from torchrl_riskworld.rl import RiskMonitor, RiskShield
from torchrl_riskworld.rl.env import BRAKE, FOLLOW
from torchrl_riskworld.rl.screening import screen_frame
from torchrl_riskworld.rl.transforms import MonitorFaultError, RiskMonitorFaultWarning

X, SPEED, LENGTH = (keys.WORLD_OBJECT_FIELDS.index(name) for name in ("x", "vx", "length"))
CATEGORY = keys.WORLD_OBJECT_FIELDS.index("category")
EGO_X, EGO_SPEED = (keys.WORLD_EGO_FIELDS.index(name) for name in ("x", "speed"))


def trajectory(gaps, steps: int, num_slots: int = 4) -> TensorDict:
    """``steps`` frames of ScriptedFrames, batch size [B, T]."""
    env = ScriptedFrames(gaps, num_slots=num_slots)
    frames = []
    for t in range(steps):
        env.t.fill_(t)
        frames.append(env.frame())
    return torch.stack(frames, dim=1)


def monitor(**kwargs) -> RiskMonitor:
    return RiskMonitor(closed_form_model(), history_len=3, **kwargs)


def score_quietly(mon, steps):
    with pytest.warns(RiskMonitorFaultWarning):
        return mon.score(steps)


def assert_unknown_is_worst_case(out, where):
    assert out.get(keys.MONITOR_UNKNOWN)[where].all()
    assert out.get(keys.MONITOR_FLAG)[where].all()
    assert (out.get(keys.MONITOR_RISK)[where] == 1.0).all()
    assert (out.get(keys.MONITOR_TTR)[where] == 0.0).all() and (
        out.get(keys.MONITOR_MIN_DIST)[where] == 0.0
    ).all()


def test_a_clean_trajectory_is_valid_and_has_no_unknown():
    out = monitor().score(trajectory([[8.0, 16.0], [9.0]], 4))
    assert out.batch_size == (2, 4)
    assert out.get(keys.MONITOR_VALID).all() and not out.get(keys.MONITOR_UNKNOWN).any()
    assert (out.get(keys.MONITOR_FAULTS) == 0).all()


def test_a_nan_ego_makes_every_object_of_its_env_unknown_and_restarts_its_history():
    steps = trajectory([[8.0, 16.0], [9.0]], 5)
    steps[0, 2].get(keys.WORLD_EGO)[EGO_X] = math.nan
    out = score_quietly(monitor(), steps)
    observed = steps.get(keys.OBJECT_ID)[0, 2] >= 0
    assert_unknown_is_worst_case(out[0, 2], observed)
    assert out.get(keys.MONITOR_FAULTS)[0, 2] == 1 + observed.sum()  # the ego row and each object
    assert out.get(keys.MONITOR_VALID)[:, 2].tolist() == [False, True]
    # the untrusted frame is never history: the env's history restarts at the next trusted frame
    # ("min_dist" of the closed-form model counts the history frames it was fed)
    assert out.get(keys.MONITOR_MIN_DIST)[0, :, -1].tolist() == [1.0, 2.0, 0.0, 1.0, 2.0]
    assert out.get(keys.MONITOR_MIN_DIST)[1, :, -1].tolist() == [1.0, 2.0, 3.0, 3.0, 3.0]  # the other env


def test_a_nan_object_is_unknown_the_others_are_scored_as_without_it():
    steps = trajectory([[8.0, 16.0]], 3)
    steps[0, 1].get(keys.WORLD_OBJECTS)[2, X] = math.nan  # slot 2 = the farther car (id 2)
    with pytest.warns(RiskMonitorFaultWarning, match=r"env 0 slot 2 \(id 2\): non-finite or out-of-range x"):
        out = monitor().score(steps)
    assert_unknown_is_worst_case(out[0, 1], torch.tensor([False, False, True, False]))
    assert out.get(keys.MONITOR_FAULTS)[0].tolist() == [0, 1, 0]
    clean = monitor().score(trajectory([[8.0, 16.0]], 3))
    torch.testing.assert_close(out.get(keys.MONITOR_RISK)[0, :, 3], clean.get(keys.MONITOR_RISK)[0, :, 3])
    # the bad frame is a gap in that object's history, not a poisoned entry
    assert out.get(keys.MONITOR_MIN_DIST)[0, 2, 2] == 2.0 and clean.get(keys.MONITOR_MIN_DIST)[0, 2, 2] == 3.0


@pytest.mark.parametrize(
    "field, value",
    [(X, math.inf), (SPEED, 1e6), (LENGTH, 0.0), (CATEGORY, 2.5), (CATEGORY, 99.0), (CATEGORY, -1.0)],
)
def test_out_of_range_object_rows_are_unknown(field, value):
    steps = trajectory([[8.0]], 1)
    steps[0, 0].get(keys.WORLD_OBJECTS)[3, field] = value
    out = score_quietly(monitor(), steps)
    assert_unknown_is_worst_case(out[0, 0], torch.tensor([False, False, False, True]))


def test_an_out_of_range_ego_is_unknown():
    steps = trajectory([[8.0]], 1)
    steps[0, 0].get(keys.WORLD_EGO)[EGO_SPEED] = -1e4
    with pytest.warns(RiskMonitorFaultWarning, match="ego row non-finite or out-of-range speed"):
        out = monitor().score(steps)
    assert_unknown_is_worst_case(out[0, 0], torch.tensor([False, False, False, True]))


def test_float_ids_are_unknown_never_zeroed():
    steps = trajectory([[8.0, 16.0]], 2)
    steps.set(keys.OBJECT_ID, steps.get(keys.OBJECT_ID).float())
    with pytest.warns(RiskMonitorFaultWarning, match="ids are torch.float32, not integers"):
        out = monitor().score(steps)
    observed = torch.tensor([False, False, True, True])
    for t in range(2):
        assert_unknown_is_worst_case(out[0, t], observed)
    assert out.get(keys.MONITOR_TOP_ACTOR).eq(-1).all()  # no scored candidate: no top actor


def test_negative_and_duplicate_ids_are_unknown():
    steps = trajectory([[8.0, 16.0, 24.0]], 1)
    ids = steps.get(keys.OBJECT_ID)
    ids[0, 0, 1], ids[0, 0, 2], ids[0, 0, 3] = -5, 7, 7  # slots: id -5, then the same id twice
    out = score_quietly(monitor(), steps)
    assert_unknown_is_worst_case(out[0, 0], torch.tensor([False, True, True, True]))
    screen = screen_frame(steps.get(keys.WORLD_EGO)[:, 0], steps.get(keys.WORLD_OBJECTS)[:, 0], ids[:, 0])
    assert screen.ids.tolist() == [[-1, -1, -1, -1]] and screen.faults.tolist() == [3]


def test_zero_candidate_slots_give_an_empty_valid_answer():
    steps = trajectory([[], []], 3, num_slots=0)
    out = monitor().score(steps)
    assert out.get(keys.MONITOR_RISK).shape == (2, 3, 0)
    assert out.get(keys.MONITOR_TOP_ACTOR).eq(-1).all() and out.get(keys.MONITOR_VALID).all()
    assert out.get(keys.MONITOR_FAULTS).eq(0).all()
    env = TransformedEnv(ScriptedFrames([[], []], num_slots=0), monitor())
    check_env_specs(env)
    assert env.rollout(3).get(("next", *keys.MONITOR_RISK)).shape == (2, 3, 0)


def test_on_fault_raise_names_what_is_wrong():
    steps = trajectory([[8.0]], 2)
    steps[0, 1].get(keys.WORLD_EGO)[EGO_X] = math.nan
    with pytest.raises(MonitorFaultError, match=r"env 0: ego row non-finite or out-of-range x"):
        monitor(on_fault="raise").score(steps)
    with pytest.raises(ValueError, match="on_fault"):
        monitor(on_fault="ignore")


def test_a_live_env_step_with_a_bad_frame_still_returns_flagged():
    class Corrupt(ScriptedFrames):
        def frame(self):
            td = super().frame()
            if int(self.t[0]) == 2:
                td.get(keys.WORLD_OBJECTS)[0, 3, X] = math.nan
            return td

    env = TransformedEnv(Corrupt([[8.0], [9.0]]), monitor())
    with pytest.warns(RiskMonitorFaultWarning):
        rollout = env.rollout(3)
    step = rollout["next"][:, 1]  # frame t = 2
    assert step.get(keys.MONITOR_UNKNOWN).tolist() == [[False, False, False, True], [False] * 4]
    assert step.get(keys.MONITOR_FLAG)[0, 3] and step.get(keys.MONITOR_VALID).tolist() == [False, True]
    for key in (keys.MONITOR_RISK, keys.MONITOR_TTR, keys.MONITOR_MIN_DIST):
        assert not rollout.get(("next", *key)).isnan().any()


def test_the_shield_brakes_for_an_unknown_object_whose_position_is_unknown():
    state = torch.full((1, 1, len(keys.OBJECT_STATE_FIELDS)), math.nan)
    td = TensorDict(
        {
            "action": torch.tensor([FOLLOW]),
            keys.MONITOR_FLAG: torch.ones(1, 1, dtype=torch.bool),
            keys.MONITOR_TTR: torch.zeros(1, 1),
            keys.OBJECT_STATE: state,
        },
        [1],
    )
    assert RiskShield(ttr_threshold=1.5)(td)["action"].tolist() == [BRAKE]


def test_score_equals_stepping_the_env_and_restarts_at_episode_starts():
    env = TransformedEnv(ScriptedFrames([[8.0, 16.0], [9.0]]), monitor())
    live = [env.reset()]
    for _ in range(4):
        live.append(env.rand_step(live[-1]).get("next"))
    live.append(env.reset(live[-1].clone().set("_reset", torch.tensor([[True], [False]]))))
    for _ in range(2):
        live.append(env.rand_step(live[-1]).get("next"))
    wanted = [*env.transform.in_keys, *env.transform.out_keys]
    logged = torch.stack([td.select(*wanted) for td in live], dim=1)  # [B, T], a collector's root entries
    is_init = torch.zeros(2, len(live), 1, dtype=torch.bool)
    is_init[:, 0], is_init[0, 5] = True, True
    offline = monitor().score(logged.exclude(keys.MONITOR).set("is_init", is_init))
    for key in env.transform.out_keys:
        torch.testing.assert_close(offline.get(key), logged.get(key), msg=str(key))
    # without episode starts the history would carry over the reset: different numbers
    carried = monitor().score(logged.exclude(keys.MONITOR))
    assert not torch.equal(carried.get(keys.MONITOR_MIN_DIST), logged.get(keys.MONITOR_MIN_DIST))
    # the live monitor's own state is untouched by scoring
    assert env.transform.num_frames == [3, 3]


def test_score_reads_done_when_there_is_no_is_init_and_takes_any_time_dim():
    steps = trajectory([[8.0]], 4)
    done = torch.zeros(1, 4, 1, dtype=torch.bool)
    done[0, 1] = True  # a new episode starts at t = 2
    steps.set(("next", "done"), done)
    out = monitor().score(steps)
    assert out.get(keys.MONITOR_MIN_DIST)[0, :, -1].tolist() == [1.0, 2.0, 1.0, 2.0]
    moved = monitor().score(steps.transpose(0, 1), time_dim=0)
    assert moved.batch_size == (4, 1)
    torch.testing.assert_close(moved.get(keys.MONITOR_RISK), out.get(keys.MONITOR_RISK).transpose(0, 1))
    with pytest.raises(ValueError, match="time dimension"):
        monitor().score(steps[0, 0])
