"""A saved imagination policy: written and read back without running code; refusals name the file."""

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, make_riskworld
from torchrl_riskworld.checkpoint import CheckpointError
from torchrl_riskworld.rl import ImaginationPolicy, load_imagination_policy, save_imagination_policy
from torchrl_riskworld.rl.policy import CommandImaginationEnv, make_actor, make_value

CFG = RiskWorldConfig.tiny(action_dim=2, use_world_features=False)


def saved_policy(tmp_path, hidden=16):
    model = make_riskworld(CFG).eval()
    torch.manual_seed(3)
    env = CommandImaginationEnv(model, num_objects=CFG.max_objects, batch_size=[])
    policy = ImaginationPolicy(make_actor(hidden), make_value(hidden), env, history=[{"reward": 1.0}])
    path = tmp_path / "policy.pt"
    save_imagination_policy(policy, path, settings={"hidden_dim": hidden, "seed": 0})
    return model, policy, path


def test_a_saved_policy_loads_back(tmp_path):
    model, policy, path = saved_policy(tmp_path)
    loaded = load_imagination_policy(path, model, num_objects=CFG.max_objects)
    for mine, theirs in ((loaded.actor, policy.actor), (loaded.value, policy.value)):
        for a, b in zip(mine.state_dict().values(), theirs.state_dict().values(), strict=True):
            assert torch.equal(a, b)
    assert loaded.history == [{"reward": 1.0}]
    with pytest.raises(ValueError, match="hidden_dim"):
        save_imagination_policy(policy, tmp_path / "x.pt", settings={})


def test_refusals_name_the_file(tmp_path):
    model, policy, path = saved_policy(tmp_path)
    payload = torch.load(path, weights_only=True)
    torch.save({k: v for k, v in payload.items() if k != "settings"}, tmp_path / "no_settings.pt")
    with pytest.raises(CheckpointError, match="no_settings.pt: not a saved imagination policy"):
        load_imagination_policy(tmp_path / "no_settings.pt", model, num_objects=CFG.max_objects)
    torch.save({**payload, "settings": {"hidden_dim": 32}}, tmp_path / "wider.pt")
    with pytest.raises(CheckpointError, match="does not fit"):
        load_imagination_policy(tmp_path / "wider.pt", model, num_objects=CFG.max_objects)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_imagination_policy(tmp_path / "junk.pt", model, num_objects=CFG.max_objects)
    with pytest.raises(FileNotFoundError):
        load_imagination_policy(tmp_path / "missing.pt", model, num_objects=CFG.max_objects)
