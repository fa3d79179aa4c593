import math
from functools import partial

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv, TransformedEnv, check_env_specs

from tests.rl.scripted_frames import ScriptedFrames, closed_form_model
from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.checkpoint import save_checkpoint, update_extra
from torchrl_riskworld.modules.quantization import is_quantized
from torchrl_riskworld.rl import RiskMonitor, make_highway_env
from torchrl_riskworld.rl.transforms import MonitorFaultError, RiskMonitorFaultWarning

INF = math.inf


def monitored(gaps, *, model=None, history_len=3, **kwargs):
    monitor = RiskMonitor(closed_form_model() if model is None else model, history_len=history_len, **kwargs)
    return TransformedEnv(ScriptedFrames(gaps), monitor), monitor


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_outputs_are_closed_form_and_follow_the_observation_slots():
    # Slots are [padding, farthest ... nearest]; the model sees them nearest first: alignment is by id.
    env, _ = monitored([[8.0, 16.0, 24.0], [9.0, 30.0]])
    td = env.reset()
    risk = td.get(keys.MONITOR_RISK)
    expected = torch.tensor(
        [
            [0.0, sigmoid(12 - 24), sigmoid(12 - 16), sigmoid(12 - 8)],
            [0.0, 0.0, sigmoid(12 - 30), sigmoid(12 - 9)],
        ]
    )
    torch.testing.assert_close(risk, expected)
    # ttr = distance / 10 within 20 m; beyond (the model's NaN) and in padding: +inf
    torch.testing.assert_close(
        td.get(keys.MONITOR_TTR), torch.tensor([[INF, INF, 1.6, 0.8], [INF, INF, INF, 0.9]])
    )
    assert td.get(keys.MONITOR_FLAG).tolist() == [[False, False, False, True], [False, False, False, True]]
    assert td.get(keys.MONITOR_TOP_ACTOR).tolist() == [1, 1]


def test_history_grows_to_k_and_a_partial_reset_clears_only_that_env():
    env, monitor = monitored([[8.0, 16.0], [10.0]], history_len=3)
    td = env.reset()
    # "min_dist" of the closed-form model = history frames the monitor fed for the candidate
    assert td.get(keys.MONITOR_MIN_DIST)[:, -1].tolist() == [1.0, 1.0]
    assert td.get(keys.MONITOR_MIN_DIST)[:, 0].tolist() == [INF, INF]  # padding
    for _ in range(4):
        td = env.rand_step(td)
        td = td.get("next")
    assert monitor.num_frames == [3, 3]
    assert td.get(keys.MONITOR_MIN_DIST)[:, -1].tolist() == [3.0, 3.0]
    before = td.select(*keys_of(monitor)).clone()
    # as a collector does: the current data plus the mask of the envs to reset
    after_reset = env.reset(td.clone().set("_reset", torch.tensor([[True], [False]])))
    assert monitor.num_frames == [1, 3]
    assert after_reset.get(keys.MONITOR_MIN_DIST)[:, -1].tolist() == [1.0, 3.0]
    # the env that was not reset keeps its last outputs
    assert (after_reset[1].select(*keys_of(monitor)) == before[1]).all()
    td = env.rand_step(after_reset).get("next")
    assert monitor.num_frames == [2, 3]
    assert td.get(keys.MONITOR_MIN_DIST)[:, -1].tolist() == [2.0, 3.0]


def keys_of(monitor):
    return monitor.out_keys


@pytest.mark.parametrize("fill", [INF, 3.0])
def test_frames_without_candidates_give_no_nan(fill):
    env, _ = monitored([[], [12.0]], fill=fill)
    td = env.rollout(3)
    for key in (keys.MONITOR_RISK, keys.MONITOR_TTR, keys.MONITOR_MIN_DIST):
        assert not td.get(("next", *key)).isnan().any(), key
    empty = td.get("next")[0]
    assert (empty.get(keys.MONITOR_RISK) == 0).all() and not empty.get(keys.MONITOR_FLAG).any()
    assert (empty.get(keys.MONITOR_TTR) == fill).all() and (empty.get(keys.MONITOR_MIN_DIST) == fill).all()
    assert (empty.get(keys.MONITOR_TOP_ACTOR) == -1).all()


def test_specs_and_custom_keys():
    names = ("risk", "ttr", "min_dist", "flag", "top", "unknown", "valid", "faults")
    out_keys = [("shield_in", name) for name in names]
    env, _ = monitored([[8.0], [9.0]], out_keys=out_keys)
    check_env_specs(env)
    td = env.reset()
    assert td.get(("shield_in", "risk")).shape == (2, 4) and td.get(("shield_in", "top")).shape == (2,)
    assert keys.MONITOR not in td.keys()


def test_max_objects_scores_the_nearest_and_reports_the_others_unknown():
    env, _ = monitored([[8.0, 16.0, 24.0], [9.0, 30.0]], max_objects=2)
    with pytest.warns(RiskMonitorFaultWarning, match=r"env 0: actor ids \[3\] beyond the 2 the model scores"):
        td = env.reset()
    expected = torch.tensor(
        [[0.0, 1.0, sigmoid(12 - 16), sigmoid(12 - 8)], [0.0, 0.0, sigmoid(12 - 30), sigmoid(12 - 9)]]
    )
    torch.testing.assert_close(td.get(keys.MONITOR_RISK), expected)
    # the farthest is not scored: unknown, the worst case in every output, never a silent 0
    assert td.get(keys.MONITOR_UNKNOWN).tolist() == [[False, True, False, False], [False] * 4]
    assert td.get(keys.MONITOR_FLAG)[0, 1] and td.get(keys.MONITOR_TTR)[0, 1] == 0.0
    assert td.get(keys.MONITOR_VALID).tolist() == [False, True]
    assert td.get(keys.MONITOR_FAULTS).tolist() == [1, 0]
    with pytest.raises(ValueError, match="max_objects"):
        RiskMonitor(closed_form_model(), history_len=3, max_objects=0)


def test_a_sampled_rollouts_model_adds_the_risk_spread():
    from torchrl_riskworld.modules.uncertainty import SampledRollouts

    torch.manual_seed(0)
    model = make_riskworld(RiskWorldConfig.tiny(use_world_features=False))
    env, monitor = monitored(
        [[8.0, 16.0, 24.0], [9.0, 30.0]], model=SampledRollouts(model, num_samples=4), history_len=4
    )
    assert monitor.with_spread
    check_env_specs(env)
    td = env.rollout(3)
    spread = td.get(("next", *keys.MONITOR_RISK_STD))
    assert spread.shape == (2, 3, 4) and (spread >= 0).all()  # [env, step, slot]
    assert (spread[1, :, :2] == 0).all() and (spread[0, :, 0] == 0).all()  # padding slots
    assert (spread[0, :, 1:] > 0).all()  # sampled futures disagree on real candidates
    plain, _ = monitored([[8.0], [9.0]], model=model, history_len=4)
    assert keys.MONITOR_RISK_STD not in plain.reset().keys(True)


def test_envs_of_a_batch_do_not_see_each_other():
    torch.manual_seed(0)
    model = make_riskworld(RiskWorldConfig.tiny(use_world_features=False))
    pair, _ = monitored([[8.0, 16.0, 24.0], [9.0, 30.0]], model=model, history_len=4)
    alone, _ = monitored([[9.0, 30.0]], model=model, history_len=4)
    a, b = pair.rollout(6), alone.rollout(6)
    for key in (keys.MONITOR_RISK, keys.MONITOR_TTR, keys.MONITOR_MIN_DIST):
        torch.testing.assert_close(a.get(("next", *key))[1], b.get(("next", *key))[0])


def test_refuses_models_with_video_features_and_bad_arguments():
    with pytest.raises(ValueError, match="video features"):
        RiskMonitor(make_riskworld(RiskWorldConfig.tiny()), history_len=4)
    with pytest.raises(ValueError, match="threshold"):
        RiskMonitor(closed_form_model(), history_len=4, threshold=1.5)
    with pytest.raises(ValueError, match="history_len"):
        RiskMonitor(closed_form_model(), history_len=0)
    with pytest.raises(ValueError, match="in_keys"):
        RiskMonitor(closed_form_model(), history_len=4, in_keys=[keys.WORLD_EGO])
    with pytest.raises(RuntimeError, match="TransformedEnv"):
        RiskMonitor(closed_form_model(), history_len=4)(TensorDict({}, batch_size=[]))


def _checkpoint(path, cfg):
    return save_checkpoint(
        path,
        model=make_riskworld(cfg),
        optimizer=None,
        config=cfg,
        epoch=1,
        step=1,
        best_metric=None,
        threshold=0.35,
        data_hash=None,
    )


def test_from_checkpoint_takes_k_eta_and_the_stored_temperature(tmp_path):
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    path = _checkpoint(tmp_path / "ckpt.pt", cfg)
    monitor = RiskMonitor.from_checkpoint(path)
    assert (monitor.history_len, monitor.threshold, monitor.max_objects) == (
        cfg.history_len,
        0.35,
        cfg.max_objects,
    )
    assert monitor.temperature == 1.0 and not monitor.model.training
    update_extra(path, {"temperature": 1.7})  # what calibration --write-temperature stores
    assert RiskMonitor.from_checkpoint(path).temperature == 1.7
    assert RiskMonitor.from_checkpoint(path, temperature=1.0).temperature == 1.0


def test_from_checkpoint_int8_runs_a_quantized_copy_close_to_the_float_model(tmp_path):
    torch.manual_seed(0)
    path = _checkpoint(tmp_path / "ckpt.pt", RiskWorldConfig.tiny(use_world_features=False))
    int8 = RiskMonitor.from_checkpoint(path, int8=True)
    assert is_quantized(int8.model) and not is_quantized(RiskMonitor.from_checkpoint(path).model)
    gaps = [[8.0, 16.0, 24.0], [9.0, 30.0]]
    plain_env = TransformedEnv(ScriptedFrames(gaps), RiskMonitor.from_checkpoint(path))
    int8_env = TransformedEnv(ScriptedFrames(gaps), int8)
    a, b = plain_env.reset(), int8_env.reset()
    for _ in range(3):
        a, b = plain_env.rand_step(a).get("next"), int8_env.rand_step(b).get("next")
    torch.testing.assert_close(b.get(keys.MONITOR_RISK), a.get(keys.MONITOR_RISK), rtol=0.0, atol=0.02)
    with pytest.raises(ValueError, match="CPU"):
        RiskMonitor.from_checkpoint(path, int8=True, device="meta")


def test_temperature_rescales_the_risk_but_keeps_the_flags():
    # logit = 12 - gap; at gap 8, σ(4) = 0.982 >= η = 0.9, but σ(4 / 2) = 0.881 < η: still flagged.
    plain, _ = monitored([[8.0, 16.0]], threshold=0.9)
    tempered, _ = monitored([[8.0, 16.0]], threshold=0.9, temperature=2.0)
    a, b = plain.reset(), tempered.reset()
    # slots: [padding, padding, farthest, nearest]
    torch.testing.assert_close(
        b.get(keys.MONITOR_RISK), torch.tensor([[0.0, 0.0, sigmoid(-2.0), sigmoid(2.0)]])
    )
    assert (
        a.get(keys.MONITOR_FLAG).tolist()
        == b.get(keys.MONITOR_FLAG).tolist()
        == [[False, False, False, True]]
    )
    assert a.get(keys.MONITOR_TOP_ACTOR).tolist() == b.get(keys.MONITOR_TOP_ACTOR).tolist()
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="temperature"):
            RiskMonitor(closed_form_model(), history_len=3, temperature=bad)


@pytest.mark.slow
def test_collector_over_two_highway_envs_with_partial_resets():
    """The issue's check: 200 frames from a SyncDataCollector (TorchRL 0.15: ``Collector``) over a
    2-env SerialEnv, with episodes of different lengths so that the collector resets one env at a time."""
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    torch.manual_seed(0)
    make = partial(make_highway_env, scenario="collision", family="intersection", max_objects=cfg.max_objects)
    base = SerialEnv(2, [partial(make, max_steps=30), partial(make, max_steps=45)])
    monitor = RiskMonitor(make_riskworld(cfg), history_len=cfg.history_len, threshold=cfg.threshold)
    env = TransformedEnv(base, monitor)
    env.set_seed(0)
    collector = Collector(env, policy=None, frames_per_batch=200, total_frames=200)
    try:
        data = next(iter(collector))
    finally:
        collector.shutdown()
    N = cfg.max_objects
    assert data.batch_size == (2, 100)
    assert data.get(("next", "truncated")).sum() >= 3  # both envs ended episodes, at different frames
    shapes = {
        keys.MONITOR_RISK: (2, 100, N),
        keys.MONITOR_TTR: (2, 100, N),
        keys.MONITOR_MIN_DIST: (2, 100, N),
        keys.MONITOR_FLAG: (2, 100, N),
        keys.MONITOR_TOP_ACTOR: (2, 100),
    }
    for key, shape in shapes.items():
        for value in (data.get(key), data.get(("next", *key))):
            assert value.shape == shape, key
            assert not value.float().isnan().any(), key
    risk = data.get(("next", *keys.MONITOR_RISK))
    mask = data.get(("next", *keys.OBJECT_MASK))
    assert ((risk >= 0) & (risk <= 1)).all() and (risk[~mask] == 0).all()
    top = data.get(("next", *keys.MONITOR_TOP_ACTOR))
    ids = data.get(("next", *keys.OBJECT_ID))
    assert ((top == -1) | (top.unsqueeze(-1) == ids).any(-1)).all()  # the top actor is a candidate
    assert len(monitor.num_frames) == 2 and all(1 <= n <= cfg.history_len for n in monitor.num_frames)


class _NaNRisk(torch.nn.Module):
    def forward(self, state, history_mask, mask):
        logit = torch.full(mask.shape, math.nan)
        return logit, torch.zeros(mask.shape), torch.zeros(mask.shape)


def test_non_finite_scores_are_unknown_never_no_risk():
    from tensordict.nn import TensorDictModule

    nan_model = TensorDictModule(
        _NaNRisk(),
        in_keys=[keys.OBJECT_STATE, keys.OBJECT_HISTORY_MASK, keys.OBJECT_MASK],
        out_keys=[keys.RISK_LOGIT, keys.TTR, keys.MIN_DIST],
    )
    env, _ = monitored([[8.0, 16.0], [10.0]], model=nan_model)
    with pytest.warns(RiskMonitorFaultWarning, match=r"non-finite risk logits or distances for actor ids \["):
        td = env.reset()
    assert td.get(keys.MONITOR_UNKNOWN).tolist() == [[False, False, True, True], [False, False, False, True]]
    assert td.get(keys.MONITOR_FLAG).tolist() == td.get(keys.MONITOR_UNKNOWN).tolist()
    assert td.get(keys.MONITOR_FAULTS).tolist() == [2, 1]
    strict, _ = monitored([[8.0, 16.0], [10.0]], model=nan_model, on_fault="raise")
    with pytest.raises(MonitorFaultError, match=r"RiskMonitor: .*non-finite risk logits or distances"):
        strict.reset()
    empty, _ = monitored([[], []], model=nan_model)  # padding may hold anything: nothing to report
    assert not empty.reset().get(keys.MONITOR_FLAG).any()
