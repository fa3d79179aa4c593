"""Clip storage and training windows: schema, a loop-by-loop reference, sampling, iteration, errors."""

import json
import math
from types import SimpleNamespace

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.data.clip_dataset import ClipDataset, iterate_windows
from torchrl_riskworld.data.clip_format import CorruptClipError, load_clip, save_clip
from torchrl_riskworld.data.frame_storage import (
    CLIP_INFO,
    INFO_CLIP,
    INFO_CLIP_LENGTH,
    INFO_CLIP_START,
    INFO_FRAME_INDEX,
    WindowSampler,
    window_index,
)
from torchrl_riskworld.data.windows import build_windows, observation_windows
from torchrl_riskworld.testing import make_dummy_clip

K, H, N = 4, 8, 5
RADIUS, DECAY = 30.0, 5.0
SIZES = dict(history_len=K, horizon=H, max_objects=N, radius=RADIUS, curve_decay=DECAY)

# (type, T, M, split, first frame number): lengths around K + H = 12, slot counts around N = 5.
CLIPS = [
    ("interactive", 25, 8, "train", 1),
    ("interactive", 6, 3, "train", 50),  # shorter than K + H: both ends at once
    ("collision", 14, 5, "train", 1),
    ("obstacle", 18, 8, "train", 7),
    ("non-interactive", 10, 4, "train", 1),
    ("interactive", 12, 4, "val", 1),
    ("collision", 9, 3, "test", 1),
]


def varied_clip(index, scenario_type, T, M, first_frame, split):
    """A dummy clip with a turning ego, varying speeds and headings, gaps, and shifted frame numbers."""
    g = torch.Generator().manual_seed(100 + index)
    td, annotation = make_dummy_clip(
        num_frames=T, num_actors=M, scenario_type=scenario_type, generator=g, name=f"clip{index}"
    )
    dt = 0.05
    heading = 0.5 * torch.sin(torch.arange(T) * 0.2 + index)  # [T] the ego turns
    speed = 8.0 + 6.0 * torch.rand(T, generator=g)
    step = speed.unsqueeze(-1) * torch.stack((torch.cos(heading), torch.sin(heading)), -1) * dt
    ego_xy = torch.tensor([3.0 * index, -2.0]) + torch.cumsum(step, 0)  # [T, 2]
    relative = td[keys.CLIP_ACTOR_XY] - td[keys.CLIP_EGO_XY].unsqueeze(1)
    td[keys.CLIP_ACTOR_XY] = ego_xy.unsqueeze(1) + relative
    td[keys.CLIP_EGO_XY] = ego_xy
    td[keys.CLIP_EGO_HEADING] = heading
    td[keys.CLIP_EGO_SPEED] = speed
    td[keys.CLIP_EGO_ACCELERATION] = torch.randn(T, generator=g)
    td[keys.CLIP_EGO_YAW_RATE] = 0.1 * torch.randn(T, generator=g)
    td[keys.CLIP_ACTOR_HEADING] = torch.randn(T, M, generator=g)
    td[keys.CLIP_ACTOR_VELOCITY] = 10 * torch.randn(T, M, 2, generator=g)
    gaps = torch.rand(T, M, generator=g) < 0.15
    gaps[:, 0] = False  # the risk actor stays (it must be present at the critical frame)
    td[keys.CLIP_ACTOR_PRESENT] = td[keys.CLIP_ACTOR_PRESENT] & ~gaps
    shift = first_frame - 1
    td[keys.CLIP_FRAME] = td[keys.CLIP_FRAME] + shift
    for name in ("event_interval", "behavior_window"):
        if getattr(annotation, name) is not None:
            setattr(annotation, name, [v + shift for v in getattr(annotation, name)])
    if annotation.critical_frame is not None:
        annotation.critical_frame += shift
    annotation.split = split
    return td, annotation


def write_dataset(root, clips=CLIPS):
    for index, (scenario_type, T, M, split, first) in enumerate(clips):
        td, annotation = varied_clip(index, scenario_type, T, M, first, split)
        save_clip(root / "clips" / scenario_type / annotation.name, td, annotation)
    return root


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("dataset"))


@pytest.fixture(scope="module")
def dataset(dataset_dir):
    return ClipDataset.from_directory(dataset_dir, "train", **SIZES, seed=0, progress=False)


# --- the reference: plain Python loops over the clip tensors ---------------------------------


def reference_window(td, annotation, i):
    """The window at frame index i of a clip, computed entry by entry."""
    T, M = td[keys.CLIP_ACTOR_ID].shape
    exy, eh = td[keys.CLIP_EGO_XY].tolist(), td[keys.CLIP_EGO_HEADING].tolist()
    speed = td[keys.CLIP_EGO_SPEED].tolist()
    axy, present = td[keys.CLIP_ACTOR_XY].tolist(), td[keys.CLIP_ACTOR_PRESENT].tolist()
    avel, ah = td[keys.CLIP_ACTOR_VELOCITY].tolist(), td[keys.CLIP_ACTOR_HEADING].tolist()
    length, width = td[keys.CLIP_ACTOR_LENGTH].tolist(), td[keys.CLIP_ACTOR_WIDTH].tolist()
    category, ids = td[keys.CLIP_ACTOR_CATEGORY].tolist(), td[keys.CLIP_ACTOR_ID][0].tolist()
    frames = td[keys.CLIP_FRAME].tolist()
    c, s = math.cos(eh[i]), math.sin(eh[i])

    def rotate(dx, dy):  # into the ego frame at t
        return c * dx + s * dy, -s * dx + c * dy

    candidates = []
    for m in range(M):
        d = math.hypot(axy[i][m][0] - exy[i][0], axy[i][m][1] - exy[i][1])
        if present[i][m] and d <= RADIUS:
            candidates.append((d, m))
    candidates = sorted(candidates)[:N]
    F = len(keys.OBJECT_STATE_FIELDS)
    out = {
        "state": torch.zeros(N, F),
        "history": torch.zeros(N, K, F),
        "history_mask": torch.zeros(N, K, dtype=torch.bool),
        "mask": torch.zeros(N, dtype=torch.bool),
        "id": torch.full((N,), -1),
        "box": torch.zeros(N, 4),
        "xy": torch.zeros(N, H, 2),
        "dist": torch.zeros(N, H),
        "future_mask": torch.zeros(N, H, dtype=torch.bool),
        "risk": torch.zeros(N),
        "curve": torch.zeros(N, H),
        "ego_history": torch.zeros(K, 3),
        "ego_history_mask": torch.zeros(K, dtype=torch.bool),
    }
    risk_slot = ids.index(annotation.risk_actor_ids[0]) if annotation.risk_actor_ids else -1
    t = frames[i]
    for n, (_, m) in enumerate(candidates):
        out["mask"][n] = True
        out["id"][n] = ids[m]
        out["box"][n] = td[keys.CLIP_ACTOR_BOX][i, m]
        for j in range(K):
            f = i - K + 1 + j
            if 0 <= f < T and present[f][m]:
                x, y = rotate(axy[f][m][0] - exy[f][0], axy[f][m][1] - exy[f][1])
                ego_v = (speed[f] * math.cos(eh[f]), speed[f] * math.sin(eh[f]))
                vx, vy = rotate(avel[f][m][0] - ego_v[0], avel[f][m][1] - ego_v[1])
                one_hot = [float(category[f][m] == q) for q in range(len(keys.OBJECT_CATEGORIES))]
                row = [
                    x,
                    y,
                    vx,
                    vy,
                    math.cos(ah[f][m] - eh[i]),
                    math.sin(ah[f][m] - eh[i]),
                    length[f][m],
                    width[f][m],
                    *one_hot,
                ]
                out["history"][n, j] = torch.tensor(row)
                out["history_mask"][n, j] = True
        out["state"][n] = out["history"][n, K - 1]
        is_risk = m == risk_slot
        if is_risk:
            kind = annotation.scenario_type
            window = annotation.behavior_window
            active = kind == "collision" or (
                kind in ("interactive", "obstacle") and window[0] <= t <= window[1]
            )
            out["risk"][n] = float(active)
        for k in range(1, H + 1):
            f = i + k
            if f < T and present[f][m]:
                x, y = rotate(axy[f][m][0] - exy[f][0], axy[f][m][1] - exy[f][1])
                out["xy"][n, k - 1] = torch.tensor([x, y])
                out["dist"][n, k - 1] = math.hypot(x, y)
                out["future_mask"][n, k - 1] = True
                if is_risk and annotation.event_interval is not None:
                    a, b = annotation.event_interval
                    if a - H <= t + k <= b:
                        out["curve"][n, k - 1] = math.exp(-max(a - (t + k), 0) / DECAY)
    ego = (td[keys.CLIP_EGO_SPEED], td[keys.CLIP_EGO_ACCELERATION], td[keys.CLIP_EGO_YAW_RATE])
    for j in range(K):
        f = i - K + 1 + j
        if f >= 0:
            out["ego_history"][j] = torch.tensor([float(v[f]) for v in ego])
            out["ego_history_mask"][j] = True
    return out


def assert_matches_reference(window, clips):
    """``window``: one window (batch size []); ``clips``: the dataset's (td, annotation) by clip index."""
    td, annotation = clips[int(window[keys.WINDOW_CLIP])]
    i = int(window[keys.WINDOW_FRAME_INDEX])
    ref = reference_window(td, annotation, i)
    close = dict(atol=1e-4, rtol=1e-4)
    assert int(window[keys.WINDOW_FRAME]) == int(td[keys.CLIP_FRAME][i])
    assert torch.equal(window[keys.OBJECT_MASK], ref["mask"])
    assert torch.equal(window[keys.OBJECT_ID], ref["id"])
    assert torch.equal(window[keys.OBJECT_HISTORY_MASK], ref["history_mask"])
    assert torch.equal(window[keys.FUTURE_MASK], ref["future_mask"])
    assert torch.equal(window[keys.EGO_HISTORY_MASK], ref["ego_history_mask"])
    torch.testing.assert_close(window[keys.OBJECT_STATE], ref["state"], **close)
    torch.testing.assert_close(window[keys.OBJECT_HISTORY], ref["history"], **close)
    torch.testing.assert_close(window[keys.OBJECT_BOX], ref["box"], **close)
    torch.testing.assert_close(window[keys.TARGET_XY], ref["xy"], **close)
    torch.testing.assert_close(window[keys.TARGET_DIST], ref["dist"], **close)
    torch.testing.assert_close(window[keys.TARGET_RISK], ref["risk"])
    torch.testing.assert_close(window[keys.TARGET_CURVE], ref["curve"], **close)
    torch.testing.assert_close(window[keys.EGO_HISTORY], ref["ego_history"], **close)
    torch.testing.assert_close(window[keys.EGO_STATE], ref["ego_history"][-1], **close)
    assert int(window[keys.SCENARIO_TYPE]) == keys.SCENARIO_TYPES.index(annotation.scenario_type)
    critical = -1 if annotation.critical_frame is None else annotation.critical_frame
    assert int(window[keys.WINDOW_CRITICAL_FRAME]) == critical


@pytest.fixture(scope="module")
def clips(dataset):
    return [load_clip(path) for path in dataset.clip_dirs]


# --- schema -----------------------------------------------------------------------------------


def test_window_schema(dataset):
    B, F, F_ego = 6, len(keys.OBJECT_STATE_FIELDS), len(keys.EGO_STATE_FIELDS)
    td = dataset.sample(B)
    expected = {
        keys.OBJECT_STATE: ([B, N, F], torch.float32),
        keys.OBJECT_HISTORY: ([B, N, K, F], torch.float32),
        keys.OBJECT_HISTORY_MASK: ([B, N, K], torch.bool),
        keys.OBJECT_MASK: ([B, N], torch.bool),
        keys.OBJECT_BOX: ([B, N, 4], torch.float32),
        keys.OBJECT_ID: ([B, N], torch.int64),
        keys.EGO_STATE: ([B, F_ego], torch.float32),
        keys.EGO_HISTORY: ([B, K, F_ego], torch.float32),
        keys.EGO_HISTORY_MASK: ([B, K], torch.bool),
        keys.SCENARIO_TYPE: ([B], torch.int64),
        keys.TARGET_RISK: ([B, N], torch.float32),
        keys.TARGET_XY: ([B, N, H, 2], torch.float32),
        keys.TARGET_DIST: ([B, N, H], torch.float32),
        keys.TARGET_CURVE: ([B, N, H], torch.float32),
        keys.FUTURE_MASK: ([B, N, H], torch.bool),
        keys.WINDOW_CLIP: ([B], torch.int64),
        keys.WINDOW_FRAME: ([B], torch.int64),
        keys.WINDOW_FRAME_INDEX: ([B], torch.int64),
        keys.WINDOW_ANCHOR: ([B], torch.int64),
        keys.WINDOW_VALID: ([B, K + H], torch.bool),
    }
    assert td.batch_size == torch.Size([B])
    for key, (shape, dtype) in expected.items():
        assert list(td[key].shape) == shape, key
        assert td[key].dtype == dtype, key
    assert td["index"].shape == (B, K + H)  # the buffer's own info
    assert CLIP_INFO not in td.keys()
    # the last history frame is the state, and the state's candidates are those of the mask
    assert torch.equal(td[keys.OBJECT_HISTORY][:, :, -1], td[keys.OBJECT_STATE])
    assert torch.equal(td[keys.OBJECT_HISTORY_MASK][:, :, -1], td[keys.OBJECT_MASK])


def test_storage_holds_one_item_per_frame_padded_to_the_largest_clip(dataset):
    train = [c for c in CLIPS if c[3] == "train"]
    assert dataset.num_frames == len(dataset) == sum(c[1] for c in train)
    assert dataset.num_slots == max(c[2] for c in train)
    frames = dataset.storage[:]
    assert frames[keys.CLIP_ACTOR_PRESENT].shape == (dataset.num_frames, dataset.num_slots)
    short = frames[INFO_CLIP] == dataset.clip_types.index("non-interactive")  # a clip with M = 4 < 8
    assert not frames[keys.CLIP_ACTOR_PRESENT][short][:, 4:].any()
    assert (frames[keys.CLIP_ACTOR_ID][short][:, 4:] == -1).all()
    assert torch.equal(frames[INFO_CLIP_START] + frames[INFO_FRAME_INDEX], torch.arange(dataset.num_frames))
    assert torch.equal(frames[INFO_CLIP_LENGTH], dataset.clip_lengths[frames[INFO_CLIP]])
    assert sorted(dataset.clip_names) == sorted(f"clip{i}" for i, c in enumerate(CLIPS) if c[3] == "train")


# --- values -----------------------------------------------------------------------------------


def test_every_window_matches_the_loop_reference(dataset, clips):
    starts = ends = 0
    for batch in dataset.iterate_windows(batch_size=32):
        for b in range(batch.batch_size[0]):
            window = batch[b]
            assert_matches_reference(window, clips)
            starts += int(not window[keys.EGO_HISTORY_MASK].all())
            ends += int(not window[keys.WINDOW_VALID][K:].all())
    assert starts == 3 * 5  # K - 1 = 3 frames at the start of each of the 5 clips
    assert ends == sum(min(c[1], H) for c in CLIPS if c[3] == "train")  # frames within H of their clip's end


def test_sampled_windows_match_the_reference(dataset, clips):
    td = dataset.sample(16)
    for b in range(16):
        assert_matches_reference(td[b], clips)
    assert torch.equal(
        td[keys.WINDOW_ANCHOR], dataset.clip_starts[td[keys.WINDOW_CLIP]] + td[keys.WINDOW_FRAME_INDEX]
    )


def test_clip_edges_mask_and_never_leak(dataset, clips):
    # the first frame of each clip, the last frame of each clip (the next clip follows in storage)
    first = dataset.clip_starts
    last = dataset.clip_starts + dataset.clip_lengths - 1
    for anchors in (first, last):
        td = dataset.windows(anchors)
        for b in range(td.batch_size[0]):
            assert_matches_reference(td[b], clips)
    start, end = dataset.windows(first), dataset.windows(last)
    assert not start[keys.EGO_HISTORY_MASK][:, :-1].any()
    assert not start[keys.OBJECT_HISTORY_MASK][:, :, :-1].any()
    assert (start[keys.OBJECT_HISTORY][:, :, :-1] == 0).all()
    assert not end[keys.FUTURE_MASK].any()  # nothing after a clip's last frame
    for key in (keys.TARGET_XY, keys.TARGET_DIST, keys.TARGET_CURVE):
        assert (end[key] == 0).all(), key
    assert not end[keys.WINDOW_VALID][:, K:].any()
    # even frames fetched without clamping (running into the next clip) are masked out
    naive = dataset.storage[torch.arange(-(K - 1), H + 1) + last[:-1].unsqueeze(-1)]  # [C - 1, K + H]
    leaked = build_windows(naive, **SIZES)
    assert not leaked[keys.FUTURE_MASK].any() and (leaked[keys.TARGET_XY] == 0).all()
    assert (leaked == end[:-1]).exclude(keys.WINDOW_VALID).all()


def test_candidates_within_radius_nearest_first_capped(dataset):
    capped = padded = 0
    frames = dataset.storage[:]
    for batch in dataset.iterate_windows(batch_size=64):
        mask = batch[keys.OBJECT_MASK]
        dist = torch.linalg.vector_norm(batch[keys.OBJECT_STATE][..., :2], dim=-1)
        assert (dist[mask] <= RADIUS + 1e-4).all()
        assert (mask[:, 1:] <= mask[:, :-1]).all()  # valid candidates first
        gaps = dist[:, 1:] - dist[:, :-1]
        assert (gaps[mask[:, 1:]] >= -1e-4).all()  # nearest first
        assert (batch[keys.OBJECT_ID][~mask] == -1).all()
        assert (batch[keys.OBJECT_STATE][~mask] == 0).all() and (batch[keys.OBJECT_BOX][~mask] == 0).all()
        assert not batch[keys.OBJECT_HISTORY_MASK][~mask].any() and not batch[keys.FUTURE_MASK][~mask].any()
        # how many were eligible at t: the candidates are min(N, eligible)
        at = frames[batch[keys.WINDOW_ANCHOR]]
        rel = at[keys.CLIP_ACTOR_XY] - at[keys.CLIP_EGO_XY].unsqueeze(1)
        eligible = (at[keys.CLIP_ACTOR_PRESENT] & (torch.linalg.vector_norm(rel, dim=-1) <= RADIUS)).sum(-1)
        assert torch.equal(mask.sum(-1), eligible.clamp_max(N))
        capped += int((eligible > N).sum())
        padded += int((eligible < N).sum())
    assert capped and padded  # both cases are exercised


# --- sampling ---------------------------------------------------------------------------------


def test_window_sampler_stays_inside_the_clip(dataset):
    sampler = WindowSampler(K, H, seed=1)
    frames = dataset.storage[:]
    for _ in range(20):
        index, info = sampler.sample(dataset.storage, 64)
        anchor = info[keys.WINDOW_ANCHOR]
        assert index.shape == info[keys.WINDOW_VALID].shape == (64, K + H)
        assert torch.equal(index[:, K - 1], anchor)
        clip = frames[INFO_CLIP][anchor]
        start, length = dataset.clip_starts[clip], dataset.clip_lengths[clip]
        assert ((index >= start.unsqueeze(-1)) & (index < (start + length).unsqueeze(-1))).all()
        wanted = frames[INFO_FRAME_INDEX][anchor].unsqueeze(-1) + torch.arange(-(K - 1), H + 1)
        assert torch.equal(info[keys.WINDOW_VALID], (wanted >= 0) & (wanted < length.unsqueeze(-1)))
        assert torch.equal(
            index[info[keys.WINDOW_VALID]], (start.unsqueeze(-1) + wanted)[info[keys.WINDOW_VALID]]
        )


def test_window_index_clamps():
    index, valid = window_index(
        torch.tensor([0, 5]),
        torch.tensor([0, 2]),
        torch.tensor([3, 3]),
        torch.tensor([0, 3]),
        history_len=2,
        horizon=2,
    )
    assert index.tolist() == [[0, 0, 1, 2], [4, 5, 5, 5]]
    assert valid.tolist() == [[False, True, True, True], [True, True, False, False]]


def test_sampling_is_reproducible(dataset_dir, dataset):
    again = ClipDataset.from_directory(dataset_dir, "train", **SIZES, seed=0, progress=False)
    other = ClipDataset.from_directory(dataset_dir, "train", **SIZES, seed=1, progress=False)
    fresh = ClipDataset.from_directory(dataset_dir, "train", **SIZES, seed=0, progress=False)
    a, b, c = fresh.sample(32), again.sample(32), other.sample(32)
    assert torch.equal(a[keys.WINDOW_ANCHOR], b[keys.WINDOW_ANCHOR]) and (a == b).all()
    assert not torch.equal(a[keys.WINDOW_ANCHOR], c[keys.WINDOW_ANCHOR])
    # the sampler's state restores the stream
    state = fresh.sampler.state_dict()
    first = fresh.sample(8)[keys.WINDOW_ANCHOR]
    fresh.sampler.load_state_dict(state)
    assert torch.equal(fresh.sample(8)[keys.WINDOW_ANCHOR], first)


def test_sampler_dumps_and_loads(tmp_path, dataset):
    sampler = WindowSampler(K, H, seed=3)
    sampler.dumps(tmp_path / "sampler")
    first = sampler.sample(dataset.storage, 5)[0]
    restored = WindowSampler(1, 1)
    restored.loads(tmp_path / "sampler")
    assert (restored.history_len, restored.horizon) == (K, H)
    assert torch.equal(restored.sample(dataset.storage, 5)[0], first)
    with pytest.raises(ValueError):
        WindowSampler(K, H, seed=0, generator=torch.Generator())


def test_buffer_generator_drives_a_sampler_without_its_own(dataset):
    sampler = WindowSampler(K, H)
    sampler._rng = torch.Generator().manual_seed(5)  # what TensorDictReplayBuffer(generator=...) sets
    first = sampler.sample(dataset.storage, 6)[1][keys.WINDOW_ANCHOR]
    sampler._rng = torch.Generator().manual_seed(5)
    assert torch.equal(sampler.sample(dataset.storage, 6)[1][keys.WINDOW_ANCHOR], first)


# --- iteration --------------------------------------------------------------------------------


def test_iterator_visits_every_frame_once_in_order(dataset):
    seen = []
    sizes = []
    for batch in iterate_windows(dataset, batch_size=10):
        sizes.append(batch.batch_size[0])
        seen += list(
            zip(batch[keys.WINDOW_CLIP].tolist(), batch[keys.WINDOW_FRAME_INDEX].tolist(), strict=True)
        )
    expected = [(c, i) for c, T in enumerate(dataset.clip_lengths.tolist()) for i in range(T)]
    assert seen == expected
    assert sizes[:-1] == [10] * (len(sizes) - 1) and sizes[-1] == dataset.num_frames - 10 * (len(sizes) - 1)
    with pytest.raises(ValueError):
        next(dataset.iterate_windows(0))


def test_flat_index_and_windows_at_given_frames(dataset):
    anchor = dataset.flat_index(torch.tensor([0, 2]), torch.tensor([3, 0]))
    td = dataset.windows(anchor)
    assert td[keys.WINDOW_CLIP].tolist() == [0, 2] and td[keys.WINDOW_FRAME_INDEX].tolist() == [3, 0]
    with pytest.raises(IndexError):
        dataset.flat_index(1, int(dataset.clip_lengths[1]))
    with pytest.raises(IndexError):
        dataset.windows(torch.tensor([dataset.num_frames]))


def test_observation_windows_are_the_dataset_windows_without_targets(dataset, clips):
    inputs = [
        keys.OBJECT_STATE,
        keys.OBJECT_HISTORY,
        keys.OBJECT_HISTORY_MASK,
        keys.OBJECT_MASK,
        keys.OBJECT_ID,
        keys.OBJECT_BOX,
        keys.EGO_STATE,
        keys.EGO_HISTORY,
        keys.EGO_HISTORY_MASK,
    ]
    for c in (0, 1, 3):
        td, _ = clips[c]
        T = td.batch_size[0]
        live = observation_windows(td, torch.arange(T), history_len=K, max_objects=N, radius=RADIUS)
        stored = dataset.windows(dataset.flat_index(c, torch.arange(T)))
        assert set(live.keys(True, True)) == set(inputs)
        for key in inputs:
            torch.testing.assert_close(live[key], stored[key], msg=lambda m, key=key: f"{key}: {m}")
        # Causal: the window at t of the clip cut after t is the same.
        t = T // 2
        cut = observation_windows(td[: t + 1], history_len=K, max_objects=N, radius=RADIUS)
        for key in inputs:
            torch.testing.assert_close(cut[key][0], live[key][t])


def test_observation_windows_of_a_clip_without_actors(clips):
    td, _ = clips[0]
    empty = td.exclude(keys.ACTORS)
    for key, value in td.get(keys.ACTORS).items():
        empty.set((keys.ACTORS, key), value[:, :0])
    live = observation_windows(empty, history_len=K, max_objects=N)
    assert live.batch_size == (1,) and not live[keys.OBJECT_MASK].any()
    assert (live[keys.OBJECT_ID] == -1).all() and (live[keys.OBJECT_STATE] == 0).all()


def test_observation_windows_refuse_bad_frames(clips):
    td, _ = clips[0]
    with pytest.raises(IndexError):
        observation_windows(td, torch.tensor([td.batch_size[0]]), history_len=K, max_objects=N)
    with pytest.raises(ValueError, match="history_len"):
        observation_windows(td, history_len=0, max_objects=N)


def test_build_windows_checks_the_frame_shape(dataset):
    with pytest.raises(ValueError, match="K\\+H"):
        build_windows(dataset.storage[:4].unsqueeze(0), **SIZES)


# --- splits and errors ------------------------------------------------------------------------


def test_split_filtering(dataset_dir, tmp_path):
    for split in ("val", "test"):
        data = ClipDataset.from_directory(dataset_dir, split, **SIZES, progress=False)
        wanted = [(f"clip{i}", c[1]) for i, c in enumerate(CLIPS) if c[3] == split]
        assert [(a.name, int(T)) for a, T in zip(data.annotations, data.clip_lengths, strict=True)] == wanted
        assert all(a.split == split for a in data.annotations)
    everything = ClipDataset.from_directory(dataset_dir, None, **SIZES, progress=False)
    assert everything.num_frames == sum(c[1] for c in CLIPS)
    # clips without a split in their annotation take the one split.json lists
    root = tmp_path / "unsplit"
    for index, (kind, T, M, _split, first) in enumerate(CLIPS[:3]):
        td, annotation = varied_clip(index, kind, T, M, first, None)
        save_clip(root / "clips" / kind / annotation.name, td, annotation)
    (root / "split.json").write_text(
        json.dumps({"layouts": {}, "clips": {"clip0": "val", "clip1": "train", "clip2": "val"}})
    )
    assert ClipDataset.from_directory(root, "val", **SIZES, progress=False).clip_names == ["clip2", "clip0"]


def test_errors_name_the_directory(tmp_path, dataset_dir):
    with pytest.raises(ValueError, match=str(tmp_path / "missing")):
        ClipDataset.from_directory(tmp_path / "missing", **SIZES)
    with pytest.raises(ValueError, match=f"{tmp_path}: no clips"):
        ClipDataset.from_directory(tmp_path, **SIZES)
    (tmp_path / "clips" / "interactive").mkdir(parents=True)
    with pytest.raises(ValueError, match=f"{tmp_path}: no clips"):
        ClipDataset.from_directory(tmp_path, **SIZES)
    root = write_dataset(tmp_path / "only_train", CLIPS[:2])
    with pytest.raises(ValueError, match=f"{root}: no clips of split 'test'"):
        ClipDataset.from_directory(root, "test", **SIZES)
    with pytest.raises(ValueError, match="split must be"):
        ClipDataset.from_directory(root, "training", **SIZES)


def test_corrupt_clip_names_the_file(tmp_path):
    root = write_dataset(tmp_path / "data", CLIPS[:2])
    tensor_file = root / "clips" / "interactive" / "clip1" / "actors" / "xy.memmap"
    tensor_file.write_bytes(tensor_file.read_bytes()[:10])
    with pytest.raises(CorruptClipError, match=f"{tensor_file}: truncated"):
        ClipDataset.from_directory(root, "train", **SIZES, progress=False)


@pytest.mark.parametrize("name", ["history_len", "horizon", "max_objects"])
def test_sizes_below_one_are_refused(dataset_dir, name):
    with pytest.raises(ValueError, match=name):
        ClipDataset.from_directory(dataset_dir, "train", **{**SIZES, name: 0})
    with pytest.raises(ValueError, match=name):
        build_windows(None, **{**SIZES, name: 0})


# --- construction options and the model -------------------------------------------------------


def test_scratch_dir_chunks_and_config(dataset_dir, tmp_path):
    cfg = SimpleNamespace(history_len=K, horizon=H, max_objects=N, curve_decay=DECAY, batch_size=7)
    data = ClipDataset.from_config(
        dataset_dir,
        cfg,
        "train",
        radius=RADIUS,
        scratch_dir=tmp_path / "scratch",
        chunk_frames=10,
        progress=True,
    )
    assert any((tmp_path / "scratch").rglob("*.memmap"))
    assert data.sample().batch_size == torch.Size([7])
    reference = ClipDataset.from_directory(dataset_dir, "train", **SIZES, progress=False)
    assert (data.storage[:] == reference.storage[:]).all()  # chunking changes nothing
    real = ClipDataset.from_config(dataset_dir, RiskWorldConfig.tiny(), "val", progress=False)
    assert (real.history_len, real.horizon, real.max_objects, real.radius) == (4, 8, 8, 50.0)


def test_riskworld_runs_on_a_sampled_window(dataset):
    cfg = RiskWorldConfig.tiny(use_world_features=False, history_len=K, horizon=H, max_objects=N)
    model = make_riskworld(cfg).eval()
    td = model(dataset.sample(4))
    assert td["pred", "risk_logit"].shape == (4, N)
    assert td["pred", "xy"].shape == (4, N, H, 2)
    assert torch.isfinite(td["pred", "risk_logit"]).all()


def test_unobserved_values_never_reach_the_window(dataset):
    index, _ = dataset.sampler.sample(dataset.storage, 16)
    frames = dataset.storage.get(index)
    absent = ~frames[keys.CLIP_ACTOR_PRESENT]
    for key in (keys.CLIP_ACTOR_XY, keys.CLIP_ACTOR_VELOCITY, keys.CLIP_ACTOR_HEADING, keys.CLIP_ACTOR_BOX):
        value = frames[key]
        value[absent] = math.nan
    clean = build_windows(dataset.storage.get(index), **SIZES)
    dirty = build_windows(frames, **SIZES)
    assert (clean == dirty).all()


# --- the ego's logged future actions (read by action-conditioned models only) ------------------


def test_ego_future_action_is_the_logged_action_after_t(dataset, clips):
    checked = 0
    for batch in dataset.iterate_windows(batch_size=32):
        assert batch[keys.EGO_FUTURE_ACTION].shape == (batch.batch_size[0], H, len(keys.EGO_ACTION_FIELDS))
        for b in range(batch.batch_size[0]):
            td, _ = clips[int(batch[keys.WINDOW_CLIP][b])]
            i, T = int(batch[keys.WINDOW_FRAME_INDEX][b]), td.batch_size[0]
            acceleration, yaw_rate = (
                td[keys.CLIP_EGO_ACCELERATION].tolist(),
                td[keys.CLIP_EGO_YAW_RATE].tolist(),
            )
            expected = torch.zeros(H, 2)
            for k in range(1, H + 1):  # the action of step k is what the ego did from t+k-1 to t+k
                if i + k < T:
                    expected[k - 1] = torch.tensor([acceleration[i + k], yaw_rate[i + k]])
            torch.testing.assert_close(batch[keys.EGO_FUTURE_ACTION][b], expected)
            # zero exactly where the window runs past the clip's end
            beyond = ~batch[keys.WINDOW_VALID][b, K:]
            assert (batch[keys.EGO_FUTURE_ACTION][b][beyond] == 0).all()
            checked += int(beyond.any())
    assert checked == sum(min(c[1], H) for c in CLIPS if c[3] == "train")


def test_only_an_action_conditioned_model_reads_the_future_action(dataset):
    window = dataset.sample(4)
    inputs = window.exclude(
        keys.TARGET, keys.WINDOW
    )  # with the logged actions (evaluation.predict drops them)
    assert keys.EGO_FUTURE_ACTION in inputs.keys(True)
    cfg = RiskWorldConfig.tiny(use_world_features=False, history_len=K, horizon=H, max_objects=N)
    paper = make_riskworld(cfg).eval()  # action_dim=0: the key is not among its inputs
    assert keys.EGO_FUTURE_ACTION not in paper.in_keys
    changed = inputs.clone().set(keys.EGO_FUTURE_ACTION, torch.randn(4, H, 2))
    torch.testing.assert_close(paper(inputs.clone())[keys.RISK_LOGIT], paper(changed)[keys.RISK_LOGIT])
    torch.testing.assert_close(
        paper(inputs.exclude(keys.EGO_FUTURE_ACTION))[keys.RISK_LOGIT], paper(inputs.clone())[keys.RISK_LOGIT]
    )
    conditioned = make_riskworld(cfg.replace(action_dim=2)).eval()
    assert not torch.allclose(conditioned(inputs.clone())[keys.PRED_XY], conditioned(changed)[keys.PRED_XY])
