"""Atomic file writes: a reader sees the old file or the new one, never a partial one.

Every JSON the library writes (metadata, split, predictions, metrics) goes through here.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same directory and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: str | os.PathLike, value) -> None:
    """Write ``value`` as indented, key-sorted JSON (byte-identical for equal values), atomically."""
    write_text_atomic(path, json.dumps(value, indent=1, sort_keys=True))
