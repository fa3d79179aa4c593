"""The CPU default video backbone: a small per-frame CNN with V-JEPA2's grid geometry (stride 16, tubelet 2).

Trainable end-to-end or frozen, no download; :mod:`~torchrl_riskworld.modules.visual` re-exports it and
``docs/visual.md`` describes it.

Examples:
    >>> ConvBackbone(feature_dim=8, width=4, image_size=32).patch_size
    16
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchrl_riskworld.modules.video_input import (
    ImageNetNormalize,
    map_boxes_to_input,
    resize_center_crop,
    to_unit_float,
)

__all__ = ["ConvBackbone"]


def _conv_block(in_channels: int, out_channels: int, stride: int) -> nn.Sequential:
    # GroupNorm, not BatchNorm: features of a clip must not depend on the rest of the batch.
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(math.gcd(8, out_channels), out_channels),
        nn.SiLU(),
    )


class ConvBackbone(nn.Module):
    """A small per-frame CNN with V-JEPA2's grid geometry: stride 16, two frames per temporal slot.

    Four stride-2 stages (widths w, 2w, 4w, 4w) and a 1×1 projection to D_v run on every frame;
    the **features** of consecutive frame pairs (frames 2s, 2s + 1) are then averaged into slot s,
    so the per-frame network sees sharp frames (averaging the inputs would blend moving objects
    before any feature is computed) and its cost is that of K frames. Frames are resized
    (shortest edge -> ``image_size``, bilinear antialiased) and centre-cropped to ``image_size``
    when they have another size, then scaled to [0, 1] and ImageNet-normalised.

    Args:
        feature_dim: D_v, output width.
        width: w, channels of the first stage.
        image_size: side of the square input [px] (a multiple of 16); None keeps frames at their
            own size (both sides must be multiples of 16).
        trainable: False freezes the network at construction (see :meth:`freeze`).

    Shapes:
        video: [B, K, 3, Hpx, Wpx] uint8 or float in [0, 1], K even.
        Returns tokens [B, K / 2, H / 16, W / 16, D_v] (H, W: the input size after resizing).

    Examples:
        >>> import torch
        >>> backbone = ConvBackbone(feature_dim=8, width=4, image_size=32)
        >>> backbone(torch.zeros(2, 4, 3, 32, 32, dtype=torch.uint8)).shape
        torch.Size([2, 2, 2, 2, 8])
    """

    patch_size = 16
    tubelet_size = 2

    def __init__(
        self, *, feature_dim: int = 256, width: int = 32, image_size: int | None = 256, trainable: bool = True
    ):
        super().__init__()
        if image_size is not None and image_size % self.patch_size:
            raise ValueError(f"image_size must be a multiple of {self.patch_size}, got {image_size}")
        self.feature_dim, self.width, self.image_size = feature_dim, width, image_size
        channels = (width, 2 * width, 4 * width, 4 * width)
        layers = [_conv_block(3, channels[0], stride=2)]
        for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
            layers += [_conv_block(c_in, c_out, stride=2), _conv_block(c_out, c_out, stride=1)]
        self.net = nn.Sequential(*layers)
        self.head = nn.Conv2d(channels[-1], feature_dim, kernel_size=1)
        self.normalize = ImageNetNormalize()
        self.trainable = True
        if not trainable:
            self.freeze()

    def freeze(self) -> ConvBackbone:
        """Stop gradients into the backbone and keep it in eval mode (``train()`` is then a no-op)."""
        self.requires_grad_(False)
        self.trainable = False
        return self.train(False)

    def train(self, mode: bool = True) -> ConvBackbone:
        return super().train(mode and self.trainable)

    def preprocess(self, video: Tensor) -> Tensor:
        """Scale, resize/crop and normalise a clip.

        Shapes:
            video: [B, K, C, Hpx, Wpx] uint8 or float. Returns [B, K, C, H, W] float32 normalised.
        """
        video = to_unit_float(video)
        if self.image_size is not None:
            video = resize_center_crop(video, self.image_size, self.image_size)
        return self.normalize(video)

    def map_boxes(self, boxes: Tensor, frame_size: tuple[int, int]) -> Tensor:
        """Boxes in the original frame's pixels -> the backbone input's pixels (the same resize and crop).

        Shapes:
            boxes: [*, 4] x1 y1 x2 y2 [px]. Returns [*, 4] float [px] (not clipped).
        """
        if self.image_size is None:
            return boxes.to(torch.float32) if not boxes.is_floating_point() else boxes
        return map_boxes_to_input(boxes, frame_size, self.image_size, self.image_size)

    def forward(self, video: Tensor) -> Tensor:
        B, K, C, H, W = video.shape
        assert C == 3, f"video must be [B, K, 3, H, W], got {tuple(video.shape)}"
        assert K % self.tubelet_size == 0, (
            f"K={K} frames is not a multiple of tubelet_size={self.tubelet_size}"
        )
        x = self.preprocess(video)  # [B, K, 3, H, W]
        H, W = x.shape[-2:]
        assert H % self.patch_size == 0 and W % self.patch_size == 0, (
            f"input {H}x{W} is not a multiple of {self.patch_size}; set image_size"
        )
        x = self.head(self.net(x.flatten(0, 1)))  # [B·K, D_v, H', W']
        x = x.unflatten(0, (B, K // self.tubelet_size, self.tubelet_size)).mean(2)  # [B, T', D_v, H', W']
        return x.permute(0, 1, 3, 4, 2)  # [B, T', H', W', D_v]
