"""Training windows sampled through plain TorchRL replay buffers built on ``ClipDataset.storage``.

``WindowSampler`` is a TorchRL ``Sampler``: any ``TensorDictReplayBuffer`` over the dataset's frame storage
samples the same windows as ``ClipDataset.sample``. TorchRL's own ``SliceSampler`` also works on that
storage as it is (``slice_len = K + H``, ``traj_key = ("clip_info", "clip")``), but it never anchors a window
at a clip's first K-1 or last H frames, where ``WindowSampler`` clamps the window and masks the frames
outside the clip; these tests pin that difference down.
"""

import pytest
import torch
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import SliceSampler

from torchrl_riskworld import keys
from torchrl_riskworld.data import ClipDataset, WindowSampler, WindowTransform
from torchrl_riskworld.data.frame_storage import INFO_CLIP, INFO_FRAME_INDEX
from torchrl_riskworld.testing import make_dummy_dataset

K, H, N, T = 3, 4, 4, 12  # history, horizon, candidates, frames per clip


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = make_dummy_dataset(tmp_path_factory.mktemp("windows") / "data", num_frames=T, num_actors=3)
    return ClipDataset.from_directory(
        root, "train", history_len=K, horizon=H, max_objects=N, curve_decay=5.0, seed=0, progress=False
    )


def _transform(data):
    return WindowTransform(history_len=K, horizon=H, max_objects=N, curve_decay=data.curve_decay)


def _assert_same_windows(sampled, expected):
    sampled = sampled.exclude("index")  # the buffer's own bookkeeping
    assert set(sampled.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert torch.equal(sampled.get(key), expected.get(key)), key


def test_a_plain_replay_buffer_with_the_window_sampler_samples_the_datasets_windows(data):
    buffer = TensorDictReplayBuffer(
        storage=data.storage, sampler=WindowSampler(K, H, seed=0), transform=_transform(data), batch_size=16
    )
    windows = buffer.sample()
    assert windows.batch_size == torch.Size([16])
    assert windows[keys.OBJECT_HISTORY].shape == (16, N, K, windows[keys.OBJECT_HISTORY].shape[-1])
    _assert_same_windows(windows, data.windows(windows[keys.WINDOW_ANCHOR]))
    # the same generator seed as the dataset's own buffer: the same anchors
    assert torch.equal(windows[keys.WINDOW_ANCHOR], data.sample(16)[keys.WINDOW_ANCHOR])


def test_slice_sampler_on_the_clip_storage_never_anchors_at_a_clip_edge(data):
    torch.manual_seed(0)  # SliceSampler draws from torch's global generator
    slices = 64
    buffer = TensorDictReplayBuffer(
        storage=data.storage,
        sampler=SliceSampler(slice_len=K + H, traj_key=INFO_CLIP),
        batch_size=slices * (K + H),
    )
    frames = buffer.sample()  # flat: [slices * (K+H)] frames, each slice K+H consecutive frames of one clip
    windows = _transform(data)(frames.reshape(slices, K + H))
    assert windows.batch_size == torch.Size([slices])
    _assert_same_windows(windows, data.windows(windows[keys.WINDOW_ANCHOR]))
    # Every window lies whole inside its clip: anchors only at frames K-1 ... T-H-1.
    anchor_frame = data.storage[windows[keys.WINDOW_ANCHOR]].get(INFO_FRAME_INDEX)
    assert bool(windows[keys.WINDOW_VALID].all())
    assert int(anchor_frame.min()) >= K - 1 and int(anchor_frame.max()) <= T - H - 1

    # WindowSampler anchors at every frame, the edges included, with the frames outside the clip masked.
    anchors = WindowSampler(K, H, seed=0).sample(data.storage, 512)[1][keys.WINDOW_ANCHOR]
    frame = data.storage[anchors].get(INFO_FRAME_INDEX)
    assert set(frame.tolist()) == set(range(T))
    edge = (frame < K - 1) | (frame > T - H - 1)
    assert not bool(data.windows(anchors[edge])[keys.WINDOW_VALID].all(-1).any())
