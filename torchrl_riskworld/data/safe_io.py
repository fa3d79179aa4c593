"""Reading data files without running code: no byte of a file the library reads reaches an unpickler.

Every reader goes through :func:`load_memmap` (after :func:`check_memmap_tree`: plain tensors under a
schema's keys), :func:`load_tensors` (``torch.load(weights_only=True)``) or :func:`load_array`
(``np.load(allow_pickle=False)``); each takes the caller's error class and names the file. Why and what is
refused: ``docs/data.md``, "Safe loading".
"""

from __future__ import annotations

import inspect
import math
import zipfile
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_riskworld.data.json_io import read_json

__all__ = [
    "MEMMAP_DTYPES",
    "NestedKey",
    "as_key",
    "check_memmap_tree",
    "check_torch_archive",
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
_WEIGHTS_ONLY_DETAIL = "WeightsUnpickler error:"  # where torch.load's weights-only refusal says what it met
_ZIP_MAGIC = b"PK\x03\x04"  # a zip archive's first local file header: torch.save's format since 1.6
#: The first bytes of the legacy torch.save format: the pickle (protocol 2) of its magic number.
_LEGACY_TORCH_MAGIC = b"\x80\x02\x8a\nl\xfc\x9cF\xf9 j\xa8P\x19"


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
    meta = read_json(path, error=error)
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
    """``torch.load(path, weights_only=True)`` on the CPU, of the zip archive ``torch.save`` writes;
    anything else than tensors and plain containers is refused.

    Before ``torch.load`` allocates anything, the file must be that archive with every record stored
    uncompressed inside the file's own bytes (:func:`check_torch_archive`), so that no size a file
    declares makes the load allocate more than the file holds.

    Raises:
        FileNotFoundError: no such file. ``error``: an empty, foreign, truncated or refused file (named,
        with what is wrong).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such {what}")
    check_torch_archive(path, error, what)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 -- an unpickling refusal or a damaged record
        if "Weights only load failed" in str(err):
            reason = "holds pickled objects that are not tensors; refused"
        else:
            reason = "is damaged (a record of its zip archive cannot be read)"
        raise error(f"{path}: {what} {reason} ({_first_line(err)})") from err


def check_torch_archive(path: str | Path, error: type[Exception], what: str = "file") -> None:
    """Raise ``error`` unless ``path`` is a complete zip archive of uncompressed records, as ``torch.save``
    writes.

    Refused, each with its own message: an empty file, a file that is no zip archive (random bytes, a
    text file), the legacy (pre-1.6) ``torch.save`` format (its stored sizes are allocated before they
    can be checked; the library never wrote it), a truncated archive (no central directory) and a record
    that is compressed or larger than the file.
    """
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as file:
        head = file.read(len(_LEGACY_TORCH_MAGIC))
    if size == 0:
        raise error(f"{path}: {what} is empty (0 bytes)")
    if head == _LEGACY_TORCH_MAGIC:
        raise error(
            f"{path}: {what} is in the legacy torch.save format (before PyTorch 1.6), whose stored sizes "
            "cannot be checked before they are allocated; refused (re-save it with torch.save)"
        )
    if not head.startswith(_ZIP_MAGIC):
        raise error(f"{path}: not a {what} (not the zip archive torch.save writes; first bytes {head[:8]!r})")
    try:
        with zipfile.ZipFile(path) as archive:
            records = archive.infolist()
    except (zipfile.BadZipFile, ValueError, OSError) as err:
        raise error(f"{path}: {what} is truncated or damaged (unreadable zip archive: {err})") from err
    for record in records:
        if record.compress_type != zipfile.ZIP_STORED or record.file_size != record.compress_size:
            raise error(
                f"{path}: {what} record {record.filename!r} is compressed; refused (torch.save stores "
                "its records uncompressed)"
            )
    stored = sum(record.file_size for record in records)
    if stored > size:
        raise error(f"{path}: {what} records declare {stored} bytes in a file of {size}; refused")


def _first_line(error: BaseException) -> str:
    """``Type: message`` of an exception on one line: the first non-empty line of its message, the
    specific one for torch's weights-only refusal (whose first lines are generic advice)."""
    text = str(error)
    text = text.split(_WEIGHTS_ONLY_DETAIL, 1)[-1]  # what torch's refusal found, after its generic advice
    lines = [line.strip() for line in text.splitlines() if line.strip()] or ["(no message)"]
    return f"{type(error).__name__}: {lines[0].split('. Please use')[0]}"  # not torch's allowlist advice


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
