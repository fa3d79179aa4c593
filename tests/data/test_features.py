"""The offline feature cache: layout, resumability, fp16, errors, the CLI, and cached == on-the-fly
windows."""

import json
import os

import numpy as np
import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.clip_format import CorruptClipError, load_clip, load_frames, save_clip
from torchrl_riskworld.data.features import (
    PROG,
    CorruptFeatureCacheError,
    cache_clip_features,
    cache_features,
    cache_size_per_clip,
    compute_clip_features,
    feature_dir,
    has_features,
    history_index,
    load_features,
    main,
    make_extractor,
)
from torchrl_riskworld.modules.visual import ConvBackbone, extract_features, scene_and_object_features
from torchrl_riskworld.testing import make_dummy_clip

K, H, N, D = 4, 3, 4, 8
SIZES = dict(history_len=K, horizon=H, max_objects=N, radius=40.0, curve_decay=5.0)
# (type, T, M, first frame number)
CLIPS = [("interactive", 10, 5, 1), ("collision", 7, 3, 20), ("obstacle", 9, 6, 1)]


def _make_dataset(root, clips=CLIPS, *, render=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    for i, (kind, T, M, first) in enumerate(clips):
        td, annotation = make_dummy_clip(
            num_frames=T, num_actors=M, scenario_type=kind, generator=g, name=f"clip{i}"
        )
        td.set(keys.CLIP_FRAME, td.get(keys.CLIP_FRAME) - 1 + first)
        for name in ("event_interval", "behavior_window"):
            if getattr(annotation, name) is not None:
                setattr(annotation, name, [v - 1 + first for v in getattr(annotation, name)])
        if annotation.critical_frame is not None:
            annotation.critical_frame += first - 1
        # 256 px boxes -> 64 px frames; slot 1 is pushed off the image for a third of the clip.
        box = td.get(keys.CLIP_ACTOR_BOX) / 4
        if M > 1:
            box[: T // 3, 1] += 500.0
        td.set(keys.CLIP_ACTOR_BOX, box)
        if render:
            td.set(keys.CLIP_RGB, torch.randint(0, 256, (T, 64, 64, 3), dtype=torch.uint8, generator=g))
        annotation.split = "train"
        save_clip(root / "clips" / kind / annotation.name, td, annotation)
    return root


@pytest.fixture(scope="module")
def backbone():
    torch.manual_seed(0)
    return ConvBackbone(feature_dim=D, width=4, image_size=64, trainable=False)


@pytest.fixture(scope="module")
def extract(backbone):
    return make_extractor(backbone, scene_and_object_features)


@pytest.fixture(scope="module")
def cached(tmp_path_factory, extract):
    root = _make_dataset(tmp_path_factory.mktemp("cached"))
    report = cache_features(root, extract, tag="conv", history_len=K, batch_size=3, progress=False)
    return root, report


def _clip_dirs(root):
    return sorted(p for p in (root / "clips").glob("*/*") if p.is_dir())


def test_history_index_repeats_the_first_frame():
    assert history_index(4, 3).tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3]]


def test_cache_layout_shapes_and_meta(cached):
    root, report = cached
    assert sorted(report.cached) == ["clip0", "clip1", "clip2"] and report.skipped == []
    for path in _clip_dirs(root):
        td, _ = load_clip(path)  # the cache beside the clip does not disturb the clip
        T, M = td.get(keys.CLIP_ACTOR_ID).shape
        assert has_features(path, "conv")
        assert sorted(os.listdir(path / "features")) == ["conv"]  # no temporary left
        scene, objects, visible, meta = load_features(path, "conv", num_frames=T, num_slots=M)
        assert scene.shape == (T, D) and objects.shape == (T, M, D) and visible.shape == (T, M)
        assert scene.dtype == objects.dtype == torch.float32 and visible.dtype == torch.bool
        assert {
            k: meta[k] for k in ("tag", "feature_dim", "history_len", "dtype", "num_frames", "num_slots")
        } == {
            "tag": "conv",
            "feature_dim": D,
            "history_len": K,
            "dtype": "float32",
            "num_frames": T,
            "num_slots": M,
        }
        usable = td.get(keys.CLIP_ACTOR_PRESENT) & td.get(keys.CLIP_ACTOR_BOX_VISIBLE)
        assert not (visible & ~usable).any()
        assert not visible[: T // 3, 1].any()  # off the image
        assert visible.any()
        assert (objects[~visible] == 0).all() and (objects[visible].abs().sum(-1) > 0).all()
        assert report.clip_bytes[path.name] > cache_size_per_clip(T, M, D)  # + headers and meta.json


def test_cache_matches_the_backbone_on_each_frame(cached, backbone):
    root, _ = cached
    path = _clip_dirs(root)[0]
    td, _ = load_clip(path)
    frames = load_frames(path).permute(0, 3, 1, 2)  # [T, 3, Hpx, Wpx]
    scene, objects, visible, _ = load_features(path, "conv")
    for t in (0, 2, td.batch_size[0] - 1):
        index = [max(0, i) for i in range(t - K + 1, t + 1)]  # before the start: the first frame
        s, o, v = extract_features(
            backbone, frames[index].unsqueeze(0), td.get(keys.CLIP_ACTOR_BOX)[t].unsqueeze(0)
        )
        v = v[0] & td.get(keys.CLIP_ACTOR_PRESENT)[t] & td.get(keys.CLIP_ACTOR_BOX_VISIBLE)[t]
        assert torch.allclose(scene[t], s[0], atol=1e-5)
        assert (visible[t] == v).all()
        assert torch.allclose(objects[t][v], o[0][v], atol=1e-5)


def test_resumable(tmp_path, extract):
    root = _make_dataset(tmp_path)
    first = cache_features(root, extract, tag="conv", history_len=K, progress=False)
    assert len(first.cached) == 3
    paths = _clip_dirs(root)
    stamps = {p: (feature_dir(p, "conv") / "objects.npy").stat().st_mtime_ns for p in paths}
    calls = []

    def counting(video, boxes):
        calls.append(video.shape[0])
        return extract(video, boxes)

    again = cache_features(root, counting, tag="conv", history_len=K, progress=True)
    assert again.cached == [] and len(again.skipped) == 3 and calls == []
    # an interrupted run: one clip lost its cache, one left a temporary directory
    import shutil

    shutil.rmtree(feature_dir(paths[0], "conv"))
    (paths[1] / "features" / ".conv.tmp-99999").mkdir()
    resumed = cache_features(root, counting, tag="conv", history_len=K, progress=False)
    assert resumed.cached == [paths[0].name] and sum(calls) == load_clip(paths[0])[0].batch_size[0]
    assert all((feature_dir(p, "conv") / "objects.npy").stat().st_mtime_ns == stamps[p] for p in paths[1:])
    ClipDataset.from_directory(
        root, "train", **SIZES, progress=False, features="conv"
    )  # temporaries are ignored
    with pytest.raises(ValueError, match="K=4 float32, asked for K=2 float32"):
        cache_features(root, extract, tag="conv", history_len=2, progress=False)


def test_fp16(cached, tmp_path, extract):
    root32, report32 = cached
    root = _make_dataset(tmp_path)  # same seed: same clips
    report = cache_features(root, extract, tag="conv-fp16", history_len=K, fp16=True, progress=False)
    for path, path32 in zip(_clip_dirs(root), _clip_dirs(root32), strict=True):
        scene, objects, visible, meta = load_features(path, "conv-fp16")
        scene32, objects32, visible32, _ = load_features(path32, "conv")
        assert meta["dtype"] == "float16" and scene.dtype == objects.dtype == torch.float16
        assert (
            torch.allclose(objects.float(), objects32, rtol=1e-2, atol=1e-3) and (visible == visible32).all()
        )
        T, M = visible.shape
        arrays = sum(
            (feature_dir(path, "conv-fp16") / f).stat().st_size
            for f in ("scene.npy", "objects.npy", "visible.npy")
        )
        assert arrays == cache_size_per_clip(T, M, D, fp16=True) + 3 * 128  # .npy headers
    assert report.cache_size_per_clip < report32.cache_size_per_clip
    data = ClipDataset.from_directory(root, "train", **SIZES, progress=False, features="conv-fp16")
    assert data.windows(torch.arange(3))[keys.OBJECT_FEATURE].dtype == torch.get_default_dtype()
    assert cache_size_per_clip(160, 20, 1024, fp16=True) == 6_884_480  # the number in docs/data.md


def test_errors(tmp_path, extract):
    root = _make_dataset(tmp_path / "plain", CLIPS[:2], render=False)
    with pytest.raises(FileNotFoundError, match=r"clip1.*no RGB frames.*--render"):
        cache_features(root, extract, tag="conv", history_len=K, progress=False)
    with pytest.raises(FileNotFoundError, match="no feature cache 'conv'"):
        ClipDataset.from_directory(root, "train", **SIZES, progress=False, features="conv")
    with pytest.raises(ValueError, match="plain directory name"):
        cache_features(root, extract, tag="../x", progress=False)

    root = _make_dataset(tmp_path / "rendered", CLIPS[:2])
    cache_features(root, extract, tag="conv", history_len=K, progress=False)
    with pytest.raises(ValueError, match="re-cache with --history-len 6"):
        ClipDataset.from_directory(
            root, "train", **{**SIZES, "history_len": 6}, progress=False, features="conv"
        )
    path = _clip_dirs(root)[0]
    objects = feature_dir(path, "conv") / "objects.npy"
    objects.write_bytes(objects.read_bytes()[:-40])  # truncated
    with pytest.raises(CorruptFeatureCacheError, match="objects.npy"):
        load_features(path, "conv")
    with pytest.raises(CorruptClipError, match="objects.npy"):
        ClipDataset.from_directory(root, "train", **SIZES, progress=False, features="conv")
    np.save(objects, np.zeros((2, 2, D), dtype=np.float32))  # wrong shape
    with pytest.raises(CorruptFeatureCacheError, match=r"objects.npy: float32 \[2, 2, 8\], expected"):
        load_features(path, "conv")
    meta = feature_dir(path, "conv") / "meta.json"
    meta.write_text("{not json")
    with pytest.raises(CorruptFeatureCacheError, match="meta.json: not valid JSON"):
        cache_clip_features(path, extract, tag="conv", history_len=K)  # not silently skipped
    meta.unlink()
    with pytest.raises(CorruptFeatureCacheError, match="meta.json: missing"):
        load_features(path, "conv")

    def broken(video, boxes):
        return extract(video, boxes[:, :1])

    with pytest.raises(ValueError, match="the extractor returned"):
        compute_clip_features(
            load_frames(path),
            load_clip(path)[0].get(keys.CLIP_ACTOR_BOX),
            load_clip(path)[0].get(keys.CLIP_ACTOR_PRESENT),
            broken,
            history_len=K,
        )


def test_cached_and_on_the_fly_features_give_the_same_batches(cached, backbone):
    root, _ = cached
    with_features = ClipDataset.from_directory(
        root, "train", **SIZES, progress=False, features="conv", seed=0
    )
    plain = ClipDataset.from_directory(root, "train", **SIZES, progress=False, seed=0)
    assert (
        with_features.features == "conv" and with_features.feature_dim == D and plain.feature_storage is None
    )
    clips = {i: load_clip(path)[0] for i, path in enumerate(with_features.clip_dirs)}
    frames = {i: load_frames(path).permute(0, 3, 1, 2) for i, path in enumerate(with_features.clip_dirs)}
    checked = 0
    for batch, reference in zip(with_features.iterate_windows(7), plain.iterate_windows(7), strict=True):
        # without features=, everything else is unchanged
        assert keys.SCENE_FEATURE not in reference.keys(True)
        assert (batch.exclude(keys.FEATURES) == reference).all()
        for b in range(batch.batch_size[0]):
            clip, t = int(batch[keys.WINDOW_CLIP][b]), int(batch[keys.WINDOW_FRAME_INDEX][b])
            td = clips[clip]
            slot_of = {int(i): m for m, i in enumerate(td.get(keys.CLIP_ACTOR_ID)[0].tolist())}
            ids, mask = batch[keys.OBJECT_ID][b], batch[keys.OBJECT_MASK][b]
            slots = torch.tensor([slot_of.get(int(i), 0) for i in ids])
            index = [max(0, i) for i in range(t - K + 1, t + 1)]
            video = frames[clip][index].unsqueeze(0)  # [1, K, 3, Hpx, Wpx]
            boxes = td.get(keys.CLIP_ACTOR_BOX)[t, slots].unsqueeze(0)  # [1, N, 4] the same candidates
            scene, objects, visible = extract_features(backbone, video, boxes)
            usable = (
                visible[0]
                & td.get(keys.CLIP_ACTOR_PRESENT)[t, slots]
                & td.get(keys.CLIP_ACTOR_BOX_VISIBLE)[t, slots]
                & mask
            )
            objects = objects[0].masked_fill(~usable.unsqueeze(-1), 0.0)
            torch.testing.assert_close(batch[keys.SCENE_FEATURE][b], scene[0], atol=1e-5, rtol=1e-4)
            torch.testing.assert_close(batch[keys.OBJECT_FEATURE][b], objects, atol=1e-5, rtol=1e-4)
            checked += int(usable.sum())
    assert checked > 10
    sample = with_features.sample(5)
    assert sample[keys.SCENE_FEATURE].shape == (5, D) and sample[keys.OBJECT_FEATURE].shape == (5, N, D)
    cfg = RiskWorldConfig.tiny(history_len=K, horizon=H, max_objects=N, visual_dim=D)
    out = make_riskworld(cfg).eval()(sample)
    assert torch.isfinite(out["pred", "risk_logit"]).all()


def test_cli_conv(tmp_path, capsys):
    root = _make_dataset(tmp_path, [("interactive", 5, 3, 1), ("collision", 4, 2, 1)])
    argv = ["--data", str(root), "--backbone", "conv", "--history-len", "2", "--no-progress"]
    report = main(argv)
    out = capsys.readouterr().out
    assert "2 clips cached" in out and "cache_size_per_clip" in out
    assert report.tag == "conv" and sorted(report.cached) == ["clip0", "clip1"]
    meta = json.loads((feature_dir(_clip_dirs(root)[0], "conv") / "meta.json").read_text())
    assert meta["feature_dim"] == 256 and meta["history_len"] == 2
    assert len(main(argv).skipped) == 2  # resumed: seeded weights, nothing to do
    data = ClipDataset.from_directory(
        root, "train", **{**SIZES, "history_len": 2}, progress=False, features="conv"
    )
    assert data.sample(2)[keys.OBJECT_FEATURE].shape == (2, N, 256)


def test_cli_reports_a_clip_without_frames(tmp_path, capsys):
    # As `python -m torchrl_riskworld.data.features` runs it: the user's error is one line, exit status 2.
    root = _make_dataset(tmp_path, [("interactive", 4, 2, 1)], render=False)
    with pytest.raises(SystemExit) as exit_info:
        run_main(main, ["--data", str(root), "--backbone", "conv", "--no-progress"], prog=PROG)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{PROG}: error: ") and "clip0: the clip has no RGB frames" in err
