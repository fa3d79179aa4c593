"""`--shard i/n`: machines split one dataset; the union of the shards is the unsharded dataset, byte for
byte."""

import shutil

import pytest

from torchrl_riskworld.data.generate import main
from torchrl_riskworld.data.generation import generate, parse_shard, plan, shard_jobs
from torchrl_riskworld.data.lock import is_lock_file


def _files(root):
    # The dataset's files; the writers' lock files (empty, left in place: data.lock) are not part of it.
    return {
        path.relative_to(root).as_posix(): path.read_bytes()
        for path in sorted(root.rglob("*"))
        if path.is_file() and not is_lock_file(path)
    }


def test_parse_shard():
    assert parse_shard("1/1") == (1, 1) and parse_shard("3/4") == (3, 4)
    for bad in ("0/4", "5/4", "1/0", "-1/2", "2", "1/2/3", "a/b", "", "1/"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad)


def test_shards_partition_the_plan():
    jobs = plan(10, seed=3)
    for count in (1, 3, 7, len(jobs) + 5):
        shards = [shard_jobs(jobs, (index, count)) for index in range(1, count + 1)]
        union = [job for shard in shards for job in shard]
        assert len(union) == len(jobs) and set(union) == set(jobs)  # disjoint, and every job once
        assert max(map(len, shards)) - min(map(len, shards)) <= 1
    assert shard_jobs(jobs, None) == jobs
    # Every shard mixes the scenario types (jobs are dealt out in turn, not in blocks).
    assert {job.scenario_type for job in shard_jobs(jobs, (2, 3))} == {job.scenario_type for job in jobs}
    with pytest.raises(ValueError):
        shard_jobs(jobs, (0, 3))


@pytest.mark.parametrize("argv", [["--out", "x", "--shard", "3/2"], ["--out", "x", "--shard", "one/two"]])
def test_bad_shard_arguments_are_clear_errors(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert "shard" in capsys.readouterr().err


def test_shard_goes_with_out():
    with pytest.raises(ValueError, match="--shard goes with --out"):
        main(["--stats", "x", "--shard", "1/2"])


@pytest.mark.slow
def test_union_of_shards_is_the_unsharded_dataset(one_per_type, tmp_path, capsys):
    whole = one_per_type  # generate(whole, 1, seed=0, workers=1, render=False): read only here
    machines = [tmp_path / f"machine{i}" for i in (1, 2)]
    for index, machine in enumerate(machines, start=1):
        counts = generate(machine, 1, seed=0, workers=1, render=False, progress=False, shard=(index, 2))
        assert counts.get("written", 0) + counts.get("failed", 0) == 2
        assert not (machine / "split.json").exists() and not (machine / "GT_risk").exists()
    # Copy the shards into one folder, then the unsharded command writes the metadata and generates nothing.
    merged = tmp_path / "merged"
    for machine in machines:
        shutil.copytree(machine, merged, dirs_exist_ok=True)
    assert (
        main(["--out", str(merged), "--clips-per-type", "1", "--seed", "0", "--no-render", "--no-progress"])
        == 0
    )
    clips = len(list(whole.glob("clips/*/*")))
    assert f"0 written, {clips} already there" in capsys.readouterr().out
    assert list(whole.glob("clips/*/*/annotation.json")) and (whole / "split.json").is_file()
    assert _files(merged).keys() == _files(whole).keys()
    assert _files(merged) == _files(whole)


def test_pieces_keep_every_worker_busy_when_one_road_family_holds_most_clips():
    """A look-alike set's highways hold two thirds of its pairs: they are cut into pieces no larger than
    half a worker's share, so two workers share the load; a piece never mixes road families."""
    from torchrl_riskworld.data.generation import _chunks

    units = {"highway": [("h", i) for i in range(267)], "intersection": [("i", i) for i in range(67)]}
    units["roundabout"] = [("r", i) for i in range(66)]
    pieces = _chunks(units, workers=2)
    assert max(len(piece) for piece in pieces) <= 100 and sum(map(len, pieces)) == 400
    assert all(len({family for family, _ in piece}) == 1 for piece in pieces)
    assert sorted(unit for piece in pieces for unit in piece) == sorted(u for v in units.values() for u in v)
    # Families of even size stay one piece each (a default set's four families with two workers).
    assert [len(piece) for piece in _chunks({f: list(range(50)) for f in "abcd"}, workers=2)] == [50] * 4
