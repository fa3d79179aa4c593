"""Per-file SHA-256 digests of a clip directory or a feature cache: a changed byte is named, never loaded.

:func:`write_digests` lists every file under a directory with its size and SHA-256 in
``digests.json`` (written with the data, before the directory is renamed into place);
:func:`verify_digests` recomputes them and raises, naming the file, when one differs, is missing,
has another size, or was added afterwards. Costs and the policy for data written before digests
existed are in docs/data.md ("Integrity").
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Collection
from pathlib import Path

from torchrl_riskworld.data.json_io import JSONFileError, read_json

__all__ = [
    "DIGEST_FILE",
    "DIGEST_VERSION",
    "MissingDigestsWarning",
    "file_sha256",
    "has_digests",
    "verify_digests",
    "write_digests",
]

DIGEST_FILE = "digests.json"
DIGEST_VERSION = 1
_CHUNK = 1 << 20  # bytes read at a time [B]
_HEX = re.compile(r"[0-9a-f]{64}")


class MissingDigestsWarning(UserWarning):
    """Data written before digests existed: loaded, but a changed byte cannot be detected."""


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes, as 64 hex digits."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _files(directory: Path, skip: Collection[str]) -> list[str]:
    # Every file below `directory` as a posix path relative to it, but the digest file and the
    # top-level entries in `skip` (a clip's `features/`, which carries its own digests).
    found = []
    for path in sorted(directory.rglob("*")):
        relative = path.relative_to(directory)
        if relative.parts[0] in skip or relative.as_posix() == DIGEST_FILE or path.is_dir():
            continue
        found.append(relative.as_posix())
    return found


def write_digests(directory: str | os.PathLike, skip: Collection[str] = ()) -> dict[str, dict]:
    """Write ``directory/digests.json``: ``{"version", "algorithm": "sha256", "files": {path: {"bytes",
    "sha256"}}}``.

    Paths are relative to ``directory`` (posix), sorted; the JSON is key-sorted, so equal files give
    a byte-identical digest file. Returns the ``files`` entry.
    """
    directory = Path(directory)
    files = {
        name: {"bytes": (directory / name).stat().st_size, "sha256": file_sha256(directory / name)}
        for name in _files(directory, skip)
    }
    text = json.dumps(
        {"algorithm": "sha256", "files": files, "version": DIGEST_VERSION}, indent=1, sort_keys=True
    )
    tmp = directory / f".{DIGEST_FILE}.tmp-{os.getpid()}"  # never a partial digest file under the final name
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, directory / DIGEST_FILE)
    finally:
        tmp.unlink(missing_ok=True)
    return files


def has_digests(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds a digest file (data written before digests has none)."""
    return (Path(directory) / DIGEST_FILE).is_file()


def _read_digests(path: Path, error: type[Exception]) -> dict[str, dict]:
    try:
        stored = read_json(path)
    except (OSError, JSONFileError) as err:
        raise error(f"{path}: unreadable digest file ({type(err).__name__}: {err})") from err
    files = stored.get("files") if isinstance(stored, dict) else None
    if (
        not isinstance(stored, dict)
        or stored.get("version") != DIGEST_VERSION
        or stored.get("algorithm") != "sha256"
        or not isinstance(files, dict)
    ):
        raise error(
            f"{path}: not a digest file of version {DIGEST_VERSION} "
            f"({{'version': {DIGEST_VERSION}, 'algorithm': 'sha256', 'files': {{...}}}})"
        )
    for name, entry in files.items():
        parts = Path(name).parts
        if Path(name).is_absolute() or ".." in parts or not parts:
            raise error(f"{path}: entry {name!r} is not a path inside {path.parent}")
        size = entry.get("bytes") if isinstance(entry, dict) else None
        sha = entry.get("sha256") if isinstance(entry, dict) else None
        if (
            not isinstance(size, int)
            or isinstance(size, bool)
            or size < 0
            or not isinstance(sha, str)
            or not _HEX.fullmatch(sha)
        ):
            raise error(
                f"{path}: entry {name!r} must be {{'bytes': int >= 0, 'sha256': 64 hex digits}}, got "
                f"{entry!r}"
            )
    return files


def verify_digests(directory: str | os.PathLike, error: type[Exception], skip: Collection[str] = ()) -> bool:
    """Check every file of ``directory`` against its ``digests.json``; False when there is none.

    Raises:
        error: a listed file is missing, has another size or another SHA-256, a file is not listed
            (added after the digests were written), or the digest file is unreadable. The message
            names the file.
    """
    directory = Path(directory)
    path = directory / DIGEST_FILE
    if not path.is_file():
        return False
    listed = _read_digests(path, error)
    for name, entry in sorted(listed.items()):
        target = directory / name
        if not target.is_file():
            raise error(f"{target}: missing (listed in {path})")
        size = target.stat().st_size
        if size != entry["bytes"]:
            what = "truncated" if size < entry["bytes"] else "longer than written"
            raise error(f"{target}: {what} ({size} bytes, {path.name} records {entry['bytes']})")
        actual = file_sha256(target)
        if actual != entry["sha256"]:
            raise error(
                f"{target}: content changed since it was written (sha256 {actual[:12]}…, "
                f"{path.name} records {entry['sha256'][:12]}…): a corrupt or edited file"
            )
    unlisted = [name for name in _files(directory, skip) if name not in listed]
    if unlisted:
        raise error(
            f"{directory / unlisted[0]}: not listed in {path} (added after the data was written)"
            + (f", and {len(unlisted) - 1} more file(s)" if len(unlisted) > 1 else "")
        )
    return True
