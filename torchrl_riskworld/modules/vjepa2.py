"""The paper's video encoder: frozen V-JEPA2 through ``transformers.VJEPA2Model`` (imported lazily).

Needs the optional extra ``pip install 'torchrl_riskworld[vision]'``; loads a hub id, a ``save_pretrained``
directory or a native checkpoint of the original repository (:func:`convert_native_vjepa2_state_dict`).
:mod:`~torchrl_riskworld.modules.visual` re-exports every name; ``docs/visual.md`` describes it.

Examples:
    >>> sorted(convert_native_vjepa2_state_dict({"module.norm.weight": torch.ones(2)}))
    ['encoder.layernorm.weight']
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from torchrl_riskworld.modules.video_input import (
    ImageNetNormalize,
    map_boxes_to_input,
    resize_center_crop,
    to_unit_float,
)

__all__ = ["DEFAULT_VJEPA2", "VJEPA2Backbone", "convert_native_vjepa2_state_dict"]

#: The paper's encoder on the Hugging Face hub (ViT-L/16, 256 px, 303.9 M encoder parameters).
DEFAULT_VJEPA2 = "facebook/vjepa2-vitl-fpc64-256"
_INSTALL_HINT = "pip install 'torchrl_riskworld[vision]'  (or: pip install 'transformers>=4.53')"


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


def _load_native(path) -> Mapping:
    # torch.load with weights_only (no code runs); an empty, truncated, foreign or pickled-object file is one
    # ValueError naming it (a user's error at the command line), not torch's traceback.
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except (
        Exception
    ) as err:  # EOFError (empty), RuntimeError (bad zip), UnpicklingError (a refused global), ...
        reason = (str(err).strip().splitlines() or [""])[0][:200]
        raise ValueError(
            f"{path}: not a readable V-JEPA 2 checkpoint (torch.load with weights_only=True: "
            f"{type(err).__name__}{': ' + reason if reason else ''})"
        ) from err
    if not isinstance(checkpoint, Mapping):
        raise ValueError(
            f"{path}: not a V-JEPA 2 checkpoint (holds a {type(checkpoint).__name__}, not a dict)"
        )
    return checkpoint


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
        self.normalize = ImageNetNormalize()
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
        """Load a transformers V-JEPA2 checkpoint (a hub id like ``facebook/vjepa2-vitl-fpc64-256`` or a
        directory).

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
        checkpoint = path if isinstance(path, Mapping) else _load_native(path)
        transformers = _import_transformers()
        if config is None:
            config = transformers.VJEPA2Config()
        elif isinstance(config, Mapping):
            config = transformers.VJEPA2Config(**config)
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
        return self.normalize(resize_center_crop(to_unit_float(video), self.resize_to, self.image_size))

    def map_boxes(self, boxes: Tensor, frame_size: tuple[int, int]) -> Tensor:
        """Boxes in the original frame's pixels -> the crop's pixels (the same resize and crop as
        :meth:`preprocess`).

        Shapes:
            boxes: [*, 4] x1 y1 x2 y2 [px]. Returns [*, 4] float [px] (not clipped).
        """
        return map_boxes_to_input(boxes, frame_size, self.resize_to, self.image_size)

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
