"""A clip's feature cache on disk, read back: where it lives, its metadata, its arrays, validated.

The caches are written by :mod:`torchrl_riskworld.data.features` (layout: ``docs/data.md``, "Cached
backbone features"). This reader sits below that command, so that :mod:`~torchrl_riskworld.data.clip_dataset`
and the data checks use it without importing the command.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from torchrl_riskworld.data.clip_format import CorruptClipError
from torchrl_riskworld.data.finite import non_finite_count
from torchrl_riskworld.data.integrity import DIGEST_FILE, MissingDigestsWarning, verify_digests
from torchrl_riskworld.data.json_io import read_json
from torchrl_riskworld.data.safe_io import load_array

FEATURES_DIR = "features"  # a clip's caches live in {clip}/features/{tag}/
CACHE_VERSION = 1
SCENE_FILE, OBJECTS_FILE, VISIBLE_FILE, META_FILE = "scene.npy", "objects.npy", "visible.npy", "meta.json"
DTYPES = {"float32": torch.float32, "float16": torch.float16}
TAG_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


class CorruptFeatureCacheError(CorruptClipError):
    """A feature cache on disk is unreadable, partial or does not match its clip; the message names the
    file."""


def check_tag(tag: str) -> str:
    """``tag`` if it is a plain directory name, else a ``ValueError`` saying what a tag may be."""
    if not isinstance(tag, str) or not TAG_PATTERN.fullmatch(tag):
        raise ValueError(
            f"a feature tag must be a plain directory name ([A-Za-z0-9._-], not starting with "
            f"'.' or '-'), got {tag!r}"
        )
    return tag


def feature_dir(clip_dir: str | os.PathLike, tag: str) -> Path:
    """``{clip_dir}/features/{tag}``: where the cache of backbone ``tag`` of a clip lives."""
    return Path(clip_dir) / FEATURES_DIR / check_tag(tag)


def has_features(clip_dir: str | os.PathLike, tag: str) -> bool:
    """Whether a clip has a (complete: ``meta.json`` is written last, by the rename) cache under ``tag``."""
    return (feature_dir(clip_dir, tag) / META_FILE).is_file()


def load_feature_meta(clip_dir: str | os.PathLike, tag: str) -> dict:
    """The validated ``meta.json`` of a clip's cache (the arrays are not read).

    Raises:
        FileNotFoundError: no cache under ``tag``. CorruptFeatureCacheError: unreadable metadata (names the
        file).
    """
    directory = feature_dir(clip_dir, tag)
    if not directory.is_dir():
        raise FileNotFoundError(
            f"{directory}: no feature cache {tag!r} for this clip; build it with "
            f"python -m torchrl_riskworld.data.features --data DATASET_DIR --backbone ..."
        )
    return read_feature_meta(directory)


def read_feature_meta(directory: Path) -> dict:
    """The validated ``meta.json`` of the cache directory ``directory`` (a ``CorruptFeatureCacheError`` naming
    it)."""
    path = directory / META_FILE
    if not path.is_file():
        raise CorruptFeatureCacheError(
            f"{path}: missing (a partial feature cache? delete {directory} and re-run)"
        )
    meta = read_json(path, error=CorruptFeatureCacheError)
    try:
        for name in ("version", "tag", "feature_dim", "history_len", "dtype", "num_frames", "num_slots"):
            meta[name]  # noqa: B018
    except (KeyError, TypeError) as err:
        raise CorruptFeatureCacheError(
            f"{path}: unreadable feature cache metadata ({type(err).__name__}: {err})"
        ) from err
    if meta["version"] != CACHE_VERSION or meta["dtype"] not in DTYPES:
        raise CorruptFeatureCacheError(
            f"{path}: version {meta['version']} / dtype {meta['dtype']!r} not supported "
            f"(expected version {CACHE_VERSION}, dtype in {sorted(DTYPES)})"
        )
    return meta


def load_features(
    clip_dir: str | os.PathLike,
    tag: str,
    *,
    num_frames: int | None = None,
    num_slots: int | None = None,
    verify: bool = True,
) -> tuple[Tensor, Tensor, Tensor, dict]:
    """Read and validate a clip's cache (into memory: one clip at a time).

    Args:
        clip_dir: the clip directory.
        tag: the cache's backbone tag.
        num_frames, num_slots: T and M the cache must have (the clip's), if given.
        verify: check every file against the cache's ``digests.json`` (one more read of the
            arrays); a cache written before digests loads with a ``MissingDigestsWarning``.

    Shapes:
        Returns (scene [T, D], objects [T, M, D], visible [T, M] bool, meta), scene and objects
        in the cache's dtype.

    Raises:
        FileNotFoundError: no cache under ``tag`` (names the directory and the command to build it).
        CorruptFeatureCacheError: a missing, truncated or inconsistent file, or one holding NaN or inf
            (checked whether or not the cache has digests; names it).
    """
    directory = feature_dir(clip_dir, tag)
    meta = load_feature_meta(clip_dir, tag)
    T, M, D = meta["num_frames"], meta["num_slots"], meta["feature_dim"]
    for name, value, expected in (("num_frames", T, num_frames), ("num_slots", M, num_slots)):
        if expected is not None and value != expected:
            raise CorruptFeatureCacheError(
                f"{directory / META_FILE}: {name} {value} does not match the clip's {expected}"
            )
    dtype = np.dtype(meta["dtype"])
    arrays = []
    for name, shape, array_dtype in (
        (SCENE_FILE, (T, D), dtype),
        (OBJECTS_FILE, (T, M, D), dtype),
        (VISIBLE_FILE, (T, M), np.dtype(bool)),
    ):
        path = directory / name
        if not path.is_file():
            raise CorruptFeatureCacheError(
                f"{path}: missing (a partial feature cache? delete {directory} and re-run)"
            )
        array = load_array(path, CorruptFeatureCacheError)  # a pickled (object) array is refused
        if array.shape != shape or array.dtype != array_dtype:
            raise CorruptFeatureCacheError(
                f"{path}: {array.dtype} {list(array.shape)}, expected {array_dtype} {list(shape)}"
            )
        arrays.append(torch.from_numpy(array))
    # After the shapes, so that a mis-shaped file is named as such; before anything uses the values.
    if verify and not verify_digests(directory, CorruptFeatureCacheError):
        warnings.warn(
            f"{Path(clip_dir).parent.parent.parent}: feature caches {tag!r} without {DIGEST_FILE} (cached "
            f"before caches carried digests): a changed byte cannot be detected; add them with "
            f"python -m torchrl_riskworld.data.generate --add-digests DATASET_DIR",
            MissingDigestsWarning,
            stacklevel=2,
        )
    # Always, digests or not: a digest proves the bytes unchanged since caching, not the values finite.
    for name, array in zip((SCENE_FILE, OBJECTS_FILE), arrays[:2], strict=True):
        bad = non_finite_count(array.numpy())
        if bad:
            raise CorruptFeatureCacheError(
                f"{directory / name}: {bad} of {array.numel()} values are not finite (NaN or inf); refused "
                f"(delete {directory} and re-cache the clip)"
            )
    scene, objects, visible = arrays
    return scene, objects, visible, meta
