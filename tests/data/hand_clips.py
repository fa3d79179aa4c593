"""Clips built by hand for the detector and baseline tests: the ego along +x, actors where the test puts
them."""

import torch
from tensordict import TensorDict

from torchrl_riskworld import keys


def hand_clip(ego_x, actors, ego_speed=10.0, ego_y=None, acceleration=None):
    """A clip of T frames: the ego along +x at ``ego_x`` (list), actors as (xy [T, 2], velocity [T, 2],
    present)."""
    T, M = len(ego_x), len(actors)
    ego_xy = torch.stack(
        (
            torch.tensor(ego_x, dtype=torch.float32),
            torch.zeros(T) if ego_y is None else torch.tensor(ego_y, dtype=torch.float32),
        ),
        -1,
    )
    xy = (
        torch.stack([torch.as_tensor(a[0], dtype=torch.float32) for a in actors], 1)
        if M
        else torch.zeros(T, 0, 2)
    )
    velocity = (
        torch.stack([torch.as_tensor(a[1], dtype=torch.float32) for a in actors], 1)
        if M
        else torch.zeros(T, 0, 2)
    )
    present = (
        torch.stack([torch.as_tensor(a[2]) for a in actors], 1) if M else torch.zeros(T, 0, dtype=torch.bool)
    )
    return TensorDict(
        {
            keys.CLIP_FRAME: torch.arange(T) + 1,
            keys.CLIP_EGO_XY: ego_xy,
            keys.CLIP_EGO_HEADING: torch.zeros(T),
            keys.CLIP_EGO_SPEED: torch.full((T,), ego_speed),
            keys.CLIP_EGO_ACCELERATION: torch.zeros(T)
            if acceleration is None
            else torch.tensor(acceleration),
            keys.CLIP_EGO_YAW_RATE: torch.zeros(T),
            keys.CLIP_EGO_LENGTH: torch.full((T,), 4.0),
            keys.CLIP_EGO_WIDTH: torch.full((T,), 2.0),
            keys.CLIP_ACTOR_ID: torch.arange(M).expand(T, M).clone(),
            keys.CLIP_ACTOR_PRESENT: present,
            keys.CLIP_ACTOR_XY: xy,
            keys.CLIP_ACTOR_HEADING: torch.zeros(T, M),
            keys.CLIP_ACTOR_VELOCITY: velocity,
            keys.CLIP_ACTOR_LENGTH: torch.full((T, M), 4.0),
            keys.CLIP_ACTOR_WIDTH: torch.full((T, M), 2.0),
            keys.CLIP_ACTOR_CATEGORY: torch.zeros(T, M, dtype=torch.long),
            keys.CLIP_ACTOR_BOX: torch.zeros(T, M, 4),
            keys.CLIP_ACTOR_BOX_VISIBLE: present.clone(),
        },
        batch_size=[T],
    )


def static(x, y, T):
    return (torch.tensor([[x, y]] * T), torch.zeros(T, 2), torch.ones(T, dtype=torch.bool))
