"""Bounded JSON reading: a hostile or broken JSON file is one error naming the file, never a traceback.

:func:`read_json` is the one way the library reads a JSON file. Before parsing it bounds the file's size
(:data:`MAX_JSON_BYTES`) and its nesting depth (:data:`MAX_JSON_DEPTH`, counted on the raw bytes, so that
the parser never recurses towards Python's recursion limit); while parsing it refuses an integer outside
the 64-bit range the library stores integers in and a number too large for a float. Every such problem,
like invalid JSON or bytes that are not UTF-8, raises the caller's error class (a ``ValueError`` subclass:
``CorruptClipError``, ``ExportError``, ...) with the file's name first. The bounds: ``docs/data.md``,
"Reading JSON".

Examples:
    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     path = os.path.join(tmp, "deep.json")
    ...     with open(path, "w") as f:
    ...         _ = f.write("[" * 5000 + "]" * 5000)
    ...     try:
    ...         read_json(path)
    ...     except JSONFileError as err:
    ...         print(str(err).removeprefix(path))
    : nested 5000 levels deep, more than the 64 a JSON file may be
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "INT64_MAX",
    "INT64_MIN",
    "MAX_JSON_BYTES",
    "MAX_JSON_DEPTH",
    "JSONFileError",
    "nesting_depth",
    "read_json",
]

#: The largest JSON file :func:`read_json` reads [bytes] (256 MiB); Python holds a parsed file in several
#: times its size. Pass ``max_bytes`` to read a larger one.
MAX_JSON_BYTES = 256 * 1024 * 1024
#: The deepest nesting of arrays and objects :func:`read_json` accepts; the library's files nest at most 6
#: levels (a RiskBench record, an annotation's ``extra``).
MAX_JSON_DEPTH = 64
#: The range of a JSON integer: the library stores integers (frames, ids, sizes, seeds) as int64.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1

_NOT_STRUCTURE = bytes(set(range(256)) - set(b'[]{}"'))  # every byte but brackets and quotes
_INT_DIGITS = len(str(INT64_MAX))  # more digits than this is out of range without converting


class JSONFileError(ValueError):
    """A JSON file the library cannot read: not UTF-8, not JSON, too large, nested too deeply or holding a
    number outside the bounds; the message names the file."""


class _Refused(ValueError):
    # A number the parser's hooks refuse; turned into the caller's error, with the file's name, below.
    pass


def nesting_depth(data: bytes) -> int:
    """The deepest nesting of ``[`` and ``{`` in JSON text, brackets inside strings not counted.

    Vectorised (a 50 MB file in a fraction of a second): escaped backslashes and quotes are dropped, then a
    bracket counts when an even number of quotes precedes it. An upper bound for malformed text, which the
    parser refuses anyway.

    Examples:
        >>> nesting_depth(b'{"a": [1, {"b": "[[["}]}'), nesting_depth(b"3")
        (3, 0)
    """
    # In a JSON string a backslash starts a two-character escape: drop the escaped backslashes first, then
    # the escaped quotes, so that every quote left opens or closes a string.
    kept = data.replace(b"\\\\", b"").replace(b'\\"', b"").translate(None, _NOT_STRUCTURE)
    chars = np.frombuffer(kept, dtype=np.uint8)
    quotes = chars == ord('"')
    outside = ~quotes & (np.cumsum(quotes) % 2 == 0)
    brackets = chars[outside]
    if brackets.size == 0:
        return 0
    steps = np.where((brackets == ord("[")) | (brackets == ord("{")), 1, -1)
    return int(np.cumsum(steps).max(initial=0))


def _shown(text: str) -> str:
    return text if len(text) <= 40 else f"{text[:20]}... ({len(text)} characters)"


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > _INT_DIGITS:  # refused before int() converts thousands of digits
        raise _Refused(f"the integer {_shown(text)} is outside the 64-bit range")
    value = int(text)
    if not INT64_MIN <= value <= INT64_MAX:
        raise _Refused(f"the integer {value} is outside the 64-bit range [{INT64_MIN}, {INT64_MAX}]")
    return value


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # a literal number, e.g. 1e999 or 5,000 digits with a point
        raise _Refused(f"the number {_shown(text)} is too large for a float")
    return value


def read_json(
    path: str | os.PathLike,
    *,
    error: type[Exception] = JSONFileError,
    max_bytes: int = MAX_JSON_BYTES,
    max_depth: int = MAX_JSON_DEPTH,
    object_pairs_hook: Callable[[list[tuple[str, Any]]], Any] | None = None,
) -> Any:
    """The parsed content of the JSON file ``path``, read within the bounds.

    Args:
        path: the file.
        error: the class raised for a file that is no readable JSON within the bounds; the message is
            ``"{path}: {what is wrong}"``. A ``ValueError`` subclass, so that the commands report it as a
            user error.
        max_bytes: the largest file read [bytes].
        max_depth: the deepest nesting of arrays and objects.
        object_pairs_hook: as :func:`json.load`'s (a reader that sees repeated keys).

    Raises:
        FileNotFoundError, OSError: the file cannot be opened (as :func:`open` raises them).
        error: the file is larger than ``max_bytes``, not UTF-8, not JSON, nested deeper than ``max_depth``,
            or holds an integer outside [:data:`INT64_MIN`, :data:`INT64_MAX`] or a number beyond a float.
    """
    path = Path(path)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size > max_bytes:
            raise error(f"{path}: {size} bytes, more than the {max_bytes} a JSON file may hold")
        data = f.read(size + 1)  # one byte more than stat says tells a file that grows meanwhile
    if len(data) > size:
        raise error(f"{path}: grew while being read (from {size} bytes); read it again once it is written")
    depth = nesting_depth(data)
    if depth > max_depth:
        raise error(f"{path}: nested {depth} levels deep, more than the {max_depth} a JSON file may be")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{path}: not UTF-8 text ({err})") from err
    try:
        return json.loads(
            text, parse_int=_parse_int, parse_float=_parse_float, object_pairs_hook=object_pairs_hook
        )
    except _Refused as err:
        raise error(f"{path}: {err}") from None
    except ValueError as err:  # json.JSONDecodeError is one
        raise error(f"{path}: not valid JSON ({err})") from err
