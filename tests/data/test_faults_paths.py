"""Fault injection on the writers: nothing is written outside ``--out``, nor through a link in it.

Each test reproduces a finding of issue 25 that the code before it let through: a clip whose name spells
a path outside ``--out`` was exported there (finding 2); ``export_riskbench --force`` wrote through links
in ``--out`` into the source dataset and into another folder, and exited 0 (finding 3).
"""

import hashlib
import json
import os
import re
import shutil

import pytest

from tests.data.test_riskbench import make_riskbench
from torchrl_riskworld.data.dataset_check import check
from torchrl_riskworld.data.export_riskbench import main
from torchrl_riskworld.data.integrity import DIGEST_FILE
from torchrl_riskworld.data.metadata import write_metadata
from torchrl_riskworld.data.output_paths import (
    UnsafePathError,
    check_name,
    output_path,
    refuse_overlap,
    remove_owned,
)
from torchrl_riskworld.data.riskbench import convert_riskbench
from torchrl_riskworld.testing import make_dummy_dataset

EXPORT = ["--no-progress"]


@pytest.fixture
def dataset(tmp_path):
    data = make_dummy_dataset(tmp_path / "data", per_split=1, num_frames=6, num_actors=2)
    for kind in ("collision", "obstacle", "non-interactive"):  # one interactive clip per split is enough
        shutil.rmtree(data / "clips" / kind)
    write_metadata(data)
    return data


def _tree_digest(root):
    """SHA-256 of every file under ``root`` with its relative path: equal iff nothing changed."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def _rename_clip(data, name):
    # What the finding did: a clip's annotation names another path, its digests.json is gone (so that the
    # edit passes), and the metadata is rewritten from the annotations (as a whole forged dataset has it).
    clip = sorted((data / "clips" / "interactive").iterdir())[0]
    path = clip / "annotation.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "name": name}))
    (clip / DIGEST_FILE).unlink()
    write_metadata(data)
    return path


# --- finding 2: a name read from data never leaves --out ------------------------------------------------


@pytest.mark.parametrize("spelled", ["relative", "absolute", "hidden variant"])
def test_a_clip_name_that_spells_a_path_is_refused(dataset, tmp_path, capsys, spelled):
    escaped = tmp_path / "escaped"
    name = {
        "relative": "../../escaped/x_a_b_",  # out/interactive/../../escaped/x/variant_scenario/a_b_
        "absolute": f"{escaped}/x_a_b_",
        "hidden variant": "x_.a_b_",  # variant ".a_b_": the loader would skip it
    }[spelled]
    annotation = _rename_clip(dataset, name)
    out = tmp_path / "out"
    assert main(["--data", str(dataset), "--out", str(out), *EXPORT]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot name a file or folder" in err and str(annotation) in err
    assert not escaped.exists() and not (out.exists() and any(out.rglob("*.json")))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", *(["out"] if out.exists() else [])]


def test_convert_riskbench_writes_inside_out_dir_only(tmp_path):
    root, meta = make_riskbench(tmp_path / "source")
    summary = convert_riskbench(root, meta, tmp_path / "converted", progress=False)
    assert len(summary.written) == 4
    assert all(tmp_path / "converted" / "clips" in path.parents for path in summary.written)
    with pytest.raises(UnsafePathError, match="overlaps the RiskBench root"):
        convert_riskbench(root, meta, root / "interactive", progress=False)


# --- finding 3: --force never writes through a link ---------------------------------------------------


@pytest.mark.parametrize("linked", ["GT_risk to the dataset's", "interactive to another folder", "both"])
def test_force_refuses_links_in_out(dataset, tmp_path, capsys, linked):
    out, other = tmp_path / "out", tmp_path / "other"
    assert main(["--data", str(dataset), "--out", str(out), *EXPORT]) == 0
    before, problems = _tree_digest(dataset), check(dataset)
    other.mkdir()
    (other / "mine.txt").write_text("not the export's")
    links = []
    if linked != "interactive to another folder":
        links.append((out / "GT_risk", dataset / "GT_risk"))
    if linked != "GT_risk to the dataset's":
        links.append((out / "interactive", other))
    for link, target in links:
        os.rename(link, tmp_path / f"old_{link.name}")
        os.symlink(target, link)
    other_before = _tree_digest(other)
    capsys.readouterr()
    assert main(["--data", str(dataset), "--out", str(out), "--force", *EXPORT]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("overlaps --data" in err or "is a symbolic link" in err), err
    assert _tree_digest(dataset) == before and _tree_digest(other) == other_before
    assert check(dataset) == problems
    assert all(link.is_symlink() for link, _ in links)  # left as they are


def test_force_still_replaces_a_previous_export(dataset, tmp_path):
    out = tmp_path / "out"
    assert main(["--data", str(dataset), "--out", str(out), *EXPORT]) == 0
    (out / "notes.txt").write_text("kept")
    (out / "interactive" / "stale").mkdir()
    assert main(["--data", str(dataset), "--out", str(out), "--force", *EXPORT]) == 0
    assert (out / "notes.txt").read_text() == "kept" and not (out / "interactive" / "stale").exists()


# --- the rule in one place ----------------------------------------------------------------------------


def test_check_name_accepts_keys_and_refuses_paths():
    for good in ("10_i-1_1_c_f_f_1_rl_ClearSunset_low_", "dummy-0_00000_s0_clear_", "A6", "x.y"):
        assert check_name(good, "f") == good
    for bad in ("", ".", "..", ".hidden", "-rf", "a/b", "/abs", "a\\b", "é", "١٦١", "a" * 129, 3, None):
        with pytest.raises(UnsafePathError, match=re.escape("src.json: the name")):
            check_name(bad, "src.json")


def test_output_path_stays_inside_and_never_through_a_link(tmp_path):
    out = tmp_path / "out"
    (out / "a").mkdir(parents=True)
    assert output_path(out, "a", "b.json") == out / "a" / "b.json"
    for part in ("..", ".", "", "x/y", "/etc"):
        with pytest.raises(UnsafePathError, match="is not a file or folder name inside it"):
            output_path(out, "a", part)
    os.symlink(tmp_path, out / "link")
    with pytest.raises(UnsafePathError, match="is a symbolic link"):
        output_path(out, "link", "b.json")
    os.symlink(tmp_path / "missing", out / "dangling")
    with pytest.raises(UnsafePathError, match="is a symbolic link"):
        output_path(out, "dangling")
    linked_out = tmp_path / "linked_out"
    os.symlink(out, linked_out)  # --out itself may be a link
    assert output_path(linked_out, "a") == linked_out / "a"


def test_remove_owned_removes_its_own_entries_only(tmp_path):
    out, target = tmp_path / "out", tmp_path / "target"
    (out / "mine" / "sub").mkdir(parents=True)
    (out / "mine.json").write_text("{}")
    (out / "other.txt").write_text("kept")
    target.mkdir()
    (target / "precious").write_text("kept")
    os.symlink(target, out / "mine" / "sub" / "link")  # a link inside an owned folder goes, its target stays
    assert remove_owned(out, ["mine", "mine.json", "absent"]) == [out / "mine", out / "mine.json"]
    assert sorted(p.name for p in out.iterdir()) == ["other.txt"] and (target / "precious").exists()
    os.symlink(target, out / "mine")
    with pytest.raises(UnsafePathError, match="is a symbolic link"):
        remove_owned(out, ["other.txt", "mine"])
    assert (out / "other.txt").exists() and (target / "precious").exists()  # nothing removed


def test_refuse_overlap_resolves_out_and_its_entries(tmp_path):
    data = tmp_path / "data"
    (data / "clips").mkdir(parents=True)
    for out in (data, data / "clips", data / "export"):
        with pytest.raises(UnsafePathError, match="overlaps --data"):
            refuse_overlap(out, data, ["GT_risk"])
    with pytest.raises(UnsafePathError, match="overlaps --data"):
        refuse_overlap(tmp_path, data, ["data"])  # out/data would replace the dataset
    out = tmp_path / "out"
    out.mkdir()
    os.symlink(data / "clips", out / "interactive")
    with pytest.raises(UnsafePathError, match="overlaps --data"):
        refuse_overlap(out, data, ["interactive"])
    refuse_overlap(tmp_path, data, ["GT_risk"])  # --out . beside --data ./data


def test_every_writer_refuses_an_out_with_a_link_inside(tmp_path):
    # The rule sits in writing_into, which every command that writes into an --out runs (train, evaluation,
    # analysis, export, generate, ...): a file written under a linked folder would land where it points.
    from torchrl_riskworld.data.lock import writing_into

    out, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    (out / "eval").mkdir(parents=True)
    elsewhere.mkdir()
    os.symlink(elsewhere, out / "eval" / "test")
    with pytest.raises(UnsafePathError, match=r"eval/test is a symbolic link inside the output directory"):
        with writing_into(out):
            pass
    (out / "eval" / "test").unlink()
    with writing_into(out):  # the refusal released the lock
        pass
    linked_out = tmp_path / "linked-run"
    os.symlink(out, linked_out)
    with writing_into(linked_out):  # --out itself may be a link: it is where the user chose to write
        pass
