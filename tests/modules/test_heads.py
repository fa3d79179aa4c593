import math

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
