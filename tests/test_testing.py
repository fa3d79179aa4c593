import pytest
import torch

from torchrl_riskworld import keys, make_dummy_batch
from torchrl_riskworld.geometry import distance


def test_reproducible(cfg):
    a = make_dummy_batch(cfg, [4], generator=torch.Generator().manual_seed(3))
    b = make_dummy_batch(cfg, [4], generator=torch.Generator().manual_seed(3))
    assert (a == b).all()


def test_well_formed(cfg, generator):
    td = make_dummy_batch(cfg, [64], generator=generator)
    mask = td.get(keys.OBJECT_MASK)
    assert mask[:, 0].all() and (~mask).any(-1).all()  # candidate 0 valid, every row padded somewhere
    valid_history = td.get(keys.OBJECT_HISTORY_MASK)
    assert valid_history[..., -1][mask].all() and not valid_history[~mask].any()
    torch.testing.assert_close(td.get(keys.OBJECT_HISTORY)[..., -1, :][mask], td.get(keys.OBJECT_STATE)[mask])
    future = td.get(keys.FUTURE_MASK)
    torch.testing.assert_close(td.get(keys.TARGET_DIST), distance(td.get(keys.TARGET_XY)))
    assert (td.get(keys.TARGET_CURVE)[~future] == 0).all() and not future[~mask].any()
    risk = td.get(keys.TARGET_RISK)
    assert risk.sum(-1).max() <= 1 and (risk[~mask] == 0).all()
    non_interactive = td.get(keys.SCENARIO_TYPE) == keys.SCENARIO_TYPES.index("non-interactive")
    assert risk[non_interactive].sum() == 0 and td.get(keys.TARGET_CURVE)[non_interactive].sum() == 0
    assert risk.sum() > 0
    one_hot = td.get(keys.OBJECT_STATE)[..., 8:]
    assert (one_hot.sum(-1)[mask] == 1).all()
    ids = td.get(keys.OBJECT_ID)
    assert (ids[~mask] == -1).all() and (ids[mask] > 0).all()


@pytest.mark.parametrize("batch_size", [3, [3], [2, 3]])
def test_batch_shapes(cfg, batch_size):
    td = make_dummy_batch(cfg, batch_size, num_objects=4)
    lead = (batch_size,) if isinstance(batch_size, int) else tuple(batch_size)
    assert td.batch_size == lead
    assert td.get(keys.OBJECT_HISTORY).shape == (*lead, 4, cfg.history_len, cfg.object_feature_dim)


def test_single_object_and_bad_count(cfg):
    assert make_dummy_batch(cfg, [2], num_objects=1).get(keys.OBJECT_MASK).all()
    with pytest.raises(ValueError):
        make_dummy_batch(cfg, [2], num_objects=0)
