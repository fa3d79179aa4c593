"""Video backbones (V-JEPA2, a small CNN) and the box pooling that turns their tokens into features.

Paper §"Scene encoding": a frozen video encoder Φ maps the clip I_{t-K+1:t} to a spatio-temporal
token grid. The scene feature s_t is the mean over all tokens; the object feature v_t^i pools the
tokens of the **final temporal slot** inside the current box B_t^i.

Every backbone follows :class:`VisualBackbone`: it maps a clip ``[B, K, C, Hpx, Wpx]`` (uint8 in
[0, 255] or float in [0, 1]) to a token grid ``[B, T', H', W', D_v]`` (T' = K / tubelet_size,
H' = image_size / patch_size) and maps boxes from the original frame into its input pixels
(``map_boxes``), so that :func:`extract_features` can pool them. Two backbones:

- :class:`VJEPA2Backbone`: the paper's encoder through ``transformers.VJEPA2Model`` (optional
  extra ``pip install 'torchrl_riskworld[vision]'``; imported lazily), frozen, encoder only.
- :class:`ConvBackbone`: a small CNN with the same grid geometry (stride 16, tubelet 2), the CPU
  default, trainable end-to-end or frozen, no download.

Shape letters as in :mod:`torchrl_riskworld.keys`, plus T' (temporal slots), H', W' (grid rows and
columns) and D_v (backbone feature width).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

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

#: The paper's encoder on the Hugging Face hub (ViT-L/16, 256 px, 303.9 M encoder parameters).
DEFAULT_VJEPA2 = "facebook/vjepa2-vitl-fpc64-256"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_INSTALL_HINT = "pip install 'torchrl_riskworld[vision]'  (or: pip install 'transformers>=4.53')"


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


# --- preprocessing shared by the backbones -------------------------------------------------------


def _to_unit_float(video: Tensor) -> Tensor:
    """uint8 [0, 255] -> float32 [0, 1]; floats pass through (assumed in [0, 1])."""
    if video.dtype == torch.uint8:
        return video.to(torch.float32) / 255.0
    if not video.is_floating_point():
        raise TypeError(f"video must be uint8 in [0, 255] or float in [0, 1], got {video.dtype}")
    return video


def _resize_crop_geometry(
    frame_size: tuple[int, int], resize_to: int, crop: int
) -> tuple[int, int, int, int]:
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


def _resize_center_crop(video: Tensor, resize_to: int, crop: int) -> Tensor:
    """Bilinear (antialiased) shortest-edge resize and centre crop of a float clip [B, K, C, H, W]."""
    B, K, C, H, W = video.shape
    new_h, new_w, top, left = _resize_crop_geometry((H, W), resize_to, crop)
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


def _map_boxes(boxes: Tensor, frame_size: tuple[int, int], resize_to: int, crop: int) -> Tensor:
    """Boxes [*, 4] in frame pixels -> the pixels of the resized and cropped input (not clipped)."""
    assert boxes.shape[-1] == 4, boxes.shape
    H, W = int(frame_size[0]), int(frame_size[1])
    new_h, new_w, top, left = _resize_crop_geometry((H, W), resize_to, crop)
    boxes = boxes.to(torch.float32) if not boxes.is_floating_point() else boxes
    scale = boxes.new_tensor([new_w / W, new_h / H, new_w / W, new_h / H])
    offset = boxes.new_tensor([left, top, left, top])
    return boxes * scale - offset


class _Normalize(nn.Module):
    """ImageNet mean/std normalisation of a float clip [..., C, H, W] in [0, 1]."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(3, 1, 1), persistent=False)

    def forward(self, video: Tensor) -> Tensor:
        return (video - self.mean) / self.std


# --- the CPU default: a small CNN ----------------------------------------------------------------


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
        self.normalize = _Normalize()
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
        video = _to_unit_float(video)
        if self.image_size is not None:
            video = _resize_center_crop(video, self.image_size, self.image_size)
        return self.normalize(video)

    def map_boxes(self, boxes: Tensor, frame_size: tuple[int, int]) -> Tensor:
        """Boxes in the original frame's pixels -> the backbone input's pixels (the same resize and crop).

        Shapes:
            boxes: [*, 4] x1 y1 x2 y2 [px]. Returns [*, 4] float [px] (not clipped).
        """
        if self.image_size is None:
            return boxes.to(torch.float32) if not boxes.is_floating_point() else boxes
        return _map_boxes(boxes, frame_size, self.image_size, self.image_size)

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


# --- the paper's encoder: V-JEPA2 through transformers -------------------------------------------


def _import_transformers():
    try:
        import transformers
    except ImportError as error:
        raise ImportError(f"The V-JEPA2 backbone needs transformers>=4.53: {_INSTALL_HINT}") from error
    if not hasattr(transformers, "VJEPA2Model"):
        raise ImportError(
            f"transformers {transformers.__version__} has no VJEPA2Model (added in 4.53): {_INSTALL_HINT}"
        )
    return transformers


_NATIVE_PREFIXES = ("module.", "backbone.")
_NATIVE_BLOCK = re.compile(r"blocks\.(\d+)\.(.+)")
_NATIVE_BLOCK_PARTS = ("norm1.", "norm2.", "mlp.fc1.", "mlp.fc2.", "attn.proj.")


def convert_native_vjepa2_state_dict(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Rename a native V-JEPA2 encoder state dict (facebookresearch/vjepa2) to ``VJEPA2Model``'s names.

    ``module.`` / ``backbone.`` prefixes are stripped, ``pos_embed`` is dropped (the encoder uses
    RoPE), fused ``attn.qkv`` weights and biases are split into thirds (query, key, value), and

    =================================  ==============================================
    native                             transformers
    =================================  ==============================================
    ``patch_embed.proj.*``             ``encoder.embeddings.patch_embeddings.proj.*``
    ``blocks.{i}.norm1/norm2.*``       ``encoder.layer.{i}.norm1/norm2.*``
    ``blocks.{i}.attn.qkv.*``          ``encoder.layer.{i}.attention.query/key/value.*``
    ``blocks.{i}.attn.proj.*``         ``encoder.layer.{i}.attention.proj.*``
    ``blocks.{i}.mlp.fc1/fc2.*``       ``encoder.layer.{i}.mlp.fc1/fc2.*``
    ``norm.*``                         ``encoder.layernorm.*``
    =================================  ==============================================

    Args:
        state_dict: the encoder's state dict (e.g. ``torch.load("vitl.pt")["encoder"]``).

    Returns:
        The state dict with ``VJEPA2Model`` names (the predictor's entries are not included).

    Raises:
        KeyError: a key the mapping does not know (listed in the message).
    """
    converted: dict[str, Tensor] = {}
    unknown = []
    for native_key, value in state_dict.items():
        key = native_key
        while key.startswith(_NATIVE_PREFIXES):
            key = key.split(".", 1)[1]
        if key == "pos_embed":
            continue
        if key.startswith("patch_embed."):
            converted["encoder.embeddings.patch_embeddings." + key[len("patch_embed.") :]] = value
        elif key.startswith("norm."):
            converted["encoder.layernorm." + key[len("norm.") :]] = value
        elif (match := _NATIVE_BLOCK.fullmatch(key)) is not None:
            index, rest = match.groups()
            prefix = f"encoder.layer.{index}."
            if rest.startswith("attn.qkv."):
                suffix = rest[len("attn.qkv.") :]
                if value.shape[0] % 3:
                    raise ValueError(
                        f"{native_key}: fused qkv of shape {tuple(value.shape)} is not divisible by 3"
                    )
                for name, part in zip(("query", "key", "value"), value.chunk(3, dim=0), strict=True):
                    converted[f"{prefix}attention.{name}.{suffix}"] = part.clone()
            elif rest.startswith(_NATIVE_BLOCK_PARTS):
                converted[prefix + rest.replace("attn.", "attention.", 1)] = value
            else:
                unknown.append(native_key)
        else:
            unknown.append(native_key)
    if unknown:
        raise KeyError(f"native V-JEPA2 keys with no transformers counterpart: {unknown}")
    return converted


class VJEPA2Backbone(nn.Module):
    """The frozen V-JEPA2 video encoder (``transformers.VJEPA2Model``, the predictor never runs).

    The clip is preprocessed in plain torch as V-JEPA2 expects (transformers' video processor
    needs torchvision): scaled to [0, 1] (uint8 / 255), shortest edge resized to
    ``int(crop_size · resize_scale)`` (bilinear, antialiased), centre-cropped to ``crop_size`` (the
    model's RoPE grid is built for exactly that size), ImageNet-normalised. The encoder's
    ``last_hidden_state`` (B, T'·H'·W', D_v), ordered time then row then column, is reshaped to
    the grid. Parameters are frozen, the module stays in eval mode, and the forward runs under
    ``torch.no_grad()``. Differences from the processor: resizing runs on floats in [0, 1]
    instead of uint8 images (≤ 1/255 apart).

    Build it with :meth:`from_pretrained` (hub id or directory) or :meth:`from_native_checkpoint`
    (the original repository's ``vitl.pt``).

    Args:
        model: a ``transformers.VJEPA2Model``.
        resize_scale: shortest edge before the crop, relative to the crop (V-JEPA2: 256 / 224).

    Shapes:
        video: [B, K, 3, Hpx, Wpx] uint8 or float in [0, 1], K a multiple of ``tubelet_size``.
        Returns tokens [B, K / tubelet_size, crop / patch, crop / patch, D_v].
    """

    def __init__(self, model: nn.Module, *, resize_scale: float = 256 / 224):
        super().__init__()
        config = getattr(model, "config", None)
        if config is None or not hasattr(model, "encoder") or getattr(config, "model_type", None) != "vjepa2":
            raise TypeError(f"model must be a transformers.VJEPA2Model, got {type(model).__name__}")
        patch = config.patch_size
        patch = int(patch if isinstance(patch, int) else patch[0])
        self.model = model
        self.patch_size, self.tubelet_size = patch, int(config.tubelet_size)
        self.feature_dim, self.image_size = int(config.hidden_size), int(config.crop_size)
        self.resize_to = int(self.image_size * resize_scale)
        self.normalize = _Normalize()
        self.model.requires_grad_(False)
        self.train(False)

    @classmethod
    def from_pretrained(
        cls,
        path_or_id: str | Path = DEFAULT_VJEPA2,
        *,
        local_files_only: bool | None = None,
        resize_scale: float = 256 / 224,
        **model_kwargs: Any,
    ) -> VJEPA2Backbone:
        """Load a transformers V-JEPA2 checkpoint (a hub id like ``facebook/vjepa2-vitl-fpc64-256`` or a directory).

        Args:
            path_or_id: hub id or local directory written by ``save_pretrained``.
            local_files_only: never touch the network; None means True for an existing
                directory (no retry against the hub) and False otherwise. A hub id without
                network raises ``OSError`` after ~20 s of retries unless this is True (then it
                only reads the local cache) or ``HF_HUB_OFFLINE=1`` is set.
            resize_scale: see the class.
            **model_kwargs: passed to ``VJEPA2Model.from_pretrained`` (``dtype``, ``revision``, ...).
        """
        transformers = _import_transformers()
        if local_files_only is None:
            local_files_only = Path(path_or_id).is_dir()
        model = transformers.VJEPA2Model.from_pretrained(
            str(path_or_id), local_files_only=local_files_only, **model_kwargs
        )
        return cls(model, resize_scale=resize_scale)

    @classmethod
    def from_native_checkpoint(
        cls,
        path: str | Path | Mapping[str, Any],
        config: Any = None,
        *,
        key: str | None = None,
        resize_scale: float = 256 / 224,
    ) -> VJEPA2Backbone:
        """Load a checkpoint of the original V-JEPA2 repository (``vitl.pt``, ``vith.pt``, ...).

        The encoder's state dict is read from ``key`` (default: ``encoder``, what the
        repository's torch.hub backbones load, else ``target_encoder``) and renamed by
        :func:`convert_native_vjepa2_state_dict`. The predictor is left at its initialisation: it
        never runs.

        Args:
            path: the ``.pt`` file (read with ``torch.load(..., weights_only=True)``), or the
                already loaded checkpoint dict (for files that need ``weights_only=False``).
            config: a ``transformers.VJEPA2Config`` or a dict of its arguments matching the
                checkpoint; None is ViT-L/16 at 256 px (``vitl.pt``). ``vith.pt`` needs
                ``hidden_size=1280, num_hidden_layers=32, num_attention_heads=16``.
            key: the checkpoint entry holding the encoder.
            resize_scale: see the class.

        Raises:
            KeyError: no encoder entry, or parameters that do not match the config.
        """
        transformers = _import_transformers()
        if config is None:
            config = transformers.VJEPA2Config()
        elif isinstance(config, Mapping):
            config = transformers.VJEPA2Config(**config)
        checkpoint = (
            path if isinstance(path, Mapping) else torch.load(path, map_location="cpu", weights_only=True)
        )
        if key is None:
            key = next((k for k in ("encoder", "target_encoder") if k in checkpoint), None)
        if key is None or key not in checkpoint:
            raise KeyError(
                f"no encoder state dict ({key or 'encoder / target_encoder'}) in the checkpoint; "
                f"it holds {sorted(checkpoint)}"
            )
        state_dict = convert_native_vjepa2_state_dict(checkpoint[key])
        model = transformers.VJEPA2Model(config)
        missing, unexpected = model.load_state_dict(state_dict, strict=False)
        missing = [name for name in missing if not name.startswith("predictor.")]
        if missing or unexpected:
            raise KeyError(
                f"checkpoint does not match the config: missing {missing}, unexpected {unexpected}"
            )
        return cls(model, resize_scale=resize_scale)

    def train(self, mode: bool = True) -> VJEPA2Backbone:
        """Always eval: the encoder is frozen (``.train()`` is a no-op)."""
        return super().train(False)

    def preprocess(self, video: Tensor) -> Tensor:
        """Scale, shortest-edge resize, centre crop and normalise a clip, as V-JEPA2 expects.

        Shapes:
            video: [B, K, C, Hpx, Wpx] uint8 or float in [0, 1]. Returns [B, K, C, crop, crop] float32.
        """
        return self.normalize(_resize_center_crop(_to_unit_float(video), self.resize_to, self.image_size))

    def map_boxes(self, boxes: Tensor, frame_size: tuple[int, int]) -> Tensor:
        """Boxes in the original frame's pixels -> the crop's pixels (the same resize and crop as :meth:`preprocess`).

        Shapes:
            boxes: [*, 4] x1 y1 x2 y2 [px]. Returns [*, 4] float [px] (not clipped).
        """
        return _map_boxes(boxes, frame_size, self.resize_to, self.image_size)

    @torch.no_grad()
    def forward_preprocessed(self, pixel_values: Tensor) -> Tensor:
        """Encode an already preprocessed clip (the output of :meth:`preprocess`).

        Shapes:
            pixel_values: [B, K, C, crop, crop] float. Returns [B, K / tubelet_size, H', W', D_v].
        """
        B, K, C, H, W = pixel_values.shape
        assert (H, W) == (self.image_size, self.image_size), (
            f"V-JEPA2 runs on {self.image_size}x{self.image_size} crops, got {H}x{W}"
        )
        assert K % self.tubelet_size == 0, (
            f"K={K} frames is not a multiple of tubelet_size={self.tubelet_size}"
        )
        T, G = K // self.tubelet_size, self.image_size // self.patch_size
        hidden = self.model(pixel_values_videos=pixel_values, skip_predictor=True).last_hidden_state
        assert hidden.shape == (B, T * G * G, self.feature_dim), (
            hidden.shape,
            (B, T * G * G, self.feature_dim),
        )
        return hidden.reshape(B, T, G, G, self.feature_dim)  # [B, T', H', W', D_v]

    def forward(self, video: Tensor) -> Tensor:
        B, K, C, H, W = video.shape
        assert C == 3, f"video must be [B, K, 3, H, W], got {tuple(video.shape)}"
        return self.forward_preprocessed(self.preprocess(video))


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
