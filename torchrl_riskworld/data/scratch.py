"""Temporary folders a process owns: its pid in their name, removed when it exits, swept once it is gone.

A :class:`~torchrl_riskworld.data.clip_dataset.ClipDataset` keeps its frames in memory maps under a
temporary folder (``riskworld-clips-{pid}-XXXXXXXX`` in the system's temporary directory). The storage
removes it when it is collected, at exit and on SIGINT/SIGTERM; a process killed outright (``kill -9``,
the out-of-memory killer) cannot, so every new folder first sweeps the ones whose owner is gone.

The owner is known by an OS lock, not by its pid alone: the folder holds ``.owner``, which its process
keeps locked (``fcntl.flock``) while it lives; the kernel drops the lock however the process ends. A
folder whose ``.owner`` nobody holds is an orphan. A pid can be reused and is per pid namespace (a
container sharing ``/tmp``); the lock is neither, so a live process's folder is never taken for an
orphan. A folder without ``.owner`` (written before this rule, or one being created) is left alone.

Examples:
    >>> import os, tempfile
    >>> root = tempfile.mkdtemp()
    >>> folder = make_scratch_dir(directory=root)
    >>> folder.name.startswith(f"riskworld-clips-{os.getpid()}-"), sweep_orphans(directory=root)
    (True, [])
    >>> release(folder)  # else removed when the process exits
    >>> folder.exists()
    False
"""

from __future__ import annotations

import atexit
import fcntl
import os
import shutil
import tempfile
from pathlib import Path

__all__ = ["PREFIX", "make_scratch_dir", "release", "remove_owned", "sweep_orphans"]

#: How every scratch folder's name begins; the owner's pid and a random suffix follow.
PREFIX = "riskworld-clips"
_OWNER_FILE = ".owner"
#: The folders made here and still held: (descriptor that keeps the lock, pid of the process that made it).
#: A forked child inherits the table, not the duty to remove its parent's folders.
_owned: dict[Path, tuple[int, int]] = {}


def make_scratch_dir(prefix: str = PREFIX, directory: str | os.PathLike | None = None) -> Path:
    """A new folder ``{prefix}-{pid}-XXXXXXXX`` in ``directory`` (default: the system's temporary one).

    Sweeps the orphans of ``prefix`` first (:func:`sweep_orphans`); the folder is locked to this process
    and removed when it exits (:func:`remove_owned`, registered with :mod:`atexit`) or by :func:`release`.
    """
    _forget_removed()
    sweep_orphans(prefix, directory)
    folder = Path(tempfile.mkdtemp(prefix=f"{prefix}-{os.getpid()}-", dir=directory))
    # Locked under another name, then renamed: a sweeper never sees an unlocked .owner in a live folder.
    pending = folder / f"{_OWNER_FILE}.new"
    descriptor = os.open(pending, os.O_CREAT | os.O_WRONLY | os.O_CLOEXEC, 0o600)
    fcntl.flock(descriptor, fcntl.LOCK_EX)
    os.write(descriptor, f"{os.getpid()}\n".encode())
    os.replace(pending, folder / _OWNER_FILE)
    _owned[folder] = (descriptor, os.getpid())
    return folder


def sweep_orphans(prefix: str = PREFIX, directory: str | os.PathLike | None = None) -> list[Path]:
    """Remove the folders ``{prefix}-*`` in ``directory`` whose owner process is gone; returns them.

    Only real folders of this user with an ``.owner`` file that no process holds locked are removed;
    links, other users' folders and folders without ``.owner`` are left as they are.
    """
    root = Path(directory or tempfile.gettempdir())
    removed = []
    for folder in sorted(root.glob(f"{prefix}-*")):
        if folder in _owned or folder.is_symlink() or not folder.is_dir():
            continue
        if folder.lstat().st_uid != os.getuid() or not _orphaned(folder / _OWNER_FILE):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def _orphaned(owner: Path) -> bool:
    """Whether ``owner`` exists and no process holds its lock (taken and dropped again at once)."""
    try:
        descriptor = os.open(owner, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:  # none (an older folder, or one being made), or a link
        return False
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:  # held: its process lives
        return False
    else:
        fcntl.flock(descriptor, fcntl.LOCK_UN)
        return True
    finally:
        os.close(descriptor)


def release(folder: str | os.PathLike) -> None:
    """Remove a folder :func:`make_scratch_dir` made in this process, now, and let go of its lock."""
    folder = Path(folder)
    descriptor, pid = _owned.get(folder, (None, None))
    if pid != os.getpid():
        raise ValueError(f"{folder}: not a scratch folder of this process")
    shutil.rmtree(folder, ignore_errors=True)
    os.close(descriptor)
    del _owned[folder]


@atexit.register
def remove_owned() -> None:
    """Remove every folder this process made and still holds (at exit; a forked child leaves its parent's)."""
    for folder, (_, pid) in list(_owned.items()):
        if pid == os.getpid():
            release(folder)


def _forget_removed() -> None:
    """Let go of the locks of owned folders removed meanwhile (a collected storage removes its own)."""
    for folder, (descriptor, _) in list(_owned.items()):
        if not folder.exists():
            os.close(descriptor)
            del _owned[folder]
