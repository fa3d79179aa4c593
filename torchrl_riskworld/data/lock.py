"""One writer per directory: an OS file lock (``filelock``) on ``DIR/.writer.lock``, its holder named beside.

Every command that writes into an ``--out`` (``generate``, training, evaluation, analysis, calibration,
decision space, planning, forecasting, the RiskBench export) runs inside :func:`writing_into` (or
:func:`one_writer`, the same as a decorator); a second writer on the same directory stops with
:class:`LockHeld`, whose message names the holder's pid and command, instead of writing beside it.

The lock is ``fcntl.flock`` through :class:`filelock.FileLock`: the kernel drops it when its process
ends, however it ends (``kill -9`` included), so a lock is never stale and nothing has to be taken
over. The lock file itself stays (empty) after a run, which is harmless: a file nobody holds locks
nothing. Its holder writes ``{"pid", "host", "started", "command"}`` to ``DIR/.writer.lock.holder``
right after taking it (beside the lock, not in it: a waiting ``filelock`` may truncate the lock file
when it opens it) and removes that record when it lets go; a killed holder's record is replaced by the
next writer's. Names and patterns of these files: :data:`~torchrl_riskworld.cli.LOCK_FILE_PATTERNS`
(``refuse_existing`` does not count them as results).

Examples:
    >>> import tempfile
    >>> out = tempfile.mkdtemp()
    >>> with writing_into(out):
    ...     with writing_into(out):  # the same process again (one writer calling another): no-op
    ...         pass
    ...     try:
    ...         DirectoryLock(out).acquire()  # anyone else
    ...     except LockHeld as err:
    ...         print("refused:", "another run is writing here" in str(err))
    refused: True
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from filelock import FileLock, Timeout

from torchrl_riskworld.cli import LOCK_FILE_PATTERNS, prog_name
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.json_io import JSONFileError, read_json
from torchrl_riskworld.data.output_paths import UnsafePathError, refuse_links_inside

__all__ = [
    "HOLDER_SUFFIX",
    "SHARD_LOCKS",
    "WRITER_LOCK",
    "DirectoryLock",
    "LockHeld",
    "is_lock_file",
    "one_writer",
    "shard_lock",
    "writing_into",
]

#: The lock every writer of a directory takes (``generate`` unsharded, training, evaluation, ...).
WRITER_LOCK = ".writer.lock"
#: ``generate --shard I/N``'s own locks: shards run beside each other, never beside :data:`WRITER_LOCK`.
SHARD_LOCKS = ".generate-shard-*.lock"
#: The holder's record of lock file ``L`` is ``L + HOLDER_SUFFIX``.
HOLDER_SUFFIX = ".holder"

F = TypeVar("F", bound=Callable[..., Any])


class LockHeld(RuntimeError, OSError):
    """Another process holds the lock; the message names it (pid, command, start) and the lock file.

    An ``OSError``, so that a command reports it as a user error (one line, exit status 2).
    """


def is_lock_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a lock file or a holder's record: not a result (``cli.LOCK_FILE_PATTERNS``)."""
    return any(Path(path).match(pattern) for pattern in LOCK_FILE_PATTERNS)


def shard_lock(index: int, count: int) -> str:
    """The lock file name of shard ``index`` of ``count`` (matches :data:`SHARD_LOCKS`)."""
    return f".generate-shard-{index}-of-{count}.lock"


@dataclass
class DirectoryLock:
    """An exclusive, non-blocking lock file ``directory / name``; its holder's record beside it.

    A run that is refused or fails before it writes anything leaves no trace: when :meth:`release` finds
    nothing but lock files in a ``directory`` that :meth:`acquire` created, it removes them and the
    directories it created (the lock file first, while still held).

    Attributes:
        directory: the directory written to (created if missing).
        name: the lock file's name (default :data:`WRITER_LOCK`).
        excludes: glob patterns of other locks in ``directory`` that this one may not be held beside
            (an unsharded run and a shard of the same ``--out``); default: the shard locks. A lock that
            matches but nobody holds is ignored.
    """

    directory: Path
    name: str = WRITER_LOCK
    excludes: Collection[str] = (SHARD_LOCKS,)
    _lock: FileLock | None = field(default=None, init=False, repr=False)
    _created: list[Path] = field(default_factory=list, init=False, repr=False)  # deepest first

    @property
    def path(self) -> Path:
        return Path(self.directory) / self.name

    @property
    def holder_path(self) -> Path:
        return _holder_path(self.path)

    def acquire(self) -> None:
        """Take the lock at once (never wait) and write the holder's record.

        Raises:
            LockHeld: another process, or another :class:`DirectoryLock` of this one, holds this lock
                or an excluded one.
        """
        directory = Path(self.directory)
        created = [path for path in (directory, *directory.parents) if not path.exists()]
        directory.mkdir(parents=True, exist_ok=True)
        lock = FileLock(self.path)
        try:
            lock.acquire(blocking=False)
        except Timeout:
            raise LockHeld(_message(self.path)) from None
        self._lock, self._created = lock, created
        try:
            for pattern in self.excludes:
                for other in sorted(Path(self.directory).glob(pattern)):
                    if other != self.path and _held(other):
                        raise LockHeld(_message(other))
            write_json_atomic(self.holder_path, _record())
        except BaseException:
            self.release()
            raise

    def release(self) -> None:
        """Remove the holder's record and let go of the lock (nothing when not held)."""
        if self._lock is None:
            return
        lock, self._lock = self._lock, None
        created, self._created = self._created, []
        try:
            self.holder_path.unlink(missing_ok=True)
            if created and all(is_lock_file(entry) for entry in Path(self.directory).iterdir()):
                self.path.unlink(missing_ok=True)
            else:
                created = []
        finally:
            lock.release()
        for path in created:  # deepest first; one that holds something else (another run's) stays
            try:
                path.rmdir()
            except OSError:
                break

    def __enter__(self) -> DirectoryLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


# The writer locks this process holds, by resolved directory: [lock, depth].
_HELD: dict[Path, list] = {}
_HELD_GUARD = threading.Lock()


@contextlib.contextmanager
def writing_into(out: str | os.PathLike | None) -> Iterator[DirectoryLock | None]:
    """Hold ``out``'s :data:`WRITER_LOCK` for the block: the one way a command claims its ``--out``.

    Reentrant within a process: a writer that calls another writer on the same directory (a command and
    the library function it runs) holds the lock once. ``out=None`` (a command told to write nothing)
    takes no lock, nor does an ``out`` that is a file: nothing can be written into it, and the command
    refuses it in its own words.

    Raises:
        LockHeld: another process writes into ``out`` (or a shard of ``generate`` runs there).
        UnsafePathError: a symbolic link lies inside ``out`` (:func:`~torchrl_riskworld.data.output_paths.
            refuse_links_inside`); the lock is released.
    """
    if out is None or (Path(out).exists() and not Path(out).is_dir()):
        yield None
        return
    key = Path(out).resolve()
    with _HELD_GUARD:
        held = _HELD.get(key)
        if held is None:
            lock = DirectoryLock(Path(out))
            lock.acquire()
            try:
                refuse_links_inside(out)  # one rule for every writer: nothing lands where a link points
            except UnsafePathError:
                lock.release()
                raise
            held = _HELD[key] = [lock, 0]
        held[1] += 1
    try:
        yield held[0]
    finally:
        with _HELD_GUARD:
            held[1] -= 1
            if held[1] == 0:
                del _HELD[key]
                held[0].release()


def one_writer(out: str | Callable[..., str | os.PathLike | None] = "args.out") -> Callable[[F], F]:
    """Decorator: each call of the function runs inside :func:`writing_into` of the directory it writes into.

    Args:
        out: where the call writes: a parameter's name (``"out"``), a parameter's attribute
            (``"args.out"``, the default: a command's ``run(args)``), or a function of the call's arguments
            (by name) that returns the directory, or None for a call that takes no lock.

    Examples:
        >>> import tempfile
        >>> from types import SimpleNamespace
        >>> @one_writer()
        ... def run(args):
        ...     return (Path(args.out) / WRITER_LOCK).exists()
        >>> run(SimpleNamespace(out=tempfile.mkdtemp()))
        True
    """

    def decorate(run: F) -> F:
        signature = inspect.signature(run)

        def directory(bound: inspect.BoundArguments) -> str | os.PathLike | None:
            if callable(out):
                return out(**bound.arguments)
            name, _, attribute = out.partition(".")
            value = bound.arguments[name]
            return getattr(value, attribute) if attribute else value

        @functools.wraps(run)
        def locked(*args, **kwargs):
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            with writing_into(directory(bound)):
                return run(*args, **kwargs)

        return locked  # type: ignore[return-value]

    return decorate


# --- the holder's record -----------------------------------------------------------------------------


def _holder_path(lock_path: Path) -> Path:
    return lock_path.with_name(lock_path.name + HOLDER_SUFFIX)


def _record() -> dict:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": " ".join([prog_name(), *sys.argv[1:]]),
    }


def _held(path: Path) -> bool:
    # Whether someone holds lock file `path`: try it once, let go at once.
    probe = FileLock(path)
    try:
        probe.acquire(blocking=False)
    except Timeout:
        return True
    probe.release()
    return False


def _read_holder(lock_path: Path) -> dict | None:
    try:
        value = read_json(_holder_path(lock_path), max_bytes=64 * 1024)
    except (OSError, JSONFileError):
        return None
    return value if isinstance(value, dict) else None


def _message(lock_path: Path) -> str:
    holder = _read_holder(lock_path)
    if holder is None:  # between the holder's lock and its record, or a record someone removed
        who = "a process that has not written its record yet"
    else:
        host = holder.get("host")
        where = "" if host in (None, socket.gethostname()) else f" on host {host}"
        command, started = holder.get("command"), holder.get("started")
        who = f"pid {holder.get('pid')}{where}, command {command!r}, started {started}"
    return (
        f"{lock_path.parent}: another run is writing here ({who}; lock file {lock_path}); wait for it to "
        "end, stop it, or write elsewhere"
    )
