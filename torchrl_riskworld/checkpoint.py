"""Training checkpoints: save atomically, load with clear errors, rebuild the model.

A checkpoint is one ``torch.save`` dict (format :data:`FORMAT_VERSION`: weights, optimiser state, config,
epoch, step, best metric, η, :func:`dataset_hash`, extras), loaded with ``weights_only=True``; writing refuses
non-finite weights or η, loading refuses pickled objects, an η outside [0, 1] and a config that does not
build the stored shapes. The fields: ``docs/training.md``, "What a checkpoint stores".

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from torchrl_riskworld import RiskWorldConfig, make_riskworld
    >>> cfg = RiskWorldConfig.tiny()
    >>> path = Path(tempfile.mkdtemp()) / "ckpt.pt"
    >>> _ = save_checkpoint(path, model=make_riskworld(cfg), optimizer=None, config=cfg, epoch=1, step=10,
    ...                 best_metric=0.5, threshold=0.4, data_hash="abc", extra={})
    >>> model, loaded_cfg, eta = model_from_checkpoint(path)
    >>> loaded_cfg == cfg, eta
    (True, 0.4)
"""

from __future__ import annotations

import hashlib
import numbers
import os
from pathlib import Path
from typing import Any

import torch

from torchrl_riskworld.config import RiskWorldConfig
from torchrl_riskworld.data.safe_io import load_tensors
from torchrl_riskworld.modules.world_model import make_riskworld

FORMAT_VERSION = 1
_REQUIRED = ("format", "model", "config", "epoch", "step", "threshold")


class CheckpointError(RuntimeError, ValueError):
    """A checkpoint file is unreadable or not a RiskWorld checkpoint (the message names the file).

    Also a ``ValueError`` (a bad input, as a corrupt clip is), so a command reports it as a user error.
    """


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None,
    config: RiskWorldConfig,
    epoch: int,
    step: int,
    best_metric: float | None,
    threshold: float,
    data_hash: str | None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (a temporary file in the same directory, then ``os.replace``).

    Raises:
        CheckpointError: a non-finite weight or optimiser state, or η non-finite or outside [0, 1]
            (nothing is written).
    """
    path = Path(path)
    _check_threshold(threshold, path)
    bad = _non_finite(model.state_dict()) + _non_finite(None if optimizer is None else optimizer.state_dict())
    if bad:
        raise CheckpointError(
            f"{path}: not written, non-finite values in {bad[:5]}{' ...' if len(bad) > 5 else ''}"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT_VERSION,
        "model": model.state_dict(),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "config": config.to_dict(),
        "epoch": int(epoch),
        "step": int(step),
        "best_metric": None if best_metric is None else float(best_metric),
        "threshold": float(threshold),
        "data_hash": data_hash,
        "extra": dict(extra or {}),
    }
    return save_atomic(path, payload)


def _non_finite(state: Any, name: str = "") -> list[str]:
    """Names of the floating tensors of a (nested) state that hold NaN or inf."""
    if isinstance(state, torch.Tensor):
        return [name] if state.is_floating_point() and not bool(torch.isfinite(state).all()) else []
    if isinstance(state, dict):
        return [
            bad for key, value in state.items() for bad in _non_finite(value, f"{name}.{key}".lstrip("."))
        ]
    if isinstance(state, list | tuple):
        return [bad for i, value in enumerate(state) for bad in _non_finite(value, f"{name}[{i}]")]
    return []


def _check_threshold(threshold: object, path: Path) -> None:
    real = isinstance(threshold, numbers.Real) and not isinstance(threshold, bool)
    if not (real and 0.0 <= float(threshold) <= 1.0):  # NaN fails the range test
        raise CheckpointError(f"{path}: threshold η={threshold!r} is not a finite number in [0, 1]")


def save_atomic(path: str | os.PathLike, payload: Any) -> Path:
    """``torch.save`` to a temporary file in the same directory, then ``os.replace``: a reader never sees half
    a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def update_extra(path: str | os.PathLike, values: dict[str, Any]) -> Path:
    """Merge ``values`` into a checkpoint's ``extra`` and rewrite the file atomically (all else unchanged).

    Used to store what is fitted after training, e.g. the temperature of
    :mod:`torchrl_riskworld.experiments.calibration` (``extra["temperature"]``).
    """
    path = Path(path)
    payload = load_checkpoint(path)
    payload["extra"] = {**payload.get("extra", {}), **values}
    return save_atomic(path, payload)


def checkpoint_temperature(path: str | os.PathLike) -> float:
    """The object-score temperature T stored in a checkpoint's ``extra["temperature"]``, 1.0 when none is.

    ``python -m torchrl_riskworld.experiments.calibration --write-temperature`` fits T on validation
    and stores it (``experiments.calibration.store_temperature``); the risk monitor reports σ(r / T).
    """
    return float(load_checkpoint(path)["extra"].get("temperature", 1.0))


def resolve_features(
    path: str | os.PathLike, cfg: RiskWorldConfig, features: str | None = "auto"
) -> str | None:
    """The feature-cache tag to read for a checkpoint's model.

    ``features`` as given, except ``"auto"``: the tag the checkpoint was trained with
    (``extra["args"]["features"]``), None when it was trained without or its model reads no world features.
    """
    if features != "auto":
        return features
    trained = load_checkpoint(path)["extra"].get("args", {}).get("features", "none")
    return None if trained in (None, "none") or not cfg.use_world_features else trained


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        FileNotFoundError: no such file (names it).
        CheckpointError: the file is unreadable, truncated, or lacks a checkpoint's fields (names it).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    payload = load_tensors(path, CheckpointError, what="checkpoint")  # weights_only: a pickle is refused
    if not isinstance(payload, dict) or any(k not in payload for k in _REQUIRED):
        raise CheckpointError(f"{path}: not a RiskWorld checkpoint (missing fields)")
    if payload["format"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format {payload['format']}, this version reads {FORMAT_VERSION}"
        )
    _check_threshold(payload["threshold"], path)
    return payload


def model_from_checkpoint(path: str | os.PathLike) -> tuple[torch.nn.Module, RiskWorldConfig, float]:
    """Rebuild the model of a checkpoint: ``(model in eval mode, config, threshold η)``."""
    payload = load_checkpoint(path)
    try:
        cfg = RiskWorldConfig.from_dict(payload["config"])
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: invalid stored config ({error})") from error
    model = make_riskworld(cfg)
    mismatches = model.shape_mismatches(payload["model"])
    if mismatches:
        more = f" (and {len(mismatches) - 3} more)" if len(mismatches) > 3 else ""
        raise CheckpointError(
            f"{path}: the stored config does not fit the stored weights: {'; '.join(mismatches[:3])}{more}"
        )
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as error:
        raise CheckpointError(f"{path}: weights do not match the stored config ({error})") from error
    return model.eval(), cfg, float(payload["threshold"])


def dataset_hash(dataset_dir: str | os.PathLike) -> str:
    """SHA-256 (hex) over every clip's ``annotation.json`` and the dataset's ``split.json``.

    Paths (relative to ``dataset_dir``) and contents both enter the hash, so renaming, moving,
    relabelling or re-splitting a clip changes it.
    """
    root = Path(dataset_dir)
    files = sorted(root.glob("clips/*/*/annotation.json"))
    split = root / "split.json"
    if split.is_file():
        files.append(split)
    if not files:
        raise FileNotFoundError(f"{root}: no annotation files or split.json (is it a dataset directory?)")
    digest = hashlib.sha256()
    for file in files:
        digest.update(file.relative_to(root).as_posix().encode())
        digest.update(b"\0")
        digest.update(file.read_bytes())
        digest.update(b"\0")
    return digest.hexdigest()
