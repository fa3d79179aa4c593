"""One writer per directory: a lock file naming the process that holds it, taken over once that process is
gone.

``generate`` holds ``DIR/.generate.lock`` (or one lock per shard) while it writes into ``DIR``; a
second run into the same ``DIR`` stops with :class:`LockHeld`, naming the pid, instead of
writing beside it.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

__all__ = ["DirectoryLock", "LockHeld", "pid_alive"]

_UNREADABLE_GRACE = 10.0  # [s] an unreadable lock younger than this may be one being written


class LockHeld(RuntimeError, OSError):
    """Another live process holds the lock; the message names it and the lock file."""


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine (a zombie, exited but not yet reaped, does not)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:  # no /proc (macOS) or gone meanwhile
        return True
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


@dataclass
class DirectoryLock:
    """A lock file ``directory / name`` created exclusively, holding ``{"pid", "host", "started",
    "command"}``.

    Attributes:
        directory: the directory written to (created if missing).
        name: the lock file's name.
        excludes: glob patterns of other locks in ``directory`` that this one may not run beside
            (an unsharded run and a shard of the same ``--out``); a stale one is ignored.
    """

    directory: Path
    name: str
    excludes: Collection[str] = ()

    @property
    def path(self) -> Path:
        return Path(self.directory) / self.name

    def acquire(self) -> None:
        """Take the lock, taking over one whose process is gone.

        Raises:
            LockHeld: a live process (or one on another host) holds this lock or an excluded one.
        """
        Path(self.directory).mkdir(parents=True, exist_ok=True)
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "command": " ".join(sys.argv),
        }
        for _ in range(5):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                self._take_over_if_stale(self.path)
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(record, f)
                f.flush()
                os.fsync(f.fileno())
            break
        else:
            raise LockHeld(f"{self.path}: could not take the lock (other runs keep taking it)")
        for pattern in self.excludes:
            for other in sorted(Path(self.directory).glob(pattern)):
                holder = self._holder(other) if other != self.path else None
                if holder is not None:
                    self.release()
                    raise LockHeld(self._message(other, holder))

    def release(self) -> None:
        """Remove the lock file if this process holds it."""
        holder = _read(self.path)
        if (
            holder is not None
            and holder.get("pid") == os.getpid()
            and holder.get("host") == socket.gethostname()
        ):
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> DirectoryLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _holder(self, path: Path) -> dict | None:
        # The live holder of a lock file, or None when it is gone (stale) or the file vanished.
        if not path.exists():
            return None
        holder = _read(path)
        if holder is None:
            try:
                young = time.time() - path.stat().st_mtime < _UNREADABLE_GRACE
            except FileNotFoundError:
                return None
            return {"pid": "?", "host": "?", "started": "just now"} if young else None
        if holder.get("host") != socket.gethostname():
            return holder  # another machine's process: cannot tell, so it holds
        pid = holder.get("pid")
        return holder if isinstance(pid, int) and pid_alive(pid) else None

    def _take_over_if_stale(self, path: Path) -> None:
        holder = self._holder(path)
        if holder is not None:
            raise LockHeld(self._message(path, holder))
        aside = path.with_name(f"{path.name}.stale-{os.getpid()}")
        seen = _read(path)
        try:
            os.replace(path, aside)
        except FileNotFoundError:  # another run took it over first
            return
        if _read(aside) != seen:  # moved a fresh lock taken meanwhile: put it back
            try:
                os.link(aside, path)
            except FileExistsError:
                pass
        aside.unlink(missing_ok=True)

    @staticmethod
    def _message(path: Path, holder: dict) -> str:
        where = "" if holder.get("host") in (socket.gethostname(), "?") else f" on host {holder.get('host')}"
        return (
            f"{path.parent}: another run is writing here (pid {holder.get('pid')}{where}, started "
            f"{holder.get('started')}, lock file {path}); wait for it to end or stop it. If no such run "
            f"exists any more, delete {path}"
        )


def _read(path: Path) -> dict | None:
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return value if isinstance(value, dict) else None
