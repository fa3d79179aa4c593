"""Hand-built windows for the planner-conditioned tests: a stopped car straight ahead of the ego."""

import torch

from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch

CFG = RiskWorldConfig.tiny(
    action_dim=2, use_world_features=False, position_decoding="kinematic", horizon=60, max_objects=2
)


def stopped_car_ahead(distance=40.0, ego_speed=20.0):
    """One window: a stopped car ``distance`` [m] straight ahead, the ego at ``ego_speed``, a padded slot."""
    window = make_dummy_batch(CFG, [1], num_objects=2, generator=torch.Generator().manual_seed(0))
    window = window.exclude(keys.TARGET, keys.FEATURES)
    state = window.get(keys.OBJECT_STATE).clone()
    state[0, 0, :4] = torch.tensor([distance, 0.0, -ego_speed, 0.0])  # relative velocity: the ego's
    window.set(keys.OBJECT_STATE, state)
    window.set(keys.OBJECT_MASK, torch.tensor([[True, False]]))
    ego = window.get(keys.EGO_STATE).clone()
    ego[0, 0] = ego_speed
    return window.set(keys.EGO_STATE, ego)
