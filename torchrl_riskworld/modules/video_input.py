"""Clip preprocessing shared by the video backbones: scaling, shortest-edge resize and centre crop,
normalisation.

:func:`map_boxes_to_input` applies the same resize and crop to boxes, so that box pooling reads the cells the
backbone saw.

Examples:
    >>> resize_crop_geometry((120, 160), resize_to=64, crop=64)  # (new_h, new_w, top, left)
    (64, 85, 0, 10)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "ImageNetNormalize",
    "map_boxes_to_input",
    "resize_center_crop",
    "resize_crop_geometry",
    "to_unit_float",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def to_unit_float(video: Tensor) -> Tensor:
    """uint8 [0, 255] -> float32 [0, 1]; floats pass through (assumed in [0, 1])."""
    if video.dtype == torch.uint8:
        return video.to(torch.float32) / 255.0
    if not video.is_floating_point():
        raise TypeError(f"video must be uint8 in [0, 255] or float in [0, 1], got {video.dtype}")
    return video


def resize_crop_geometry(frame_size: tuple[int, int], resize_to: int, crop: int) -> tuple[int, int, int, int]:
    """(new_h, new_w, top, left): shortest edge -> resize_to, then a centre crop of crop × crop.

    The same rounding as transformers' ``shortest_edge`` resize and ``center_crop``.
    """
    H, W = int(frame_size[0]), int(frame_size[1])
    if resize_to < crop:
        raise ValueError(f"the resized shortest edge ({resize_to}) must be at least the crop ({crop})")
    if H <= W:
        new_h, new_w = resize_to, int(resize_to * W / H)
    else:
        new_h, new_w = int(resize_to * H / W), resize_to
    return new_h, new_w, int((new_h - crop) / 2.0), int((new_w - crop) / 2.0)


def resize_center_crop(video: Tensor, resize_to: int, crop: int) -> Tensor:
    """Bilinear (antialiased) shortest-edge resize and centre crop of a float clip [B, K, C, H, W]."""
    B, K, C, H, W = video.shape
    new_h, new_w, top, left = resize_crop_geometry((H, W), resize_to, crop)
    if (new_h, new_w) != (H, W):
        frames = F.interpolate(
            video.reshape(B * K, C, H, W),
            size=(new_h, new_w),
            mode="bilinear",
            align_corners=False,
            antialias=True,
        )  # [B·K, C, new_h, new_w]
        video = frames.reshape(B, K, C, new_h, new_w)
    return video[..., top : top + crop, left : left + crop]


def map_boxes_to_input(boxes: Tensor, frame_size: tuple[int, int], resize_to: int, crop: int) -> Tensor:
    """Boxes [*, 4] in frame pixels -> the pixels of the resized and cropped input (not clipped)."""
    assert boxes.shape[-1] == 4, boxes.shape
    H, W = int(frame_size[0]), int(frame_size[1])
    new_h, new_w, top, left = resize_crop_geometry((H, W), resize_to, crop)
    boxes = boxes.to(torch.float32) if not boxes.is_floating_point() else boxes
    scale = boxes.new_tensor([new_w / W, new_h / H, new_w / W, new_h / H])
    offset = boxes.new_tensor([left, top, left, top])
    return boxes * scale - offset


class ImageNetNormalize(nn.Module):
    """ImageNet mean/std normalisation of a float clip [..., C, H, W] in [0, 1]."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(3, 1, 1), persistent=False)

    def forward(self, video: Tensor) -> Tensor:
        return (video - self.mean) / self.std
