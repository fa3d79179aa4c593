"""Reading data files without running code: no byte of a file the library reads reaches an unpickler.

Every reader goes through :func:`load_memmap` (after :func:`check_memmap_tree`: plain tensors under a
schema's keys), :func:`load_tensors` (``torch.load(weights_only=True)``) or :func:`load_array`
(``np.load(allow_pickle=False)``); each takes the caller's error class and names the file. Why and what is
refused: ``docs/data.md``, "Safe loading".
"""

from __future__ import annotations

import inspect
import json
import math
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

__all__ = [
    "MEMMAP_DTYPES",
    "NestedKey",
    "as_key",
    "check_memmap_tree",
    "load_array",
    "load_memmap",
    "load_tensors",
]

NestedKey = tuple[str, ...]
#: The dtypes a clip's memory-mapped tensors may have, by the name tensordict stores.
MEMMAP_DTYPES: dict[str, torch.dtype] = {
    str(dtype): dtype
    for dtype in (
        torch.bool,
        torch.uint8,
        torch.int8,
        torch.int16,
        torch.int32,
        torch.int64,
        torch.float16,
        torch.bfloat16,
        torch.float32,
        torch.float64,
    )
}
_RESERVED = {"shape", "device", "_type", "_format_version", "_class"}  # tensordict's own metadata fields
_TENSORDICT_CLASS = {"_class": "tensordict:TensorDict", "_type": str(TensorDict)}  # how meta.json names it
_PICKLE_FILES = ("other.pickle",)  # where tensordict keeps pickled non-tensor leaves
_META = "meta.json"


def as_key(key: str | NestedKey) -> NestedKey:
    """A key as a tuple (``"frame"`` -> ``("frame",)``)."""
    return (key,) if isinstance(key, str) else tuple(key)


def check_memmap_tree(
    directory: str | Path, schema: Collection[str | NestedKey], error: type[Exception]
) -> None:
    """Raise ``error`` unless the memmap under ``directory`` holds plain tensors of ``schema`` only.

    Every ``meta.json`` the load would read is checked: a plain ``TensorDict`` (no tensorclass,
    no non-tensor leaf, no ``other.pickle``), every entry a tensor of a known dtype whose file holds
    at least the bytes its shape needs (tensordict zero-extends a truncated file) or a sub-TensorDict
    on the way to a schema key, and every tensor's key in ``schema``. Keys the schema lacks but the
    clip does not (a clip with fewer keys) are the caller's to check.
    """
    allowed = {as_key(key) for key in schema}
    branches = {key[:i] for key in allowed for i in range(1, len(key))}
    pending: list[tuple[NestedKey, Path]] = [((), Path(directory))]
    while pending:
        prefix, folder = pending.pop()
        meta_path = folder / _META
        for name, info in _read_meta(meta_path, error).items():
            key = prefix + (name,)
            if name in _RESERVED:
                continue
            if key in allowed and _is_tensor_entry(info):
                _check_tensor_file(folder / f"{name}.memmap", info, meta_path, key, error)
            elif key in branches and info == {"type": "TensorDict"}:
                pending.append((key, folder / name))
            elif key in allowed or key in branches:
                raise error(f"{meta_path}: key {key!r} is not stored as a plain tensor ({info!r}); refused")
            else:
                raise error(
                    f"{meta_path}: key {key!r} is not in the schema (expected only {sorted(allowed)}); "
                    "refused"
                )


def _read_meta(path: Path, error: type[Exception]) -> dict[str, Any]:
    if not path.is_file():
        raise error(f"{path}: missing (not a memory-mapped TensorDict written by this library?)")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise error(f"{path}: unreadable ({err})") from err
    if not isinstance(meta, dict):
        raise error(f"{path}: not a TensorDict's metadata (a JSON {type(meta).__name__})")
    stored = {name: meta[name] for name in _TENSORDICT_CLASS if name in meta}
    if not stored or any(value != _TENSORDICT_CLASS[name] for name, value in stored.items()):
        raise error(
            f"{path}: stores {stored}, not a plain TensorDict (non-tensor data may be pickled); refused"
        )
    for name in _PICKLE_FILES:
        if (path.parent / name).exists():
            raise error(
                f"{path.parent / name}: a pickled non-tensor leaf; refused (data files hold tensors only)"
            )
    return meta


def _is_tensor_entry(info: object) -> bool:
    return (
        isinstance(info, dict)
        and info.get("dtype") in MEMMAP_DTYPES
        and isinstance(info.get("shape"), list)
        and all(isinstance(size, int) and not isinstance(size, bool) and size >= 0 for size in info["shape"])
        and not info.get("is_nested", False)
    )


def _check_tensor_file(
    path: Path, info: dict, meta_path: Path, key: NestedKey, error: type[Exception]
) -> None:
    if not path.is_file():
        raise error(f"{path}: missing (key {key!r} of {meta_path})")
    needed = math.prod(info["shape"]) * MEMMAP_DTYPES[info["dtype"]].itemsize
    if path.stat().st_size < needed:
        raise error(f"{path}: truncated ({path.stat().st_size} bytes, expected {needed})")


def load_memmap(
    directory: str | Path, schema: Collection[str | NestedKey], error: type[Exception]
) -> TensorDict:
    """``TensorDict.load_memmap(directory)`` after :func:`check_memmap_tree`, never unpickling."""
    check_memmap_tree(directory, schema, error)
    safe = (
        {"allow_pickle": False}
        if "allow_pickle" in inspect.signature(TensorDict.load_memmap).parameters
        else {}
    )
    try:
        return TensorDict.load_memmap(directory, **safe)
    except Exception as err:  # tensordict raises several types for damaged files
        raise error(f"{directory}: unreadable memory map ({type(err).__name__}: {err})") from err


def load_tensors(path: str | Path, error: type[Exception], what: str = "file") -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; anything else than tensors and plain containers is
    refused.

    Raises:
        FileNotFoundError: no such file. ``error``: a refused or unreadable file (both named).
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such {what}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 -- an unpickling refusal, a truncated or a damaged file
        refused = "Weights only load failed" in str(err)
        reason = "holds pickled objects that are not tensors; refused" if refused else "unreadable"
        raise error(f"{path}: {what} {reason} ({type(err).__name__}: {str(err).splitlines()[0]})") from err


def load_array(path: str | Path, error: type[Exception], member: str | None = None) -> np.ndarray:
    """``np.load(path, allow_pickle=False)``: a ``.npy`` array, or ``member`` of an ``.npz`` archive.

    An object array (stored as a pickle) is refused; a damaged file is unreadable. Both raise ``error``.
    """
    try:
        if member is None:
            return np.load(path, allow_pickle=False)
        with np.load(path, allow_pickle=False) as archive:
            return archive[member]
    except Exception as err:  # noqa: BLE001 -- zipfile, format and value errors of a damaged file
        refused = isinstance(err, ValueError) and "allow_pickle" in str(err)
        reason = "holds a pickled (object) array; refused" if refused else "unreadable"
        raise error(f"{path}: {reason} ({type(err).__name__}: {err})") from err
