"""Deprecated alias of :mod:`torchrl_riskworld.data.clip_format` (the on-disk format of one clip).

Kept for one release: import from ``torchrl_riskworld.data.clip_format`` instead.
"""

import warnings

from torchrl_riskworld.data.clip_format import (
    ANNOTATION_FILE,
    CLIP_SCHEMA,
    CLIPS_DIR,
    DIGEST_SKIP,
    FLOAT_LIMIT,
    FRAMES_FILE,
    OPTIONAL_CLIP_KEYS,
    REQUIRED_CLIP_KEYS,
    SPLIT_FILE,
    SPLITS,
    TEST_SPLITS,
    ClipAnnotation,
    CorruptClipError,
    clip_from_rows,
    find_clips,
    has_frames,
    load_annotation,
    load_clip,
    load_frames,
    read_split_file,
    save_clip,
    validate_clip,
)

__all__ = [
    "ANNOTATION_FILE",
    "CLIPS_DIR",
    "CLIP_SCHEMA",
    "DIGEST_SKIP",
    "FLOAT_LIMIT",
    "FRAMES_FILE",
    "OPTIONAL_CLIP_KEYS",
    "REQUIRED_CLIP_KEYS",
    "SPLITS",
    "SPLIT_FILE",
    "TEST_SPLITS",
    "ClipAnnotation",
    "CorruptClipError",
    "clip_from_rows",
    "find_clips",
    "has_frames",
    "load_annotation",
    "load_clip",
    "load_frames",
    "read_split_file",
    "save_clip",
    "validate_clip",
]

warnings.warn(
    "torchrl_riskworld.data.clip is deprecated: import from torchrl_riskworld.data.clip_format",
    DeprecationWarning,
    stacklevel=2,
)
