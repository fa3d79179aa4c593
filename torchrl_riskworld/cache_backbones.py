"""Backbones for the feature-cache command line (``python -m torchrl_riskworld.data.features``).

``data`` may not import ``modules`` (DESIGN §3), but the command line must build a backbone with
:func:`~torchrl_riskworld.modules.visual.make_backbone`. This top-level module does it, and
:func:`torchrl_riskworld.data.features.main` loads it by name with ``importlib.import_module``:
the single sanctioned indirection around the import rules (``tests/test_imports.py`` lists this
module's own allowed imports).
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from torchrl_riskworld.data.features import Extractor, make_extractor
from torchrl_riskworld.data.finite import non_finite_tensors
from torchrl_riskworld.data.safe_io import load_tensors
from torchrl_riskworld.modules.visual import DEFAULT_VJEPA2, make_backbone, scene_and_object_features

__all__ = ["CONV_SEED"]

#: Seed of the conv backbone's random initialisation without ``--model``: the same weights in every
#: run, so that a resumed cache never mixes two networks.
CONV_SEED = 0


def _tag(name: str, model: str | None) -> str:
    if model is None:
        return name
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(str(model).rstrip("/")).stem).strip("-.") or "model"
    return stem if stem.startswith(name) else f"{name}-{stem}"


def _load_conv_weights(backbone: torch.nn.Module, path: Path) -> None:
    """Load a conv backbone's state dict file, refusing (``ValueError`` naming ``path``) one that is not a
    torch.save archive of finite tensors that fit the backbone."""
    state = load_tensors(path, ValueError, what="backbone state dict")
    if not isinstance(state, dict) or not all(isinstance(value, torch.Tensor) for value in state.values()):
        raise ValueError(f"{path}: not a backbone state dict (names -> tensors)")
    bad = non_finite_tensors(state)
    if bad:
        raise ValueError(f"{path}: non-finite weights (NaN or inf) in {', '.join(bad[:5])}; refused")
    try:
        backbone.load_state_dict(state)
    except RuntimeError as error:
        reason = " ".join(str(error).split())  # torch's message spans lines
        raise ValueError(f"{path}: does not fit the conv backbone ({reason})") from error


def _backbone_extractor(
    name: str, model: str | None = None, device: str = "cpu", *, fp16: bool = False
) -> tuple[str, Extractor]:
    """(default cache tag, extractor) of backbone ``name`` (``"conv"`` or ``"vjepa2"``).

    Args:
        name: ``"conv"``: :class:`~torchrl_riskworld.modules.visual.ConvBackbone` with its defaults,
            seeded with :data:`CONV_SEED`, or loaded from ``model`` (a ``state_dict`` file);
            ``"vjepa2"``: V-JEPA2 from ``model`` (hub id, directory or native ``.pt``; default
            the paper's ViT-L).
        model: see ``name``.
        device: where the backbone runs.
        fp16: float16 autocast (CUDA only; CPU runs float32).
    """
    if name == "conv":
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(CONV_SEED)
            backbone = make_backbone("conv", trainable=False)
        if model is not None:
            _load_conv_weights(backbone, Path(model))
    elif name == "vjepa2":
        model = model or DEFAULT_VJEPA2
        backbone = make_backbone("vjepa2", path=model)
    else:
        raise ValueError(f"unknown backbone {name!r}; choose from ('conv', 'vjepa2')")
    backbone = backbone.to(device).eval()
    autocast = torch.float16 if fp16 and torch.device(device).type == "cuda" else None
    return _tag(name, model), make_extractor(
        backbone, scene_and_object_features, device=device, autocast_dtype=autocast
    )
