import math

import pytest
import torch

from torchrl_riskworld.modules.heads import PoolHead, RiskHeads, StepHead, time_to_risk
from torchrl_riskworld.modules.horizon_decoder import MultiHorizonDecoder


def test_time_to_risk_closed_form():
    big = 10.0
    logit = torch.tensor(
        [
            [-big, -big, big, -big],  # first crossing at k = 3 -> 0.15 s
            [big, big, big, big],  # k = 1 -> 0.05 s
            [-big, -big, -big, -big],  # never
            [-big, 0.0, -big, -big],  # σ(0) = 0.5 = γ counts as crossing: k = 2
        ]
    )
    ttr = time_to_risk(logit, threshold=0.5, dt=0.05)
    torch.testing.assert_close(ttr[[0, 1, 3]], torch.tensor([0.15, 0.05, 0.10]))
    assert math.isnan(ttr[2].item())


def test_time_to_risk_threshold():
    logit = torch.logit(torch.tensor([[0.2, 0.6, 0.8, 0.95]]))
    assert abs(time_to_risk(logit, threshold=0.7, dt=0.1).item() - 0.3) < 1e-6
    assert abs(time_to_risk(logit, threshold=0.9, dt=0.1).item() - 0.4) < 1e-6


def test_risk_heads_masking_and_derived():
    heads = RiskHeads(
        step=StepHead(belief_dim=6, hidden_dim=8, position_scale=50.0),
        pool=PoolHead(belief_dim=6, hidden_dim=8),
        ttr_threshold=0.5,
        dt=0.05,
    )
    belief = torch.randn(2, 3, 5, 6)
    mask = torch.tensor([[True, False, True], [True, True, False]])
    risk, xy, dist, curve, min_dist, ttr = heads(belief, mask)
    assert risk.shape == (2, 3) and xy.shape == (2, 3, 5, 2) and dist.shape == curve.shape == (2, 3, 5)
    assert (dist[mask] >= 0).all()
    torch.testing.assert_close(min_dist, dist.amin(-1))
    assert (risk[~mask] == 0).all() and (xy[~mask] == 0).all() and torch.isnan(ttr[~mask]).all()
    expected_ttr = time_to_risk(curve, threshold=0.5, dt=0.05)
    torch.testing.assert_close(ttr[mask], expected_ttr[mask], equal_nan=True)


def test_pool_head_reads_the_mean_future_state():
    pool = PoolHead(belief_dim=4, hidden_dim=8)
    belief = torch.randn(3, 6, 4)
    torch.testing.assert_close(pool(belief), pool(belief.mean(-2, keepdim=True).expand(3, 6, 4)))


def test_multi_horizon_decoder_masks():
    dec = MultiHorizonDecoder(token_dim=5, belief_dim=6, hidden_dim=8, horizon=3)
    token = torch.randn(2, 4, 5)
    mask = torch.tensor([[True, False, True, True], [False, False, False, True]])
    out = dec(token, mask)
    assert out.shape == (2, 4, 3, 6) and (out[~mask] == 0).all()
    # Horizons differ: the embedding makes h_k depend on k.
    assert not torch.allclose(out[0, 0, 0], out[0, 0, 1])


def test_in_the_model_the_heads_decode_the_rollouts_packed_rows(monkeypatch):
    import torchrl_riskworld.modules.heads as heads_module
    from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch, make_riskworld
    from torchrl_riskworld.modules.packing import packed_rows

    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg)
    td = make_dummy_batch(cfg, 4, generator=torch.Generator().manual_seed(0))
    assert not td.get(keys.OBJECT_MASK).all()
    handed = []

    def spy(full, index, lead):
        handed.append(hasattr(full, "_riskworld_packed"))  # the rollout's output, with its packed rows
        return packed_rows(full, index, lead)

    monkeypatch.setattr(heads_module, "packed_rows", spy)
    out = model(td)
    assert handed == [True]
    # Taken by the heads; no other output keeps a second copy of its rows.
    assert not any(
        hasattr(out.get(key), "_riskworld_packed") for key in (keys.BELIEF, keys.STATE, keys.PRIOR_MEAN)
    )


# --- kinematic decoding: a residual on the constant-velocity track of the current state --------------


def _kinematic_model(**overrides):
    from torchrl_riskworld import RiskWorldConfig, make_riskworld

    cfg = RiskWorldConfig.tiny(position_decoding="kinematic", **overrides)
    torch.manual_seed(0)
    return cfg, make_riskworld(cfg).eval()


@pytest.mark.parametrize("rollout", ["rssm", "gru", "none"])
def test_a_zero_residual_is_exactly_constant_velocity(rollout):
    from torchrl_riskworld import keys, make_dummy_batch
    from torchrl_riskworld.geometry import constant_velocity_track

    cfg, model = _kinematic_model(rollout=rollout)
    td = make_dummy_batch(cfg, [4], generator=torch.Generator().manual_seed(1))
    out = model(td.clone())
    mask, state = td.get(keys.OBJECT_MASK), td.get(keys.OBJECT_STATE)
    cv = constant_velocity_track(state[..., :2], state[..., 2:4], cfg.horizon, cfg.frame_dt)  # [B, N, H, 2]
    xy = out.get(keys.PRED_XY)
    assert torch.equal(xy[mask], cv[mask])  # exactly: the residual outputs start at zero
    assert (xy[~mask] == 0).all()
    torch.testing.assert_close(out.get(keys.PRED_DIST)[mask], cv[mask].norm(dim=-1))
    torch.testing.assert_close(out.get(keys.MIN_DIST)[mask], cv[mask].norm(dim=-1).amin(-1))
    # the dense layout (torch.compile's) decodes the same
    dense = model.set_dense(True)(td.clone()).get(keys.PRED_XY)
    torch.testing.assert_close(dense, xy)


def test_kinematic_decoding_with_actions_lets_the_ego_drive_them():
    from torchrl_riskworld import keys, make_dummy_batch
    from torchrl_riskworld.geometry import constant_velocity_track, relative_kinematic_track

    cfg, model = _kinematic_model(action_dim=2, use_world_features=False)
    td = make_dummy_batch(cfg, [3], generator=torch.Generator().manual_seed(2))
    mask, state = td.get(keys.OBJECT_MASK), td.get(keys.OBJECT_STATE)
    speed = td.get(keys.EGO_STATE)[..., 0]
    cv = constant_velocity_track(state[..., :2], state[..., 2:4], cfg.horizon, cfg.frame_dt)
    keep = model(td.clone().set(keys.EGO_FUTURE_ACTION, torch.zeros(3, cfg.horizon, 2))).get(keys.PRED_XY)
    torch.testing.assert_close(keep[mask], cv[mask], atol=1e-4, rtol=0)  # keeping speed is constant velocity
    brake = torch.zeros(3, cfg.horizon, 2)
    brake[..., 0] = -5.0
    braked = model(td.clone().set(keys.EGO_FUTURE_ACTION, brake)).get(keys.PRED_XY)
    expected = relative_kinematic_track(
        state[..., :2], state[..., 2:4], speed, cfg.frame_dt, horizon=cfg.horizon, ego_action=brake
    )
    torch.testing.assert_close(braked[mask], expected[mask])


def test_the_residual_moves_the_decode_and_learns():
    from torchrl_riskworld import RiskWorldLoss, keys, make_dummy_batch

    cfg, model = _kinematic_model()
    td = make_dummy_batch(cfg, [4], generator=torch.Generator().manual_seed(3))
    before = model(td.clone()).get(keys.PRED_XY)
    # the dummy batch's futures are constant velocity: move them so that the residual has something to learn
    target = td.clone().set(keys.TARGET_XY, td.get(keys.TARGET_XY) + 1.0)
    loss = RiskWorldLoss.from_config(model.train(), cfg)(target)
    loss["loss_xy"].backward()
    last = model.heads.module.step.net.net[-1]
    assert last.weight.grad[:2].abs().sum() > 0  # the zero-initialised residual rows get a gradient
    with torch.no_grad():
        last.bias[:2] += 1.0  # one unit of correction: residual_scale [m/s] along x and y
    after = model.eval()(td.clone()).get(keys.PRED_XY)
    mask = td.get(keys.OBJECT_MASK)
    elapsed = torch.arange(1, cfg.horizon + 1) * cfg.frame_dt  # τ_k [s]: the correction acts that long
    moved = (cfg.residual_scale * elapsed).unsqueeze(-1).expand(-1, 2)  # [H, 2] [m]
    torch.testing.assert_close((after - before)[mask], moved.expand_as(after[mask]), atol=1e-4, rtol=0)


def test_step_head_refusals():
    with pytest.raises(ValueError, match="decoding"):
        StepHead(belief_dim=6, hidden_dim=8, position_scale=50.0, decoding="polar")
    kinematic = StepHead(belief_dim=6, hidden_dim=8, position_scale=50.0, decoding="kinematic")
    with pytest.raises(ValueError, match="takes a prior"):
        kinematic(torch.zeros(2, 3, 6))
    with pytest.raises(ValueError, match="takes a prior"):
        kinematic(torch.zeros(2, 3, 6), torch.zeros(2, 3, 2))  # and the elapsed time
    absolute = StepHead(belief_dim=6, hidden_dim=8, position_scale=50.0)
    with pytest.raises(ValueError, match="takes no prior"):
        absolute(torch.zeros(2, 3, 6), torch.zeros(2, 3, 2), torch.ones(3))
    heads = RiskHeads(step=kinematic, pool=PoolHead(belief_dim=6, hidden_dim=8), ttr_threshold=0.5, dt=0.05)
    with pytest.raises(ValueError, match="reads the object and ego states"):
        heads(torch.zeros(1, 2, 3, 6), torch.ones(1, 2, dtype=torch.bool))
