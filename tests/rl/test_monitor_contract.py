"""RiskMonitor against the checks TorchRL's own test suite asks of every transform.

TorchRL tests each transform in a single env, in the sub-envs of a SerialEnv / ParallelEnv
(transform-then-batch), over a SerialEnv / ParallelEnv (batch-then-transform), inside a Compose,
in an env rollout, and — where the transform can define them — without an env, inside a model,
on a replay buffer and as an inverse. The monitor keeps a per-env history across steps, so the
last three are refused (tested here: they raise with the reason); its inverse is the identity
(docs/rl.md, "RiskMonitor and TorchRL's transform contract").

The env is ``ScriptedFrames`` (two actors 8 m and 16 m ahead) and the model closed-form, so every
configuration must give the same numbers: risk σ(12 - distance), ttr distance / 10 s, min_dist =
frames of history. Batched envs have 2 workers and run a few steps.
"""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv, check_env_specs
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tests.rl.scripted_frames import ScriptedFrames, closed_form_model
from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.rl import RiskMonitor

HISTORY = 3
GAPS = [[8.0, 16.0]]  # one env (batch [1]): its actors at 8 m and 16 m, slots [padding, padding, 16 m, 8 m]
STEPS = 4


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


# The last slot holds the 8 m actor, the one before the 16 m one; slots 0 and 1 are padding.
EXPECTED_RISK = torch.tensor([0.0, 0.0, sigmoid(12 - 16), sigmoid(12 - 8)])
EXPECTED_TTR = torch.tensor([math.inf, math.inf, 1.6, 0.8])


def monitor() -> RiskMonitor:
    return RiskMonitor(closed_form_model(), history_len=HISTORY)


def base_env() -> ScriptedFrames:
    return ScriptedFrames(GAPS)


def monitored_env() -> TransformedEnv:
    return TransformedEnv(base_env(), monitor())


def check_outputs(rollout) -> None:
    # rollout [*B, T] (time last) of ScriptedFrames envs, each of batch [1]
    risk = rollout["next", keys.MONITOR_RISK]  # [*B, T, N]
    torch.testing.assert_close(risk, EXPECTED_RISK.expand_as(risk))
    ttr = rollout["next", keys.MONITOR_TTR]
    torch.testing.assert_close(ttr, EXPECTED_TTR.expand_as(ttr))
    frames = rollout["next", keys.MONITOR_MIN_DIST][..., -1]  # [*B, T]: history frames of the 8 m actor
    expected = torch.tensor([min(t + 2, HISTORY) for t in range(frames.shape[-1])], dtype=frames.dtype)
    torch.testing.assert_close(frames, expected.expand_as(frames))  # the reset's frame, then one per step


def rollout_of(env, steps: int = STEPS):
    td = env.rollout(steps, break_when_any_done=False)
    check_outputs(td)
    return td


def test_single_env():
    env = monitored_env()
    check_env_specs(env, seed=0)
    rollout_of(env)


def test_serial_env_of_monitored_envs():
    env = SerialEnv(2, monitored_env)
    check_env_specs(env, seed=0)
    rollout_of(env)


def test_parallel_env_of_monitored_envs():
    env = ParallelEnv(2, monitored_env, mp_start_method="fork")  # fork: 2 s here, spawn 20 s
    try:
        check_env_specs(env, seed=0)
        rollout_of(env)
    finally:
        env.close()


def test_monitor_over_a_serial_env():
    env = TransformedEnv(SerialEnv(2, base_env), monitor())
    check_env_specs(env, seed=0)
    rollout_of(env)


def test_monitor_over_a_parallel_env():
    env = TransformedEnv(ParallelEnv(2, base_env, mp_start_method="fork"), monitor())
    try:
        check_env_specs(env, seed=0)
        rollout_of(env)
    finally:
        env.close()


def test_inside_a_compose():
    env = TransformedEnv(base_env(), Compose(monitor()))
    check_env_specs(env, seed=0)
    composed = rollout_of(env)
    plain = rollout_of(monitored_env())
    for key in (keys.MONITOR_RISK, keys.MONITOR_TTR, keys.MONITOR_MIN_DIST, keys.MONITOR_FLAG):
        assert torch.equal(composed["next", key], plain["next", key]), key


def test_env_rollout_with_a_riskworld_model_and_its_exploration_type():
    # A real (untrained) model: a few steps, specs, and the default DETERMINISTIC pin against a
    # surrounding RANDOM (what a Collector sets).
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    torch.manual_seed(0)
    model = make_riskworld(cfg)
    env = TransformedEnv(base_env(), RiskMonitor(model, history_len=cfg.history_len))
    check_env_specs(env, seed=0)
    with set_exploration_type(ExplorationType.RANDOM):
        first, second = env.rollout(2), env.rollout(2)
    assert torch.equal(first["next", keys.MONITOR_RISK], second["next", keys.MONITOR_RISK])
    sampled = TransformedEnv(
        base_env(), RiskMonitor(model, history_len=cfg.history_len, exploration_type=None)
    )
    with set_exploration_type(ExplorationType.RANDOM):
        first, second = sampled.rollout(2), sampled.rollout(2)
    assert not torch.equal(first["next", keys.MONITOR_RISK], second["next", keys.MONITOR_RISK])


def test_the_inverse_is_the_identity():
    # The monitor transforms observations only: the action reaches the base env untouched.
    t = monitor()
    td = TensorDict({"action": torch.randn(1, 1)}, batch_size=[1])
    assert torch.equal(t.inv(td.clone())["action"], td["action"])
    env = monitored_env()
    rollout = env.rollout(2, lambda td: td.set("action", torch.full((1, 1), 0.5)))
    assert (rollout["action"] == 0.5).all()


def one_frame() -> TensorDict:
    return base_env().reset()


# Refused: without an env there is no episode to hold a history for (docs/rl.md says why).


def test_without_an_env_it_refuses():
    with pytest.raises(RuntimeError, match="per-env history"):
        monitor()(one_frame())


def test_inside_a_model_it_refuses():
    model = TensorDictSequential(monitor())
    with pytest.raises(RuntimeError, match="per-env history"):
        model(one_frame())


def test_on_a_replay_buffer_it_refuses():
    buffer = ReplayBuffer(storage=LazyTensorStorage(4), batch_size=2)
    buffer.append_transform(monitor())
    buffer.extend(one_frame().expand(4).clone())
    with pytest.raises(RuntimeError, match="per-env history"):
        buffer.sample()


def test_a_serial_env_of_monitored_envs_resets_each_history():
    # A partial reset inside the batch clears that sub-env's history only (min_dist counts frames).
    env = SerialEnv(2, monitored_env)
    td = env.reset()
    for _ in range(3):
        td = env.rand_step(td)["next"]
    after = env.reset(td.clone().set("_reset", torch.tensor([[[True]], [[False]]])))
    assert after[keys.MONITOR_MIN_DIST][..., -1].flatten().tolist() == [1.0, 3.0]
