"""Fault injection on the data side: bit flips, truncation, type swaps, mixing, concurrent runs, kills
mid-run.

Each test reproduces a finding of issue 16 that the code before it let through silently, with a
traceback or a hang; the slow ones run ``generate`` itself (one clip per type, ``--no-render``).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data import generation
from torchrl_riskworld.data.clip_format import CorruptClipError, find_clips, load_clip, save_clip
from torchrl_riskworld.data.dataset_check import check
from torchrl_riskworld.data.features import (
    CorruptFeatureCacheError,
    cache_clip_features,
    feature_dir,
    load_features,
)
from torchrl_riskworld.data.generate import main
from torchrl_riskworld.data.generation import OutDirRefused, generate
from torchrl_riskworld.data.integrity import DIGEST_FILE, MissingDigestsWarning
from torchrl_riskworld.data.lock import HOLDER_SUFFIX, WRITER_LOCK, DirectoryLock, LockHeld, shard_lock
from torchrl_riskworld.testing import make_dummy_clip, make_dummy_dataset

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--clips-per-type", "1", "--seed", "0", "--workers", "1", "--no-render", "--no-progress"]


@pytest.fixture
def dataset(tmp_path):
    return make_dummy_dataset(tmp_path / "data", per_split=1, num_frames=20, num_actors=3)


def _problems(root):
    # check(), less the one finding every dummy dataset has (its clips share the layout "dummy").
    return [problem for problem in check(root) if not problem.startswith("layout dummy is in several splits")]


def _victim(root):
    return sorted((root / "clips" / "interactive").iterdir())[0]


def _flip(path, offset=0, mask=0x01):
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))


def _edit_annotation(clip_dir, **fields):
    path = clip_dir / "annotation.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))


# --- integrity: digests ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "file, offset, mask",
    [("actors/xy.memmap", 4, 0x01), ("actors/present.memmap", 0, 0x01), ("ego_track/speed.memmap", 0, 0x01)],
)
def test_a_flipped_bit_is_detected_and_named(dataset, file, offset, mask):
    victim = _victim(dataset)
    _flip(victim / file, offset, mask)
    with pytest.raises(CorruptClipError, match=rf"{file}: content changed since it was written"):
        load_clip(victim)
    assert any(file in problem and str(victim) in problem for problem in check(dataset))
    assert main(["--check", str(dataset)]) == 1


def test_appended_bytes_and_planted_files_are_detected(dataset):
    victim = _victim(dataset)
    with open(victim / "actors" / "xy.memmap", "ab") as f:
        f.write(b"\0" * 8)
    with pytest.raises(CorruptClipError, match=r"xy.memmap: longer than written"):
        load_clip(victim)
    other = sorted((dataset / "clips" / "collision").iterdir())[0]
    (other / "notes.txt").write_text("hello")
    with pytest.raises(CorruptClipError, match=r"notes.txt: not listed in .*digests.json"):
        load_clip(other)


def test_a_flipped_bit_in_a_feature_cache_is_named(tmp_path):
    td, annotation = make_dummy_clip(num_frames=6, num_actors=2)
    td.set(keys.CLIP_RGB, torch.zeros(6, 8, 8, 3, dtype=torch.uint8))
    clip_dir = save_clip(tmp_path / "clips" / "interactive" / annotation.name, td, annotation)

    def extract(video, boxes):
        B, M = boxes.shape[:2]
        return torch.ones(B, 3), torch.ones(B, M, 3), torch.ones(B, M, dtype=torch.bool)

    cache_clip_features(clip_dir, extract, tag="t", history_len=2)
    load_clip(clip_dir)  # the cache does not count against the clip's own digests
    objects = feature_dir(clip_dir, "t") / "objects.npy"
    _flip(objects, objects.stat().st_size - 1, 0x10)
    with pytest.raises(CorruptFeatureCacheError, match=r"objects.npy: content changed"):
        load_features(clip_dir, "t")
    assert any("objects.npy: content changed" in problem for problem in check(tmp_path))


def test_data_without_digests_loads_with_a_warning_and_check_says_how_to_add_them(dataset):
    for path in dataset.glob(f"clips/*/*/{DIGEST_FILE}"):
        path.unlink()
    with pytest.warns(MissingDigestsWarning, match="--add-digests"):
        load_clip(_victim(dataset))
    problems = _problems(dataset)
    assert problems and all(
        "no digests.json" in problem and "--add-digests" in problem for problem in problems
    )
    assert main(["--add-digests", str(dataset)]) == 0
    assert _problems(dataset) == []
    _flip(_victim(dataset) / "ego_track" / "speed.memmap")
    assert any("speed.memmap: content changed" in problem for problem in check(dataset))


# --- values and types ----------------------------------------------------------------------------


def _set_value(clip_dir, relative, offset, payload: bytes):
    path = clip_dir / relative
    data = bytearray(path.read_bytes())
    data[offset : offset + len(payload)] = payload
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "relative, payload, message",
    [
        (
            "ego_track/speed.memmap",
            b"\x00\x00\xc0\x7f",
            r"'ego_track/speed' holds nan at index \[0\]",
        ),  # float32 NaN
        ("actors/xy.memmap", b"\x00\x00\x80\x7f", r"'actors/xy' holds inf"),
        (
            "actors/xy.memmap",
            b"\xff\xff\x7f\x7e",
            r"'actors/xy' holds .* \(values must be finite and within",
        ),  # 8.5e37
        ("actors/present.memmap", b"\x02", r"'actors/present' holds byte 2 at index \[0, 0\], not a bool"),
    ],
)
def test_old_clips_are_value_checked(dataset, relative, payload, message):
    # Without digests (an old dataset) the values themselves are checked.
    victim = _victim(dataset)
    (victim / DIGEST_FILE).unlink()
    _set_value(victim, relative, 0, payload)
    with pytest.warns(MissingDigestsWarning), pytest.raises(CorruptClipError, match=message):
        load_clip(victim)
    assert any(str(victim) in problem and relative.split(".")[0] in problem for problem in check(dataset))


@pytest.mark.parametrize(
    "fields, message",
    [
        (
            {"behavior_window": [5000, 6000], "event_interval": [5000, 6000]},
            r"not inside the clip's frames \[1, 20\]",
        ),
        ({"critical_frame": 2}, r"critical_frame 2 is not inside its behavior_window"),
    ],
)
def test_windows_and_critical_frames_are_checked(dataset, fields, message):
    victim = _victim(dataset)
    (victim / DIGEST_FILE).unlink()
    _edit_annotation(victim, **fields)
    with pytest.warns(MissingDigestsWarning), pytest.raises(CorruptClipError, match=message):
        load_clip(victim)
    assert any(str(victim) in problem for problem in check(dataset))


@pytest.mark.parametrize(
    "fields, message",
    [
        (
            {"critical_frame": "104"},
            r"field 'critical_frame' must be null or an integer frame, got '104' \(a string\)",
        ),
        (
            {"critical_frame": 10.0},
            r"field 'critical_frame' must be null or an integer frame, got 10.0 \(a number\)",
        ),
        (
            {"risk_actor_ids": 1},
            r"field 'risk_actor_ids' must be a list of integer actor ids, got 1 \(an integer\)",
        ),
        (
            {"risk_actor_ids": ["100"]},
            r"'risk_actor_ids' must be a list of integer actor ids, got \['100'\] \(a list of a string\)",
        ),
        ({"risk_actor_ids": [True]}, r"'risk_actor_ids' must be a list of integer actor ids"),
        (
            {"behavior_window": [3, "9"]},
            r"'behavior_window' must be null or \[start, end\], two integer frames",
        ),
        ({"extra": []}, r"field 'extra' must be a JSON object"),
    ],
)
def test_annotation_fields_of_the_wrong_type_are_named(dataset, fields, message):
    victim = _victim(dataset)
    _edit_annotation(victim, **fields)
    with pytest.raises(CorruptClipError, match=rf"annotation.json: invalid annotation: (field )?{message}"):
        load_clip(victim)
    problems = check(dataset)  # never a traceback
    assert any("annotation.json" in problem and list(fields)[0] in problem for problem in problems)
    assert main(["--check", str(dataset)]) == 1


def test_an_annotation_that_is_not_an_object_is_named(dataset):
    victim = _victim(dataset)
    (victim / "annotation.json").write_text("[1, 2]")
    with pytest.raises(
        CorruptClipError, match=r"an annotation is a JSON object, got \[1, 2\] \(a list of an integer\)"
    ):
        load_clip(victim)
    assert check(dataset)


@pytest.mark.parametrize(
    "content, message",
    [
        ({"clips": ["a", "b"]}, r"field 'clips' must be an object \{name: split\}, got \['a', 'b'\]"),
        (["clips"], r"must be a JSON object"),
        ({"clips": {"x": "training"}}, r"field 'clips': 'x' has split 'training'"),
    ],
)
def test_a_split_file_of_the_wrong_shape_is_named(dataset, content, message):
    (dataset / "split.json").write_text(json.dumps(content))
    with pytest.raises(CorruptClipError, match=rf"split.json: {message}"):
        find_clips(dataset, "train")
    assert any("split.json" in problem for problem in check(dataset))


def test_edited_metadata_is_reported(dataset):
    path = dataset / "GT_risk" / "interactive.json"
    risk = json.loads(path.read_text())
    name = sorted(risk)[0]
    path.write_text(json.dumps({**risk, name: ["7"]}))
    problems = check(dataset)
    assert any(
        str(path) in problem and "another value" in problem and name in problem for problem in problems
    )


def test_check_never_crashes(dataset):
    victim = _victim(dataset)
    (victim / "meta.json").write_text('{"shape": "x"')
    (dataset / "GT_risk" / "obstacle.json").write_text("[]")
    (dataset / "manifest.json").write_text('{"clips_per_type": "many"}')
    (dataset / "clips" / "collision" / "stray-file").write_text("x")
    problems = check(dataset)
    assert any("meta.json" in p for p in problems) and any("obstacle.json" in p for p in problems)
    assert any("manifest.json: unreadable manifest" in p for p in problems)
    assert any("stray-file: not a clip directory" in p for p in problems)


# --- generate: never overwrite or mix ------------------------------------------------------------


def _no_plan(monkeypatch):
    # generate without a single clip to make: the refusal, lock and metadata paths, fast.
    monkeypatch.setattr(generation, "plan", lambda clips_per_type, seed, *args: [])


def test_generate_refuses_a_directory_of_the_users_files(tmp_path, capsys):
    out = tmp_path / "mine"
    (out / "GT_risk").mkdir(parents=True)
    mine = {"split.json": '{"mine": 1}', "GT_risk/interactive.json": '{"s": ["3"]}'}
    for name, text in mine.items():
        (out / name).write_text(text)
    assert main(["--out", str(out), *ARGS]) == 2
    err = capsys.readouterr().err
    assert "holds no manifest.json" in err and "--force" in err and "Traceback" not in err
    assert {name: (out / name).read_text() for name in mine} == mine
    assert not (out / "clips").exists()


def test_force_removes_only_the_generators_files(tmp_path, monkeypatch):
    _no_plan(monkeypatch)
    out = tmp_path / "mixed"
    (out / "clips" / "interactive" / "old").mkdir(parents=True)
    (out / "manifest.json").write_text(json.dumps({"clips_per_type": 9, "seed": 9}))
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(OutDirRefused, match=r"clips_per_type 9 there, 1 asked; .*seed 9 there, 0 asked"):
        generate(out, 1, seed=0, render=False, progress=False)
    assert (out / "clips" / "interactive" / "old").is_dir()
    generate(out, 1, seed=0, render=False, progress=False, force=True)
    assert not (out / "clips" / "interactive" / "old").exists()
    assert (out / "notes.txt").read_text() == "keep me"
    assert json.loads((out / "manifest.json").read_text())["seed"] == 0
    assert not list(out.glob(".generate*"))  # the lock is gone


def test_bad_sizes_are_refused(tmp_path):
    for clips_per_type, workers in ((0, 1), (1, 0), (1, -2)):
        with pytest.raises(ValueError, match="must be >= 1"):
            generate(tmp_path / "x", clips_per_type, seed=0, workers=workers, progress=False)


@pytest.mark.parametrize("option", [["--workers", "0"], ["--workers", "-1"], ["--clips-per-type", "0"]])
def test_bad_options_exit_2_without_hanging(tmp_path, option):
    command = [
        sys.executable,
        "-m",
        "torchrl_riskworld.data.generate",
        "--out",
        str(tmp_path / "x"),
        "--no-render",
        "--no-progress",
        "--clips-per-type",
        "1",
        *option,
    ]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "must be an integer >= 1" in done.stderr


# --- the lock ------------------------------------------------------------------------------------


def test_a_run_in_progress_is_named_and_nothing_is_written(tmp_path, monkeypatch, capsys):
    _no_plan(monkeypatch)
    out = tmp_path / "busy"
    with DirectoryLock(out):  # another writer (a second lock object: the same as another process)
        assert main(["--out", str(out), *ARGS]) == 2
        assert f"pid {os.getpid()}" in capsys.readouterr().err
        assert not (out / "manifest.json").exists()
    assert main(["--out", str(out), *ARGS]) == 0
    assert not (out / (WRITER_LOCK + HOLDER_SUFFIX)).exists()  # the holder's record goes with the run


def test_shards_run_beside_each_other_but_not_beside_an_unsharded_run(tmp_path, monkeypatch):
    _no_plan(monkeypatch)
    out = tmp_path / "shared"
    other = DirectoryLock(out, shard_lock(1, 2), excludes=(WRITER_LOCK,))
    with other:
        generate(out, 1, seed=0, render=False, progress=False, shard=(2, 2))
        with pytest.raises(LockHeld, match=rf"pid {os.getpid()}"):
            generate(out, 1, seed=0, render=False, progress=False)
    with DirectoryLock(out), pytest.raises(LockHeld):
        generate(out, 1, seed=0, render=False, progress=False, shard=(1, 2))


# --- against the plan, and processes (generate runs) ----------------------------------------------


@pytest.fixture
def generated(one_per_type):
    # The dataset of `main(["--out", DIR, *ARGS])`, generated once per session (tests/data/conftest.py).
    return one_per_type


@pytest.mark.slow
def test_another_command_in_the_same_out_is_refused(generated, tmp_path, capsys):
    out = tmp_path / "copy"
    shutil.copytree(generated, out)
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    for other in (["--seed", "1"], ["--clips-per-type", "2"], ["--render"]):
        argv = ["--out", str(out), *ARGS, *other]
        assert main(argv) == 2
        assert "holds a dataset generated with other arguments" in capsys.readouterr().err
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before
    assert main(["--out", str(out), *ARGS]) == 0  # the same command resumes (nothing to do)
    assert "0 written, 4 already there" in capsys.readouterr().out


@pytest.mark.slow
def test_check_compares_the_clips_with_the_plan(generated, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(generated, out)
    assert check(out) == []
    gone = sorted((out / "clips" / "obstacle").iterdir())[0]
    shutil.rmtree(gone)
    td, annotation = make_dummy_clip(
        num_frames=10, num_actors=2, scenario_type="interactive", name="intruder_0_s1_x_"
    )
    save_clip(out / "clips" / "interactive" / annotation.name, td, annotation)
    problems = check(out)
    assert any("1 clip(s) of the plan in manifest.json are missing" in p and gone.name in p for p in problems)
    assert any("1 clip(s) are not in the plan" in p and "intruder_0_s1_x_" in p for p in problems)


def _descendants(pid):
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            child = int(stat.parent.name)
            found |= {child} | _descendants(child)
    return found


def _start(out, *extra):
    command = [sys.executable, "-m", "torchrl_riskworld.data.generate", "--out", str(out), *ARGS, *extra]
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    while time.monotonic() < deadline and process.poll() is None:
        workers = {
            pid
            for pid in _descendants(process.pid)
            if b"multiprocessing" in Path(f"/proc/{pid}/cmdline").read_bytes()
        }
        if workers and (out / (WRITER_LOCK + HOLDER_SUFFIX)).is_file():
            time.sleep(2.0)  # let the workers import and start on their clips
            return process, _descendants(process.pid) | workers
        time.sleep(0.2)
    process.kill()
    raise AssertionError(f"generate started no worker: {process.communicate()}")


def _copy_clips_but_one(source, out):
    # Every finished clip of `source` that `out` lacks, but the last one: that one the resumed run generates.
    clips = sorted(path.relative_to(source) for path in source.glob("clips/*/[!.]*"))
    missing = [clip for clip in clips if not (out / clip / "annotation.json").is_file()]
    for clip in missing[:-1]:
        shutil.copytree(source / clip, out / clip)


def _running(pid):
    # Whether process `pid` still runs (a zombie, exited but not yet reaped, does not).
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait_gone(pids, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(_running(pid) for pid in pids):
        time.sleep(0.2)
    alive = [pid for pid in pids if _running(pid)]
    for pid in alive:  # do not leave them running after a failure
        os.kill(pid, signal.SIGKILL)
    return alive


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_sigterm_stops_every_worker(tmp_path):
    process, children = _start(tmp_path / "out", "--clips-per-type", "2", "--workers", "2")
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 128 + signal.SIGTERM and "interrupted by SIGTERM" in err
    assert _wait_gone(children) == []
    assert not (tmp_path / "out" / (WRITER_LOCK + HOLDER_SUFFIX)).exists()  # let go, record removed
    with DirectoryLock(tmp_path / "out"):  # free
        pass


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_a_concurrent_run_is_refused_and_a_killed_run_resumes(one_per_type, tmp_path, capsys):
    out = tmp_path / "out"
    process, children = _start(out)
    try:
        assert main(["--out", str(out), *ARGS]) == 2
        assert f"another run is writing here (pid {process.pid}" in capsys.readouterr().err
    finally:
        process.kill()  # SIGKILL: no handler runs, the workers must still end
        process.communicate(timeout=60)
    assert _wait_gone(children) == []
    holder = json.loads((out / (WRITER_LOCK + HOLDER_SUFFIX)).read_text())
    assert holder["pid"] == process.pid  # its record stays; its lock died with it, blocking nothing
    # Resuming regenerates whatever the killed run did not finish; to keep that to one clip, the others
    # come from the same command's dataset (tests/data/conftest.py), as a finished run would have left them.
    _copy_clips_but_one(one_per_type, out)
    assert main(["--out", str(out), *ARGS]) == 0
    assert check(out) == [] and not list(out.glob("*.holder")) and not list(out.glob("clips/*/.*"))
