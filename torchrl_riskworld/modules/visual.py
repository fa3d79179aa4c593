"""Video backbones and the box pooling that turns their tokens into the scene and object features.

A :class:`VisualBackbone` maps a clip ``[B, K, C, Hpx, Wpx]`` to a token grid ``[B, T', H', W', D_v]``;
:func:`extract_features` pools it into s_t (mean of all tokens) and v_t^i (the final temporal slot inside
each box). Backbones: :class:`ConvBackbone` (CPU default) and :class:`VJEPA2Backbone` (the paper's).
The method, shapes and backbone details are in ``docs/visual.md``.

Examples:
    >>> import torch
    >>> backbone = make_backbone("conv", feature_dim=8, width=4, image_size=32)
    >>> scene, objects, visible = extract_features(backbone, torch.zeros(1, 2, 3, 32, 32), torch.zeros(1, 3,
    ...     4))
    >>> scene.shape, objects.shape
    (torch.Size([1, 8]), torch.Size([1, 3, 8]))
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_riskworld.modules.conv_backbone import ConvBackbone
from torchrl_riskworld.modules.video_input import IMAGENET_MEAN, IMAGENET_STD
from torchrl_riskworld.modules.vjepa2 import DEFAULT_VJEPA2, VJEPA2Backbone, convert_native_vjepa2_state_dict

__all__ = [
    "DEFAULT_VJEPA2",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "ConvBackbone",
    "VJEPA2Backbone",
    "VisualBackbone",
    "convert_native_vjepa2_state_dict",
    "extract_features",
    "make_backbone",
    "pool_boxes",
    "scene_and_object_features",
]


@runtime_checkable
class VisualBackbone(Protocol):
    """What :func:`extract_features` and the feature cache need from a video backbone.

    Attributes:
        patch_size: input pixels per grid cell (per side).
        tubelet_size: input frames per temporal slot.
        feature_dim: D_v, width of each token.
        image_size: side of the square input the backbone runs on [px], or None when it takes
            frames at their own size.

    Shapes:
        ``backbone(video)``: video [B, K, C, Hpx, Wpx] uint8 or float in [0, 1] ->
        tokens [B, K / tubelet_size, H', W', D_v].
        ``backbone.map_boxes(boxes, (Hpx, Wpx))``: [B, N, 4] frame pixels -> [B, N, 4] input pixels.
    """

    patch_size: int
    tubelet_size: int
    feature_dim: int
    image_size: int | None

    def __call__(self, video: Tensor) -> Tensor: ...

    def map_boxes(self, boxes: Tensor, frame_size: tuple[int, int]) -> Tensor: ...


# --- box pooling ---------------------------------------------------------------------------------


def _cell_overlap(lo: Tensor, hi: Tensor, num_cells: int, patch_size: int) -> Tensor:
    """Length of [lo, hi] inside each cell [j p, (j + 1) p], j < num_cells: [B, N] -> [B, N, G]."""
    edges = torch.arange(num_cells + 1, device=lo.device, dtype=lo.dtype) * patch_size
    start = torch.maximum(lo.unsqueeze(-1), edges[:-1])  # [B, N, G]
    end = torch.minimum(hi.unsqueeze(-1), edges[1:])  # [B, N, G]
    return (end - start).clamp_min(0.0).nan_to_num(0.0)


def pool_boxes(grid: Tensor, boxes: Tensor, patch_size: int) -> tuple[Tensor, Tensor]:
    """Area-weighted mean of the grid cells each box overlaps.

    Cell (i, j) covers input pixels [j p, (j + 1) p] × [i p, (i + 1) p]; a box's weight on a cell is
    the area of their intersection, so the result is exact for cell-aligned boxes and equals the
    mean over the box's pixels of the grid upsampled (nearest) to pixels. Boxes are clipped to
    the image [0, W' p] × [0, H' p]. Special cases:

    - degenerate boxes (zero width or height) whose centre lies in the image (borders included)
      take the cell containing the centre;
    - boxes entirely outside the image, inverted boxes (x2 < x1 or y2 < y1) and boxes with a
      non-finite coordinate get ``visible=False`` and zero features.

    Args:
        grid: one temporal slot of the token grid.
        boxes: x1 y1 x2 y2 in input pixels [px] (the backbone's input, after ``map_boxes``).
        patch_size: p, input pixels per grid cell.

    Shapes:
        grid: [B, H', W', D]; boxes: [B, N, 4]. Returns (features [B, N, D], visible [B, N] bool).

    Examples:
        >>> import torch
        >>> grid = torch.arange(4.0).reshape(1, 2, 2, 1)  # cells 0 1 / 2 3, 16 px each
        >>> boxes = torch.tensor([[[0.0, 0.0, 16.0, 16.0], [8.0, 0.0, 24.0, 32.0], [40.0, 0.0, 50.0, 9.0]]])
        >>> features, visible = pool_boxes(grid, boxes, patch_size=16)
        >>> features[0, :, 0].tolist(), visible[0].tolist()
        ([0.0, 1.5, 0.0], [True, True, False])
    """
    B, Hg, Wg, D = grid.shape
    N = boxes.shape[1] if boxes.dim() == 3 else -1
    assert boxes.shape == (B, N, 4), (boxes.shape, grid.shape)
    dtype = boxes.dtype if boxes.is_floating_point() and boxes.dtype != torch.float16 else torch.float32
    boxes = boxes.to(dtype)
    x1, y1, x2, y2 = boxes.unbind(-1)  # [B, N] each
    height, width = Hg * patch_size, Wg * patch_size
    ox = _cell_overlap(x1, x2, Wg, patch_size)  # [B, N, W']
    oy = _cell_overlap(y1, y2, Hg, patch_size)  # [B, N, H']

    well_formed = torch.isfinite(boxes).all(-1) & (x2 >= x1) & (y2 >= y1)  # [B, N]
    covered = well_formed & (ox.sum(-1) > 0) & (oy.sum(-1) > 0)
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    centre_inside = well_formed & (cx >= 0) & (cx <= width) & (cy >= 0) & (cy <= height)
    fallback = ~covered & centre_inside  # degenerate but inside: the centre's cell
    visible = covered | fallback
    col = (cx / patch_size).nan_to_num(0.0).floor().clamp(0, Wg - 1).long()  # [B, N]
    row = (cy / patch_size).nan_to_num(0.0).floor().clamp(0, Hg - 1).long()  # [B, N]
    ox = torch.where(fallback.unsqueeze(-1), F.one_hot(col, Wg).to(dtype), ox)
    oy = torch.where(fallback.unsqueeze(-1), F.one_hot(row, Hg).to(dtype), oy)
    ox = ox.masked_fill(~visible.unsqueeze(-1), 0.0)
    oy = oy.masked_fill(~visible.unsqueeze(-1), 0.0)

    weight = (oy.unsqueeze(-1) * ox.unsqueeze(-2)).reshape(B, N, Hg * Wg)  # [B, N, H'·W']
    weight = weight / weight.sum(-1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
    features = torch.bmm(weight.to(grid.dtype), grid.reshape(B, Hg * Wg, D))  # [B, N, D]
    return features, visible


def scene_and_object_features(
    tokens: Tensor, boxes: Tensor, patch_size: int
) -> tuple[Tensor, Tensor, Tensor]:
    """The paper's pooling: s = mean over all tokens, v^i = box pooling of the final temporal slot.

    Args:
        tokens: a backbone's token grid.
        boxes: current boxes x1 y1 x2 y2 in the backbone's input pixels [px].
        patch_size: input pixels per grid cell.

    Shapes:
        tokens: [B, T', H', W', D]; boxes: [B, N, 4].
        Returns (scene [B, D], objects [B, N, D], visible [B, N] bool).

    Examples:
        >>> import torch
        >>> tokens = torch.ones(2, 3, 4, 4, 8)
        >>> scene, objects, visible = scene_and_object_features(tokens, torch.zeros(2, 5, 4), 16)
        >>> scene.shape, objects.shape, visible.shape
        (torch.Size([2, 8]), torch.Size([2, 5, 8]), torch.Size([2, 5]))
    """
    assert tokens.dim() == 5, f"tokens must be [B, T', H', W', D], got {tuple(tokens.shape)}"
    B = tokens.shape[0]
    assert boxes.dim() == 3 and boxes.shape[0] == B and boxes.shape[-1] == 4, (boxes.shape, tokens.shape)
    scene = tokens.mean(dim=(1, 2, 3))  # [B, D]
    objects, visible = pool_boxes(tokens[:, -1], boxes, patch_size)  # [B, N, D], [B, N]
    return scene, objects, visible


def extract_features(backbone: VisualBackbone, video: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Run a backbone on a clip and pool the scene and the current boxes (given in frame pixels).

    Args:
        backbone: any :class:`VisualBackbone`.
        video: the K history frames, the current frame last.
        boxes: current boxes x1 y1 x2 y2 in the original frame's pixels [px].

    Shapes:
        video: [B, K, C, Hpx, Wpx]; boxes: [B, N, 4].
        Returns (scene [B, D_v], objects [B, N, D_v], visible [B, N] bool).
    """
    B, K, C, H, W = video.shape
    assert boxes.dim() == 3 and boxes.shape[0] == B and boxes.shape[-1] == 4, (boxes.shape, video.shape)
    tokens = backbone(video)  # [B, T', H', W', D_v]
    mapped = backbone.map_boxes(boxes, (H, W))  # [B, N, 4] input pixels
    return scene_and_object_features(tokens, mapped, backbone.patch_size)


# --- factory ---------------------------------------------------------------------------------------

BACKBONES = ("conv", "vjepa2")


def make_backbone(name: str, **kwargs: Any) -> nn.Module:
    """Build a backbone by name (what the feature-cache CLI calls).

    Args:
        name: ``"conv"`` (:class:`ConvBackbone`; kwargs are its arguments) or ``"vjepa2"``
            (:class:`VJEPA2Backbone`; ``path`` is a hub id or directory, default
            :data:`DEFAULT_VJEPA2`, or a native ``.pt`` file; other kwargs go to
            :meth:`~VJEPA2Backbone.from_pretrained` or :meth:`~VJEPA2Backbone.from_native_checkpoint`).

    Examples:
        >>> make_backbone("conv", feature_dim=8, width=4, image_size=32).feature_dim
        8
    """
    if name == "conv":
        return ConvBackbone(**kwargs)
    if name == "vjepa2":
        path = kwargs.pop("path", DEFAULT_VJEPA2)
        if Path(path).is_file():
            return VJEPA2Backbone.from_native_checkpoint(path, kwargs.pop("config", None), **kwargs)
        return VJEPA2Backbone.from_pretrained(path, **kwargs)
    raise ValueError(f"unknown backbone {name!r}; choose from {BACKBONES}")
