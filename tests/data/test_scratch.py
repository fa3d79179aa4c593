"""Scratch folders: the owner's pid in the name, removed when it exits, swept when it was killed."""

import os
import signal
import subprocess
import sys
import tempfile

import pytest

from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.scratch import PREFIX, make_scratch_dir, release, sweep_orphans
from torchrl_riskworld.testing import make_dummy_dataset

# A process that makes a scratch folder in ROOT, prints it, then exits (or waits to be killed).
MAKE = (
    "from torchrl_riskworld.data.scratch import make_scratch_dir; "
    "print(make_scratch_dir(directory={root!r}), flush=True)"
)


def _child(root, *, wait: bool) -> subprocess.Popen:
    code = MAKE.format(root=str(root)) + ("; import time; time.sleep(60)" if wait else "")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)


def test_a_folder_carries_its_owners_pid_and_goes_when_the_owner_exits(tmp_path):
    child = _child(tmp_path, wait=False)
    folder = child.stdout.readline().strip()
    assert child.wait(timeout=30) == 0
    assert os.path.basename(folder).startswith(f"{PREFIX}-{child.pid}-")
    assert not os.path.exists(folder) and list(tmp_path.iterdir()) == []


def test_a_killed_owners_folder_is_swept_by_the_next_one_and_a_live_ones_is_not(tmp_path):
    child = _child(tmp_path, wait=True)
    try:
        folder = child.stdout.readline().strip()
        (tmp_path / os.path.basename(folder) / "frame.memmap").write_bytes(b"\0" * 64)
        assert sweep_orphans(directory=tmp_path) == [] and os.path.isdir(folder)  # its owner lives
    finally:
        child.send_signal(signal.SIGKILL)  # as the OOM killer would: no exit handler runs
        child.wait(timeout=30)
    assert os.path.isdir(folder)  # left behind ...
    mine = make_scratch_dir(directory=tmp_path)  # ... until the next scratch folder is made
    assert [p.name for p in tmp_path.iterdir()] == [mine.name]
    release(mine)


def test_folders_that_are_not_scratch_folders_of_a_gone_process_are_left(tmp_path):
    older = tmp_path / f"{PREFIX}-abcd1234"  # made before folders carried an owner lock: unknown owner
    older.mkdir()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / ".owner").write_text("1\n")  # unlocked, but reached only through a link
    (tmp_path / f"{PREFIX}-1-link").symlink_to(elsewhere, target_is_directory=True)
    assert sweep_orphans(directory=tmp_path) == []
    assert older.is_dir() and (elsewhere / ".owner").is_file()


def test_release_refuses_a_folder_it_did_not_make(tmp_path):
    with pytest.raises(ValueError, match="not a scratch folder of this process"):
        release(tmp_path)


def test_a_datasets_memory_maps_live_in_a_scratch_folder_of_this_process(tmp_path, monkeypatch):
    data = make_dummy_dataset(tmp_path / "data", num_frames=12)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    dataset = ClipDataset.from_directory(
        data, "train", history_len=2, horizon=2, max_objects=4, curve_decay=20.0, progress=False
    )
    assert dataset.scratch_dir.parent == tmp_path / "tmp"
    assert dataset.scratch_dir.name.startswith(f"{PREFIX}-{os.getpid()}-")
    assert (dataset.scratch_dir / ".owner").is_file()
