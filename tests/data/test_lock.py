"""The writer lock (data.lock): an OS lock that dies with its holder, and a record that names the holder."""

import json
import os
import signal
import subprocess
import sys

import pytest

from torchrl_riskworld.cli import refuse_existing
from torchrl_riskworld.data.lock import (
    HOLDER_SUFFIX,
    WRITER_LOCK,
    DirectoryLock,
    LockHeld,
    is_lock_file,
    shard_lock,
    writing_into,
)

# Another process holding the lock: filelock alone (importing the package would take seconds), no record.
_HOLDER = (
    "import filelock, sys, time; lock = filelock.FileLock(sys.argv[1]); lock.acquire(); "
    "print('held', flush=True); time.sleep(60)"
)


def test_the_holder_is_named_and_its_record_goes_with_it(tmp_path):
    out = tmp_path / "run"
    with DirectoryLock(out) as lock:
        record = json.loads((out / (WRITER_LOCK + HOLDER_SUFFIX)).read_text())
        assert record["pid"] == os.getpid() and record["command"] and record["started"]
        with pytest.raises(LockHeld) as refused:
            DirectoryLock(out).acquire()
        message = str(refused.value)
        assert f"pid {os.getpid()}, command {record['command']!r}" in message and str(lock.path) in message
    assert not lock.holder_path.exists()
    with DirectoryLock(out):  # free again
        pass


def test_a_killed_holders_lock_blocks_nothing(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    # A record left by an earlier holder that was killed: it names a process that holds nothing.
    (out / (WRITER_LOCK + HOLDER_SUFFIX)).write_text(json.dumps({"pid": 999999, "command": "old"}))
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out / WRITER_LOCK)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline() == b"held\n"
        with pytest.raises(LockHeld, match="another run is writing here"):
            with writing_into(out):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with writing_into(out) as lock:  # the kernel dropped the killed holder's lock: nothing to take over
        assert json.loads(lock.holder_path.read_text())["pid"] == os.getpid()


def test_nested_writers_of_one_process_share_the_lock(tmp_path):
    with writing_into(tmp_path) as outer, writing_into(tmp_path / ".") as inner:
        assert inner is outer
        with pytest.raises(LockHeld):
            DirectoryLock(tmp_path).acquire()
    with DirectoryLock(tmp_path):  # released once, by the outermost
        pass
    with writing_into(None) as nothing:  # a command told to write nothing takes no lock
        assert nothing is None
    (tmp_path / "file").write_text("")
    with writing_into(tmp_path / "file") as nothing:  # nor one whose --out is a file: it refuses that itself
        assert nothing is None


def test_a_run_that_writes_nothing_leaves_no_folder_behind(tmp_path):
    with pytest.raises(ValueError), writing_into(tmp_path / "runs" / "new"):
        raise ValueError("a bad option, found after the lock")
    assert list(tmp_path.iterdir()) == []
    with writing_into(tmp_path / "kept"):
        (tmp_path / "kept" / "best.pt").write_bytes(b"weights")
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == [WRITER_LOCK, "best.pt"]


def test_lock_files_are_not_results(tmp_path):
    with writing_into(tmp_path):
        refuse_existing(tmp_path, force=False)  # only the lock: as empty as before
        (tmp_path / "metrics.json").write_text("{}")
        with pytest.raises(FileExistsError, match="is not empty"):
            refuse_existing(tmp_path, force=False)
    assert is_lock_file(tmp_path / shard_lock(1, 2)) and not is_lock_file(tmp_path / "metrics.json")


def test_a_shard_runs_beside_shards_but_not_beside_a_writer(tmp_path):
    with DirectoryLock(tmp_path, shard_lock(1, 2), excludes=(WRITER_LOCK,)):
        with DirectoryLock(tmp_path, shard_lock(2, 2), excludes=(WRITER_LOCK,)):
            with pytest.raises(LockHeld, match=shard_lock(1, 2)):
                DirectoryLock(tmp_path).acquire()
    with DirectoryLock(tmp_path), pytest.raises(LockHeld, match=WRITER_LOCK):
        DirectoryLock(tmp_path, shard_lock(1, 2), excludes=(WRITER_LOCK,)).acquire()
