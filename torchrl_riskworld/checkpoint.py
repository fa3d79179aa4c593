"""Training checkpoints: save atomically, load with clear errors, rebuild the model.

A checkpoint is one ``torch.save`` dict (format :data:`FORMAT_VERSION`: weights, optimiser state, config,
epoch, step, best metric, η, :func:`dataset_hash`, extras), loaded with ``weights_only=True``. Writing and
reading hold it to the same rules: finite weights and optimiser state, η in [0, 1]; reading also refuses
a file that is not such a dict (empty, foreign, truncated, pickled objects, a field of the wrong type) and
a config that does not build the stored shapes, checked before the model is allocated. The fields and
the refusals: ``docs/training.md``, "What a checkpoint stores".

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
import math
import numbers
import os
from pathlib import Path
from typing import Any

import torch

from torchrl_riskworld.config import RiskWorldConfig
from torchrl_riskworld.data.finite import non_finite_tensors
from torchrl_riskworld.data.safe_io import load_tensors
from torchrl_riskworld.modules.world_model import make_riskworld

FORMAT_VERSION = 1
#: Every field :func:`save_checkpoint` writes.
_FIELDS = (
    "format",
    "model",
    "optimizer",
    "config",
    "epoch",
    "step",
    "best_metric",
    "threshold",
    "data_hash",
    "extra",
)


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
    bad = non_finite_tensors(model.state_dict()) + non_finite_tensors(
        None if optimizer is None else optimizer.state_dict()
    )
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


def _check_threshold(threshold: object, path: Path, name: str = "threshold") -> None:
    if not (_is_finite_real(threshold) and 0.0 <= float(threshold) <= 1.0):
        raise CheckpointError(f"{path}: {name} η={_short(threshold)} is not a finite number in [0, 1]")


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _is_finite_real(value: object) -> bool:
    """A number (not a bool) that is a finite float: NaN, ±inf and ints beyond a float's range are not."""
    try:
        return _is_real(value) and math.isfinite(float(value))
    except OverflowError:
        return False


def _short(value: object) -> str:
    text = repr(value)  # torch's weights-only loader refuses the ints too long for repr (over 600 digits)
    return f"{text[:40]}{'...' if len(text) > 40 else ''}"


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _described(value: object) -> str:
    """``a str ('abc')``: a stored value's type and a short form of it, for a refusal."""
    name = type(value).__name__
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name} ({_short(value)})"


def _is_plain_dict(value: object) -> bool:
    return isinstance(value, dict) and all(isinstance(key, str) for key in value)


def _check_fields(payload: object, path: Path) -> None:
    """Refuse a loaded ``payload`` that is not the dict :func:`save_checkpoint` writes, naming the field."""
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: not a RiskWorld checkpoint (it stores {_described(payload)})")
    missing = [name for name in _FIELDS if name not in payload]
    if missing:
        raise CheckpointError(f"{path}: not a RiskWorld checkpoint (missing fields: {', '.join(missing)})")
    if not (isinstance(payload["format"], int) and not isinstance(payload["format"], bool)):
        raise CheckpointError(f"{path}: checkpoint format is {_described(payload['format'])}, not a number")
    if payload["format"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format {payload['format']}, this version reads {FORMAT_VERSION}"
        )
    expected = {
        "model": (_is_state_dict, "a state dict (names -> tensors)"),
        "optimizer": (lambda v: v is None or _is_plain_dict(v), "an optimiser state dict or None"),
        "config": (_is_plain_dict, "a config dict"),
        "epoch": (_is_count, "an int >= 0"),
        "step": (_is_count, "an int >= 0"),
        "best_metric": (lambda v: v is None or _is_real(v), "a number or None"),
        "data_hash": (lambda v: v is None or isinstance(v, str), "a str or None"),
        "extra": (_is_plain_dict, "a dict"),
    }
    for name, (valid, what) in expected.items():
        if not valid(payload[name]):
            raise CheckpointError(f"{path}: field {name!r} is {_described(payload[name])}, not {what}")
    _check_extra(payload["extra"], path)


def _is_state_dict(value: object) -> bool:
    return _is_plain_dict(value) and all(isinstance(tensor, torch.Tensor) for tensor in value.values())


def _check_extra(extra: dict, path: Path) -> None:
    """Refuse the entries of ``extra`` the library reads back when they do not hold what it wrote."""
    temperature = extra.get("temperature", 1.0)
    if not (_is_finite_real(temperature) and temperature > 0):
        raise CheckpointError(
            f"{path}: extra['temperature'] is {_described(temperature)}, not a finite number > 0"
        )
    if "best_threshold" in extra:
        _check_threshold(extra["best_threshold"], path, name="extra['best_threshold']")
    args = extra.get("args", {})
    if not _is_plain_dict(args):
        raise CheckpointError(
            f"{path}: extra['args'] is {_described(args)}, not a dict of the run's arguments"
        )
    features = args.get("features")
    if not (features is None or isinstance(features, str)):
        raise CheckpointError(f"{path}: extra['args']['features'] is {_described(features)}, not a tag")
    world_size = extra.get("world_size", 1)
    if not (_is_count(world_size) and world_size >= 1):
        raise CheckpointError(f"{path}: extra['world_size'] is {_described(world_size)}, not an int >= 1")


def _check_finite(payload: dict, path: Path) -> None:
    """Refuse non-finite weights or optimiser state, naming the first tensors that hold them."""
    for field, what in (("model", "weights"), ("optimizer", "optimiser state")):
        bad = non_finite_tensors(payload[field])
        if bad:
            more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
            raise CheckpointError(
                f"{path}: non-finite {what} (NaN or inf) in {', '.join(bad[:5])}{more}; refused (the run "
                "that wrote it diverged or the file was edited: use an earlier checkpoint)"
            )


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
    return float(load_checkpoint(path)["extra"].get("temperature", 1.0))  # checked by load_checkpoint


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
    """Read a checkpoint written by :func:`save_checkpoint`, checked before anything uses it.

    Raises:
        FileNotFoundError: no such file (names it).
        CheckpointError: the file is empty, not a torch.save archive, truncated or holds pickled objects;
            it lacks a checkpoint's fields or one holds the wrong type; a weight or optimiser state is
            non-finite (named); η is outside [0, 1]. Each names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    payload = load_tensors(path, CheckpointError, what="checkpoint")  # weights_only: a pickle is refused
    _check_fields(payload, path)
    _check_threshold(payload["threshold"], path)
    _check_finite(payload, path)
    return payload


def stored_config(payload: dict[str, Any], path: str | os.PathLike) -> RiskWorldConfig:
    """The config a loaded checkpoint stores (a ``CheckpointError`` naming ``path`` when it is invalid)."""
    try:
        return RiskWorldConfig.from_dict(payload["config"])
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path}: invalid stored config ({error})") from error


def load_weights(model: torch.nn.Module, payload: dict[str, Any], path: str | os.PathLike) -> torch.nn.Module:
    """Load a checkpoint's weights into ``model``; returns it.

    Raises:
        CheckpointError: the weights do not fit ``model`` (each disagreement on a line, the file named).
    """
    weights = payload["model"]
    mismatches = model.shape_mismatches(weights)
    if mismatches:
        more = f" (and {len(mismatches) - 3} more)" if len(mismatches) > 3 else ""
        raise CheckpointError(
            f"{path}: the stored config does not fit the stored weights: {'; '.join(mismatches[:3])}{more}"
        )
    try:
        model.load_state_dict(weights)
    except RuntimeError as error:
        reason = " ".join(str(error).split())  # torch's message spans lines
        raise CheckpointError(f"{path}: weights do not match the stored config ({reason})") from error
    return model


def _check_model_size(cfg: RiskWorldConfig, weights: dict[str, torch.Tensor], path: Path) -> None:
    """Refuse a config whose model holds more values than the stored weights, before it is allocated.

    The model is built on the meta device (shapes, no memory): a config edited to huge widths is refused
    here, and the model built next is never larger than the weights the file already held.
    """
    with torch.device("meta"):
        skeleton = make_riskworld(cfg)
    shapes = {name: tuple(tensor.shape) for name, tensor in skeleton.state_dict().items()}
    needed = sum(math.prod(shape) for shape in shapes.values())
    held = sum(tensor.numel() for tensor in weights.values())
    if needed > held:
        lines = [
            f"{name}: {list(weights[name].shape)} in the weights, {list(shape)} in this model"
            for name, shape in shapes.items()
            if name in weights and tuple(weights[name].shape) != shape
        ][:3]
        raise CheckpointError(
            f"{path}: the stored config does not fit the stored weights: it builds a model of {needed} "
            f"values, the weights hold {held}{''.join('; ' + line for line in lines)}"
        )


def model_from_checkpoint(path: str | os.PathLike) -> tuple[torch.nn.Module, RiskWorldConfig, float]:
    """Rebuild the model of a checkpoint: ``(model in eval mode, config, threshold η)``.

    Raises:
        FileNotFoundError, CheckpointError: see :func:`load_checkpoint`; also an invalid stored config, or
            one that does not build the stored weights (refused before a larger model is allocated).
    """
    path = Path(path)
    payload = load_checkpoint(path)
    cfg = stored_config(payload, path)
    _check_model_size(cfg, payload["model"], path)
    model = load_weights(make_riskworld(cfg), payload, path)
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
