"""Dummy datasets whose clips carry synthetic rendered frames (``frames.npz``), for the view tests."""

import torch

from torchrl_riskworld import keys
from torchrl_riskworld.testing import make_dummy_dataset

IMAGE_SIZE = 256  # make_dummy_clip's boxes are drawn for a 256 px view
NUM_FRAMES = 40


def paint_frames(clip) -> torch.Tensor:
    """Synthetic top-down frames of a clip: grey road, every present actor's box filled in white."""
    T, M = clip.batch_size[0], clip.get(keys.CLIP_ACTOR_ID).shape[1]
    rgb = torch.full((T, IMAGE_SIZE, IMAGE_SIZE, 3), 100, dtype=torch.uint8)
    box = clip.get(keys.CLIP_ACTOR_BOX).round().long().clamp(0, IMAGE_SIZE)
    present = clip.get(keys.CLIP_ACTOR_PRESENT)
    for t in range(T):
        for m in range(M):
            if present[t, m]:
                x1, y1, x2, y2 = box[t, m].tolist()
                rgb[t, y1:y2, x1:x2] = 230
    return rgb


def _add_frames(name, clip):
    clip.set(keys.CLIP_RGB, paint_frames(clip))


def rendered_dummy_dataset(root):
    """:func:`make_dummy_dataset` (every type in every split) with :func:`paint_frames` in every clip."""
    return make_dummy_dataset(root, num_frames=NUM_FRAMES, corrupt=_add_frames)
