import json

import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import (
    ClipAnnotation,
    CorruptClipError,
    load_annotation,
    load_clip,
    save_clip,
    validate_clip,
)
from torchrl_riskworld.testing import make_dummy_clip


@pytest.fixture
def clip():
    return make_dummy_clip(num_frames=12, num_actors=4, generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("scenario_type", ["interactive", "collision", "obstacle", "non-interactive"])
def test_round_trip(tmp_path, scenario_type):
    td, annotation = make_dummy_clip(num_frames=12, num_actors=4, scenario_type=scenario_type)
    path = save_clip(tmp_path / "clips" / "a", td, annotation)
    loaded, loaded_annotation = load_clip(path)
    assert (loaded == td).all()
    assert loaded_annotation == annotation
    assert not [p for p in (tmp_path / "clips").iterdir() if p.name.startswith(".")]  # no temporary left


def test_existing_directory_is_not_overwritten(tmp_path, clip):
    save_clip(tmp_path / "a", *clip)
    with pytest.raises(FileExistsError):
        save_clip(tmp_path / "a", *clip)


def test_failed_write_leaves_nothing(tmp_path, clip, monkeypatch):
    td, annotation = clip

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(ClipAnnotation, "to_json", broken)
    with pytest.raises(OSError, match="disk full"):
        save_clip(tmp_path / "a", td, annotation)
    assert list(tmp_path.iterdir()) == []


def test_truncated_file_names_the_file(tmp_path, clip):
    path = save_clip(tmp_path / "a", *clip)
    tensor_file = path / "actors" / "xy.memmap"
    tensor_file.write_bytes(tensor_file.read_bytes()[:10])
    with pytest.raises(CorruptClipError, match="xy.memmap: truncated"):
        load_clip(path)
    assert tensor_file.stat().st_size == 10  # loading did not "repair" it


def test_missing_and_corrupt_files(tmp_path, clip):
    with pytest.raises(FileNotFoundError, match="no such clip"):
        load_clip(tmp_path / "nothing")
    path = save_clip(tmp_path / "a", *clip)
    (path / "annotation.json").write_text("{not json")
    with pytest.raises(CorruptClipError, match="annotation.json"):
        load_clip(path)
    (path / "annotation.json").unlink()
    with pytest.raises(FileNotFoundError, match="annotation.json"):
        load_annotation(path)
    other = save_clip(tmp_path / "b", *clip)
    (other / "actors" / "meta.json").write_text("{")
    with pytest.raises(CorruptClipError, match="meta.json"):
        load_clip(other)


def test_validation(clip):
    td, annotation = clip
    validate_clip(td, annotation)
    bad = td.clone()
    bad.set(keys.CLIP_FRAME, bad.get(keys.CLIP_FRAME) * 2)
    with pytest.raises(CorruptClipError, match="consecutive"):
        validate_clip(bad, annotation)
    bad = td.clone()
    bad.get(keys.CLIP_ACTOR_ID)[3, 1] = 7
    with pytest.raises(CorruptClipError, match="changes id"):
        validate_clip(bad, annotation)
    bad = td.clone()
    bad.set(keys.CLIP_ACTOR_XY, torch.zeros(12, 3, 2))
    with pytest.raises(CorruptClipError, match="shape"):
        validate_clip(bad, annotation)
    bad = td.clone().exclude(keys.CLIP_ACTOR_BOX)
    with pytest.raises(CorruptClipError, match="missing"):
        validate_clip(bad, annotation)
    bad = td.clone()
    bad.set(keys.CLIP_ACTOR_PRESENT, bad.get(keys.CLIP_ACTOR_PRESENT).long())
    with pytest.raises(CorruptClipError, match="bool"):
        validate_clip(bad, annotation)
    other_actor = ClipAnnotation(**{**json.loads(annotation.to_json()), "risk_actor_ids": [999]})
    with pytest.raises(CorruptClipError, match="risk actor 999"):
        validate_clip(td, other_actor)
    absent = td.clone()
    absent.get(keys.CLIP_ACTOR_PRESENT)[annotation.critical_frame - 1, 0] = False
    with pytest.raises(CorruptClipError, match="not present at the critical frame"):
        validate_clip(absent, annotation)


def test_annotation_rules():
    with pytest.raises(ValueError, match="scenario_type"):
        ClipAnnotation(name="x", scenario_type="crash")
    with pytest.raises(ValueError, match="needs at least one risk actor"):
        ClipAnnotation(name="x", scenario_type="collision")
    with pytest.raises(ValueError, match="no risk actor"):
        ClipAnnotation(name="x", scenario_type="non-interactive", risk_actor_ids=[1])
    with pytest.raises(ValueError, match="start <= end"):
        ClipAnnotation(name="x", scenario_type="interactive", risk_actor_ids=[1], event_interval=[5, 2])
    with pytest.raises(ValueError, match="unknown annotation fields"):
        ClipAnnotation.from_dict({"name": "x", "scenario_type": "collision", "risk_actor_ids": [1], "foo": 1})
    assert ClipAnnotation(name="x", scenario_type="obstacle", risk_actor_ids=[1, 2]).type_index == 2


def test_frames_are_stored_compressed_beside_the_clip(tmp_path, clip):
    from torchrl_riskworld.data.clip_format import has_frames, load_frames

    td, annotation = clip
    frames = torch.zeros(12, 32, 32, 3, dtype=torch.uint8)
    frames[:, 8:16, 8:16] = 200
    td = td.clone()
    td.set(keys.CLIP_RGB, frames)
    path = save_clip(tmp_path / "a", td, annotation)
    loaded, _ = load_clip(path)
    assert keys.CLIP_RGB not in loaded.keys() and has_frames(path)
    assert torch.equal(load_frames(path), frames)
    (path / "frames.npz").write_bytes(b"garbage")
    with pytest.raises(CorruptClipError, match="frames.npz"):
        load_frames(path)
    bare = save_clip(tmp_path / "b", *clip)
    assert not has_frames(bare)
    with pytest.raises(FileNotFoundError, match="no frames"):
        load_frames(bare)
