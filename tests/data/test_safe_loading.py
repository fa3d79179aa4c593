"""No data file may run code: a pickle planted in any format the library reads is refused unexecuted.

Each payload is an object whose ``__reduce__`` makes unpickling create a marker file; every test
asserts that the load raises a clear error and that the marker does not exist afterwards.
"""

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import NonTensorData, TensorDict

from tests.data.test_riskbench import INTERACTIVE, make_riskbench, scenario_dir
from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.clip_format import CorruptClipError, load_clip, load_frames, save_clip
from torchrl_riskworld.data.dataset_check import check
from torchrl_riskworld.data.features import CorruptFeatureCacheError, feature_dir, load_features
from torchrl_riskworld.data.frame_storage import WindowSampler
from torchrl_riskworld.data.riskbench import load_riskbench_scenario
from torchrl_riskworld.testing import make_dummy_clip, make_dummy_dataset


class Payload:
    """Unpickling it creates ``marker`` (``open(marker, "w")``)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


@pytest.fixture
def marker(tmp_path):
    return tmp_path / "payload-ran"


@pytest.fixture
def clip_dir(tmp_path):
    td, annotation = make_dummy_clip(num_frames=10, num_actors=3, generator=torch.Generator().manual_seed(0))
    return save_clip(tmp_path / "clip", td, annotation)


def test_the_payload_is_live(marker):
    pickle.loads(pickle.dumps(Payload(marker)))
    assert marker.exists()


def _rewrite_memmap(clip_dir: Path, edit) -> Path:
    """The clip's memory map, edited by ``edit(td)`` and written back with ``TensorDict.memmap`` (annotation
    kept)."""
    td = TensorDict.load_memmap(clip_dir).to_tensordict()
    edit(td)
    annotation = (clip_dir / "annotation.json").read_text()
    shutil.rmtree(clip_dir)
    td.memmap(prefix=clip_dir)
    (clip_dir / "annotation.json").write_text(annotation)
    return clip_dir


@pytest.mark.parametrize(
    "key, match",
    [
        (
            keys.CLIP_EGO_SPEED,
            r"ego_track.*meta.json: key \('ego_track', 'speed'\) is not stored as a plain tensor",
        ),
        (("actors", "payload"), r"actors.*meta.json: key \('actors', 'payload'\) is not in the schema"),
        ("payload", r"meta.json: key \('payload',\) is not in the schema"),
    ],
)
def test_clip_with_a_pickled_leaf_is_refused(clip_dir, marker, key, match):
    _rewrite_memmap(clip_dir, lambda td: td.set(key, NonTensorData(Payload(marker), batch_size=[10])))
    with pytest.raises(CorruptClipError, match=match):
        load_clip(clip_dir)
    assert not marker.exists()


def test_clip_with_a_pickle_file_or_a_tensorclass_is_refused(clip_dir, marker):
    (clip_dir / "actors" / "other.pickle").write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(CorruptClipError, match=r"actors/other.pickle: a pickled non-tensor leaf; refused"):
        load_clip(clip_dir)
    (clip_dir / "actors" / "other.pickle").unlink()
    meta_path = clip_dir / "ego_track" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta.update(_type="<class 'tensordict.tensorclass.NonTensorData'>", _class="tensordict:NonTensorData")
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(
        CorruptClipError, match=r"ego_track/meta.json: stores .*NonTensorData.*not a plain TensorDict"
    ):
        load_clip(clip_dir)
    assert not marker.exists()


def test_clip_with_a_key_outside_the_schema_is_refused(clip_dir):
    _rewrite_memmap(clip_dir, lambda td: td.set(("ego_track", "extra"), torch.zeros(10)))
    with pytest.raises(
        CorruptClipError, match=r"ego_track/meta.json: key \('ego_track', 'extra'\) is not in the schema"
    ):
        load_clip(clip_dir)
    td, annotation = make_dummy_clip(num_frames=10, num_actors=3)
    td.set(("ego_track", "extra"), torch.zeros(10))
    with pytest.raises(CorruptClipError, match=r"keys \[\('ego_track', 'extra'\)\] are not clip keys"):
        save_clip(clip_dir.with_name("other"), td, annotation)


def test_a_poisoned_clip_stops_dataset_loading_and_check(tmp_path, marker):
    root = make_dummy_dataset(tmp_path / "data", per_split=1, num_frames=20, num_actors=3)
    victim = sorted((root / "clips" / "interactive").iterdir())[0]
    _rewrite_memmap(
        victim, lambda td: td.set(("actors", "payload"), NonTensorData(Payload(marker), batch_size=[20]))
    )
    problems = check(root)
    assert any(str(victim) in p and "not in the schema" in p for p in problems), problems
    with pytest.raises(CorruptClipError, match="not in the schema"):
        ClipDataset.from_directory(
            root, None, history_len=4, horizon=4, max_objects=4, curve_decay=20.0, progress=False
        )
    assert not marker.exists()


def test_frames_holding_an_object_array_are_refused(tmp_path, marker):
    td, annotation = make_dummy_clip(num_frames=10, num_actors=3)
    td.set(keys.CLIP_RGB, torch.zeros(10, 8, 8, 3, dtype=torch.uint8))
    path = save_clip(tmp_path / "clip", td, annotation)
    assert load_frames(path).shape == (10, 8, 8, 3)  # the normal round trip
    np.savez(path / "frames.npz", rgb=np.array([Payload(marker)] * 10, dtype=object))
    with pytest.raises(CorruptClipError, match=r"frames.npz: holds a pickled \(object\) array; refused"):
        load_frames(path)
    assert not marker.exists()


def _write_feature_cache(clip_dir: Path, objects: np.ndarray) -> None:
    directory = feature_dir(clip_dir, "conv")
    directory.mkdir(parents=True)
    T, M, D = 10, 3, 4
    np.save(directory / "scene.npy", np.zeros((T, D), dtype=np.float32))
    np.save(directory / "objects.npy", objects, allow_pickle=True)
    np.save(directory / "visible.npy", np.zeros((T, M), dtype=bool))
    meta = dict(
        version=1, tag="conv", feature_dim=D, history_len=4, dtype="float32", num_frames=T, num_slots=M
    )
    (directory / "meta.json").write_text(json.dumps(meta))


def test_feature_cache_holding_an_object_array_is_refused(clip_dir, marker):
    _write_feature_cache(clip_dir, np.zeros((10, 3, 4), dtype=np.float32))
    assert load_features(clip_dir, "conv")[1].shape == (10, 3, 4)  # the normal read
    shutil.rmtree(feature_dir(clip_dir, "conv"))
    payload = np.empty((10, 3, 4), dtype=object)
    payload[...] = Payload(marker)
    _write_feature_cache(clip_dir, payload)
    with pytest.raises(
        CorruptFeatureCacheError, match=r"objects.npy: holds a pickled \(object\) array; refused"
    ):
        load_features(clip_dir, "conv")
    assert not marker.exists()


def test_sampler_state_refuses_pickles_and_unknown_keys(tmp_path, marker):
    sampler = WindowSampler(4, 8, seed=0)
    sampler.dumps(tmp_path / "ok")
    restored = WindowSampler(1, 1)
    restored.loads(tmp_path / "ok")
    assert (restored.history_len, restored.horizon) == (4, 8)
    (tmp_path / "bad").mkdir()
    torch.save(
        {"history_len": 4, "horizon": 8, "payload": Payload(marker)}, tmp_path / "bad" / "window_sampler.pt"
    )
    with pytest.raises(
        ValueError, match=r"window_sampler.pt: sampler state holds pickled objects .*; refused"
    ):
        restored.loads(tmp_path / "bad")
    torch.save({"history_len": 4, "horizon": 8, "payload": 1}, tmp_path / "bad" / "window_sampler.pt")
    with pytest.raises(
        ValueError, match=r"window_sampler.pt: invalid sampler state .*unknown keys \['payload'\]"
    ):
        restored.loads(tmp_path / "bad")
    assert not marker.exists()


def test_checkpoint_holding_a_pickle_is_refused(tmp_path, marker):
    cfg = RiskWorldConfig.tiny()
    good = save_checkpoint(
        tmp_path / "good.pt",
        model=make_riskworld(cfg),
        optimizer=None,
        config=cfg,
        epoch=0,
        step=0,
        best_metric=None,
        threshold=0.5,
        data_hash=None,
    )
    payload = load_checkpoint(good)
    payload["extra"] = {"payload": Payload(marker)}
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(
        CheckpointError, match=r"bad.pt: checkpoint holds pickled objects that are not tensors; refused"
    ):
        load_checkpoint(tmp_path / "bad.pt")
    assert not marker.exists()


def test_riskbench_file_holding_a_pickle_is_refused(tmp_path, marker):
    root, meta = make_riskbench(tmp_path)
    directory = scenario_dir(root, INTERACTIVE)
    bad = directory / "actors_data" / "00000002.json"
    bad.write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(CorruptClipError, match="00000002.json"):
        load_riskbench_scenario(directory, INTERACTIVE[0], meta)
    assert not marker.exists()
