"""A split's clips in a TorchRL replay buffer that samples training windows (:class:`ClipDataset`).

Every frame is one item of a :class:`~torchrl.data.LazyMemmapStorage` (``frame_storage``); windows are built
when sampled (``windows``). Storage, windows and errors are described in ``docs/data.md``.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from torchrl_riskworld.data.clip_format import save_clip
    >>> from torchrl_riskworld.testing import make_dummy_clip
    >>> tmp = tempfile.TemporaryDirectory()
    >>> root = Path(tmp.name)
    >>> for i, kind in enumerate(("interactive", "collision")):
    ...     td, annotation = make_dummy_clip(num_frames=30, num_actors=4, scenario_type=kind, name=f"clip{i}")
    ...     annotation.split = "train"
    ...     _ = save_clip(root / "clips" / kind / annotation.name, td, annotation)
    >>> data = ClipDataset.from_directory(root, "train", history_len=4, horizon=8, max_objects=6,
    ...                                   curve_decay=20.0, seed=0, progress=False)
    >>> data.num_frames, data.clip_names
    (60, ['clip1', 'clip0'])
    >>> windows = data.sample(5)
    >>> windows["objects", "history"].shape, windows["target", "future_mask"].shape
    (torch.Size([5, 6, 4, 14]), torch.Size([5, 6, 8]))
    >>> sum(batch.batch_size[0] for batch in data.iterate_windows(batch_size=16))
    60
    >>> tmp.cleanup()
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, find_clips, load_clip
from torchrl_riskworld.data.feature_cache import load_feature_meta, load_features
from torchrl_riskworld.data.frame_storage import WindowSampler, _check_sizes, _frame_items
from torchrl_riskworld.data.perception import check_perception
from torchrl_riskworld.data.scratch import make_scratch_dir
from torchrl_riskworld.data.windows import WindowTransform


def _check_feature_caches(
    clip_dirs: list[Path], tag: str | None, history_len: int
) -> tuple[int | None, torch.dtype]:
    # Pass 1 for the features: every clip has a cache of the same K, D_v and dtype (metadata only).
    if tag is None:
        return None, torch.float32
    metas = [load_feature_meta(path, tag) for path in clip_dirs]
    for path, meta in zip(clip_dirs, metas, strict=True):
        if meta["history_len"] != history_len:
            raise ValueError(
                f"{path}: feature cache {tag!r} was computed over K={meta['history_len']} frames, the "
                f"windows use history_len={history_len}; re-cache with --history-len {history_len}"
            )
        for name in ("feature_dim", "dtype"):
            if meta[name] != metas[0][name]:
                raise ValueError(
                    f"{path}: feature cache {tag!r} has {name} {meta[name]}, "
                    f"{clip_dirs[0]} has {metas[0][name]}"
                )
    return metas[0]["feature_dim"], getattr(torch, metas[0]["dtype"])


def _write_features(
    storage: LazyMemmapStorage,
    path: Path,
    tag: str,
    td: TensorDictBase,
    *,
    start: int,
    slots: int,
    dtype: torch.dtype,
) -> None:
    # One clip's cache -> its T items of the feature storage (actor slots padded with zeros to `slots`).
    T, M = td.get(keys.CLIP_ACTOR_ID).shape
    scene, objects, _, _ = load_features(path, tag, num_frames=T, num_slots=M)  # [T, D_v], [T, M, D_v]
    if M < slots:
        objects = torch.cat((objects, objects.new_zeros(T, slots - M, objects.shape[-1])), dim=1)
    items = TensorDict(
        {keys.SCENE_FEATURE: scene.to(dtype), keys.OBJECT_FEATURE: objects.to(dtype)}, batch_size=[T]
    )
    storage.set(torch.arange(start, start + T), items)


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, unit="clip", desc="loading clips")


def _size_clips(clip_dirs: list[Path]) -> tuple[list[int], int, list[ClipAnnotation]]:
    # Pass 1: validate every clip (digests included) and size the storage: T of each clip, the largest M
    # (at least 1) and the annotations; memory maps only, dropped at once.
    lengths, slots, annotations = [], 1, []
    for path in clip_dirs:
        td, annotation = load_clip(path)
        lengths.append(td.batch_size[0])
        slots = max(slots, td.get(keys.CLIP_ACTOR_ID).shape[1])
        annotations.append(annotation)
        del td
    return lengths, slots, annotations


def _scratch_path(scratch_dir: str | os.PathLike | None) -> Path:
    """The directory of the memory maps, created: ``scratch_dir``, else a fresh temporary one of this
    process (``data.scratch``: removed at exit, swept by a later run if this one is killed)."""
    if scratch_dir is None:
        return make_scratch_dir()
    scratch = Path(scratch_dir)
    scratch.mkdir(parents=True, exist_ok=True)
    return scratch


def _make_buffer(
    total: int,
    scratch: Path,
    transform: WindowTransform,
    sampler: WindowSampler,
    batch_size: int | None,
    features: str | None,
    scratch_dir: str | os.PathLike | None,
) -> TensorDictReplayBuffer:
    # The frame storage (memory maps in `scratch`, removed with the storage when they are a temporary
    # directory) in a replay buffer with the
    # window sampler and transform; with `features`, a second storage fetched at the anchors only
    # (build_windows).
    cleanup = scratch_dir is None  # a temporary directory of ours
    storage = LazyMemmapStorage(total, scratch_dir=scratch, existsok=True, auto_cleanup=cleanup)
    if features is not None:
        transform.feature_storage = LazyMemmapStorage(
            total, scratch_dir=scratch / "features", existsok=True, auto_cleanup=cleanup
        )
    return TensorDictReplayBuffer(
        storage=storage, sampler=sampler, transform=transform, batch_size=batch_size
    )


def _write_frames(
    buffer: TensorDictReplayBuffer,
    feature_storage: LazyMemmapStorage | None,
    clip_dirs: list[Path],
    lengths: list[int],
    slots: int,
    chunk_frames: int,
    progress: bool,
    features: str | None,
    feature_dtype: torch.dtype,
) -> None:
    # Pass 2: write the frames with `extend`, about `chunk_frames` at a time (and each clip's cached
    # features).
    bar = _progress(len(clip_dirs), progress)
    pending: list[TensorDict] = []
    pending_frames = start = 0
    try:
        for clip, path in enumerate(clip_dirs):
            td, annotation = load_clip(path, verify=False)  # its digests were verified in pass 1
            pending.append(_frame_items(td, annotation, clip=clip, start=start, slots=slots))
            if feature_storage is not None:
                _write_features(
                    feature_storage, path, features, td, start=start, slots=slots, dtype=feature_dtype
                )
            del td
            start += lengths[clip]
            pending_frames += lengths[clip]
            if pending_frames >= chunk_frames or clip == len(clip_dirs) - 1:
                buffer.extend(torch.cat(pending, dim=0))
                pending, pending_frames = [], 0
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()


class ClipDataset:
    """The frames of a split's clips in a TorchRL replay buffer that samples training windows.

    Build it with :meth:`from_directory` or :meth:`from_config`. ``buffer`` is a
    :class:`~torchrl.data.TensorDictReplayBuffer` over a :class:`~torchrl.data.LazyMemmapStorage`
    (one item per frame, in clip order) with a :class:`WindowSampler` and a
    :class:`WindowTransform`: ``buffer.sample(B)`` returns windows of batch size [B] (plus the
    buffer's ``"index"`` [B, K+H]). :meth:`iterate_windows` visits every frame of every clip in
    order, for evaluation.

    Attributes:
        buffer: the replay buffer; ``storage``, ``sampler``, ``transform``: its parts.
        annotations: the clips' :class:`ClipAnnotation`, in storage order (``INFO_CLIP``/``keys.WINDOW_CLIP``
        index it).
        clip_dirs: the clips' directories, same order.
        clip_lengths, clip_starts: [C] int64, frames of each clip and flat index of its first frame.
        num_frames: frames in the storage (``len(dataset)``).
        num_slots: actor slots per frame (the largest M of the clips).
        scratch_dir: where the memory maps live.
        history_len, horizon, max_objects, radius, curve_decay: the window sizes.
        features: the feature-cache tag read (``from_directory(features=...)``), else None;
        feature_dim: its D_v; feature_storage: its per-frame storage (see :func:`build_windows`).
    """

    features: str | None = None
    feature_dim: int | None = None

    def __init__(
        self,
        buffer: TensorDictReplayBuffer,
        annotations: list[ClipAnnotation],
        clip_dirs: list[Path],
        clip_lengths: Tensor,
        *,
        num_slots: int,
        scratch_dir: Path,
        window_transform: WindowTransform,
    ):
        self.buffer = buffer
        self._window_transform = window_transform
        self.annotations = annotations
        self.clip_dirs = clip_dirs
        self.clip_lengths = clip_lengths
        self.clip_starts = torch.cumsum(clip_lengths, 0) - clip_lengths
        self.num_slots = num_slots
        self.scratch_dir = scratch_dir
        transform = self.transform
        self.history_len, self.horizon, self.max_objects = (
            transform.history_len,
            transform.horizon,
            transform.max_objects,
        )
        self.radius, self.curve_decay = transform.radius, transform.curve_decay
        self.perception = transform.perception

    @classmethod
    def from_directory(
        cls,
        dataset_dir: str | os.PathLike,
        split: str | None = None,
        *,
        history_len: int,
        horizon: int,
        max_objects: int,
        radius: float = 50.0,
        curve_decay: float,
        scratch_dir: str | os.PathLike | None = None,
        batch_size: int | None = None,
        seed: int | None = None,
        chunk_frames: int = 8192,
        progress: bool = True,
        features: str | None = None,
        perception: str = "camera",
    ) -> ClipDataset:
        """Load the clips of ``split`` (every clip if None) of a dataset directory into a frame storage.

        Clips are read twice with :func:`~torchrl_riskworld.data.clip_format.load_clip` (once to size
        and validate, digests included, once to write), never all at once: frames go into the storage with
        ``extend`` in chunks of about ``chunk_frames``.

        Args:
            dataset_dir: a dataset in the ``generate`` layout (``clips/{type}/{name}/``, ``split.json``).
            split: one of :data:`~torchrl_riskworld.data.clip_format.SPLITS`, or None.
            history_len, horizon, max_objects: K, H, N of the windows (each >= 1).
            radius: candidate radius [m]; curve_decay: T of the temporal risk target [frames].
            scratch_dir: directory of the memory maps (created; its files are overwritten). Default:
                a fresh temporary directory ``riskworld-clips-{pid}-*``, removed when the storage is
                garbage-collected or at exit, and by a later run when this process was killed.
            batch_size: default batch size of ``buffer.sample()``.
            seed: seed of the window sampler's generator (reproducible sampling); None: torch's global one.
            chunk_frames: frames per ``extend`` call; progress: a tqdm progress bar (when tqdm is installed).
            features: tag of a feature cache (:mod:`torchrl_riskworld.data.features`) to read into the
                windows' ``("features", "scene")`` / ``("features", "objects")``; None: no visual features.
            perception: ``"camera"`` (the clips' front-camera detections, ground truth for clips
                without them) or ``"oracle"`` (ground truth) for the windows' inputs (:func:`build_windows`).

        Raises:
            ValueError: no clips (for the split) under ``dataset_dir``; K, H or N below 1; a
                feature cache of another K than ``history_len``, or of mixed D_v or dtype.
            FileNotFoundError: ``features`` given and a clip has no such cache (names it).
            CorruptClipError: a clip (or its feature cache) is unreadable (the message names its file).
        """
        _check_sizes(history_len, horizon, max_objects, radius, curve_decay)
        check_perception(perception)
        clip_dirs = [path for path, _ in find_clips(dataset_dir, split)]
        lengths, slots, annotations = _size_clips(clip_dirs)  # pass 1: validate every clip, size the storage
        feature_dim, feature_dtype = _check_feature_caches(clip_dirs, features, history_len)
        clip_lengths = torch.tensor(lengths, dtype=torch.int64)
        scratch = _scratch_path(scratch_dir)
        transform = WindowTransform(
            history_len=history_len,
            horizon=horizon,
            max_objects=max_objects,
            radius=radius,
            curve_decay=curve_decay,
            perception=perception,
        )
        sampler = WindowSampler(history_len, horizon, seed=seed)
        buffer = _make_buffer(
            int(clip_lengths.sum()), scratch, transform, sampler, batch_size, features, scratch_dir
        )
        storage = transform.feature_storage
        _write_frames(  # pass 2: every clip's frames (and cached features) into the storage
            buffer, storage, clip_dirs, lengths, slots, chunk_frames, progress, features, feature_dtype
        )
        dataset = cls(
            buffer,
            annotations,
            clip_dirs,
            clip_lengths,
            num_slots=slots,
            scratch_dir=scratch,
            window_transform=transform,
        )
        dataset.features, dataset.feature_dim = features, feature_dim
        return dataset

    @property
    def feature_storage(self) -> LazyMemmapStorage | None:
        """Per-frame cached features (``from_directory(features=...)``), indexed like :attr:`storage`; else
        None."""
        return self.transform.feature_storage

    @classmethod
    def from_config(
        cls, dataset_dir: str | os.PathLike, cfg, split: str | None = None, **kwargs
    ) -> ClipDataset:
        """:meth:`from_directory` with K, H, N, T and the batch size read from a config.

        ``cfg`` is anything with ``history_len``, ``horizon``, ``max_objects``, ``curve_decay``
        (and optionally ``batch_size``) attributes, e.g. a ``RiskWorldConfig``; other keyword
        arguments go to :meth:`from_directory`.
        """
        kwargs.setdefault("batch_size", getattr(cfg, "batch_size", None))
        return cls.from_directory(
            dataset_dir,
            split,
            history_len=cfg.history_len,
            horizon=cfg.horizon,
            max_objects=cfg.max_objects,
            curve_decay=cfg.curve_decay,
            **kwargs,
        )

    # --- parts ------------------------------------------------------------------------------
    @property
    def storage(self) -> LazyMemmapStorage:
        return self.buffer.storage

    @property
    def sampler(self) -> WindowSampler:
        return self.buffer.sampler

    @property
    def transform(self) -> WindowTransform:
        """The buffer's :class:`WindowTransform` (transforms appended after it are not applied by
        :meth:`windows`)."""
        return self._window_transform

    @property
    def num_frames(self) -> int:
        return len(self.buffer)

    @property
    def clip_names(self) -> list[str]:
        return [annotation.name for annotation in self.annotations]

    @property
    def clip_types(self) -> list[str]:
        return [annotation.scenario_type for annotation in self.annotations]

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(clips={len(self.annotations)}, frames={self.num_frames}, "
            f"slots={self.num_slots}, K={self.history_len}, H={self.horizon}, N={self.max_objects})"
        )

    # --- windows ----------------------------------------------------------------------------
    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        """Random windows: ``buffer.sample(batch_size)``. Shapes: returns batch size [B]."""
        return self.buffer.sample(batch_size)

    def flat_index(self, clip: int | Tensor, frame_index: int | Tensor) -> Tensor:
        """Flat storage index of frame ``frame_index`` (0-based) of clip ``clip``. Shapes: broadcast."""
        clip, frame_index = torch.as_tensor(clip), torch.as_tensor(frame_index)
        if bool(((frame_index < 0) | (frame_index >= self.clip_lengths[clip])).any()):
            raise IndexError(f"frame index {frame_index.tolist()} outside clip {clip.tolist()}")
        return self.clip_starts[clip] + frame_index

    def windows(self, anchor: Tensor) -> TensorDict:
        """The windows anchored at given flat storage indices (no sampling).

        Shapes:
            anchor: [B] int64 in [0, num_frames). Returns a window TensorDict of batch size [B].
        """
        anchor = torch.as_tensor(anchor, dtype=torch.int64).reshape(-1)
        if anchor.numel() and not (0 <= int(anchor.min()) and int(anchor.max()) < self.num_frames):
            raise IndexError(f"anchors must lie in [0, {self.num_frames}), got {anchor.tolist()}")
        index, _ = self.sampler.window_index(self.storage, anchor)
        return self.transform(self.storage.get(index))

    def iterate_windows(self, batch_size: int) -> Iterator[TensorDict]:
        """Every (clip, frame) of the split once, in storage order, as window batches.

        Shapes:
            Yields window TensorDicts of batch size [batch_size] (the last may be smaller).
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        for first in range(0, self.num_frames, batch_size):
            yield self.windows(torch.arange(first, min(first + batch_size, self.num_frames)))


def iterate_windows(dataset: ClipDataset, batch_size: int) -> Iterator[TensorDict]:
    """Every (clip, frame) of a :class:`ClipDataset` once, in order, as window batches (see its method)."""
    return dataset.iterate_windows(batch_size)
