"""The frame storage of a :class:`~torchrl_riskworld.data.clip_dataset.ClipDataset`, and its window sampler.

One storage item is one frame of one clip: the clip's ``keys.CLIP_*`` tensors of that frame, actor slots
padded to the dataset's largest M, plus the ``"clip_info"`` bookkeeping (``INFO_*``). :class:`WindowSampler`
draws anchor frames and returns the flat storage indices of their windows (``docs/data.md``, "Storage").

Examples:
    >>> import torch
    >>> index, valid = window_index(torch.tensor([11]), torch.tensor([1]), torch.tensor([4]),
    ...                             torch.tensor([10]), history_len=3, horizon=3)
    >>> index.tolist()
    [[10, 10, 11, 12, 13, 13]]
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data.replay_buffers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import OPTIONAL_CLIP_KEYS, REQUIRED_CLIP_KEYS, ClipAnnotation
from torchrl_riskworld.data.safe_io import load_tensors

# --- per-frame bookkeeping stored next to the clip keys (one storage item = one frame) -------
CLIP_INFO = "clip_info"
INFO_CLIP = (CLIP_INFO, "clip")  # [*] int64, index of the frame's clip in the dataset
INFO_FRAME_INDEX = (CLIP_INFO, "frame_index")  # [*] int64, 0-based index of the frame in its clip
INFO_CLIP_LENGTH = (CLIP_INFO, "clip_length")  # [*] int64, T of the clip
INFO_CLIP_START = (CLIP_INFO, "clip_start")  # [*] int64, flat storage index of the clip's first frame
INFO_SCENARIO_TYPE = (CLIP_INFO, "scenario_type")  # [*] int64, index into keys.SCENARIO_TYPES
INFO_RISK_SLOT = (CLIP_INFO, "risk_slot")  # [*] int64, actor slot of the main risk actor, -1 if none
INFO_HAS_EVENT = (CLIP_INFO, "has_event")  # [*] bool, the clip has an event interval
INFO_EVENT_START = (CLIP_INFO, "event_start")  # [*] int64, a (clip frame number)
INFO_EVENT_END = (CLIP_INFO, "event_end")  # [*] int64, b (clip frame number)
INFO_BEHAVIOR_START = (CLIP_INFO, "behavior_start")  # [*] int64, behaviour window start (0 if none)
INFO_BEHAVIOR_END = (CLIP_INFO, "behavior_end")  # [*] int64, behaviour window end (-1 if none: empty)
INFO_CRITICAL_FRAME = (CLIP_INFO, "critical_frame")  # [*] int64, critical frame number, -1 if none

_FILL = {keys.CLIP_ACTOR_ID: -1}  # padding value of actor slots beyond a clip's M (default 0 / False)


def _check_sizes(
    history_len: int, horizon: int, max_objects: int, radius: float = 1.0, curve_decay: float = 1.0
) -> None:
    for name, value in (("history_len", history_len), ("horizon", horizon), ("max_objects", max_objects)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    for name, value in (("radius", radius), ("curve_decay", curve_decay)):
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value!r}")


# --- a clip -> its storage items ---------------------------------------------------------------


def _perception_items(td: TensorDictBase) -> dict:
    # The clip's camera detections, or its ground truth as detections when it has none (oracle).
    if keys.CLIP_ACTOR_DETECTED in td.keys(include_nested=True):
        sources = dict(zip(OPTIONAL_CLIP_KEYS, OPTIONAL_CLIP_KEYS, strict=True))
    else:
        sources = {
            keys.CLIP_ACTOR_DETECTED: keys.CLIP_ACTOR_PRESENT,
            keys.CLIP_ACTOR_OBSERVED_XY: keys.CLIP_ACTOR_XY,
            keys.CLIP_ACTOR_OBSERVED_VELOCITY: keys.CLIP_ACTOR_VELOCITY,
        }
    items = {}
    for key, source in sources.items():
        value = torch.as_tensor(td.get(source)).clone()
        items[key] = value.to(torch.float32) if value.is_floating_point() else value
    return items


def _frame_items(
    td: TensorDictBase, annotation: ClipAnnotation, *, clip: int, start: int, slots: int
) -> TensorDict:
    # One clip -> its T storage items: clip keys (actor slots padded to `slots`) + bookkeeping.
    T = td.batch_size[0]
    ids = td.get(keys.CLIP_ACTOR_ID)
    M = ids.shape[1]
    items = TensorDict({}, batch_size=[T])
    for key in REQUIRED_CLIP_KEYS:
        value = torch.as_tensor(td.get(key)).clone()
        if value.is_floating_point():
            value = value.to(torch.float32)
        if key[0] == keys.ACTORS and M < slots:
            pad = torch.full((T, slots - M, *value.shape[2:]), _FILL.get(key, 0), dtype=value.dtype)
            value = torch.cat((value, pad), dim=1)
        items.set(key, value)
    for key, value in _perception_items(
        td
    ).items():  # every stored frame has them (ground truth if the clip has none)
        if M < slots:
            value = torch.cat((value, value.new_zeros(T, slots - M, *value.shape[2:])), dim=1)
        items.set(key, value)
    risk_slot = ids[0].tolist().index(annotation.risk_actor_ids[0]) if annotation.risk_actor_ids else -1
    event = annotation.event_interval
    behavior = annotation.behavior_window or [0, -1]  # none: an empty window

    def column(value: int | bool, dtype: torch.dtype = torch.int64) -> Tensor:
        return torch.full((T,), value, dtype=dtype)

    items.set(INFO_CLIP, column(clip))
    items.set(INFO_FRAME_INDEX, torch.arange(T))
    items.set(INFO_CLIP_LENGTH, column(T))
    items.set(INFO_CLIP_START, column(start))
    items.set(INFO_SCENARIO_TYPE, column(annotation.type_index))
    items.set(INFO_RISK_SLOT, column(risk_slot))
    items.set(INFO_HAS_EVENT, column(event is not None, torch.bool))
    items.set(INFO_EVENT_START, column(event[0] if event else 0))
    items.set(INFO_EVENT_END, column(event[1] if event else 0))
    items.set(INFO_BEHAVIOR_START, column(behavior[0]))
    items.set(INFO_BEHAVIOR_END, column(behavior[1]))
    items.set(
        INFO_CRITICAL_FRAME, column(-1 if annotation.critical_frame is None else annotation.critical_frame)
    )
    return items


# --- sampling: anchor frames -> flat storage indices of their windows ----------------------------


def window_index(
    anchor: Tensor,
    frame_index: Tensor,
    clip_length: Tensor,
    clip_start: Tensor,
    *,
    history_len: int,
    horizon: int,
) -> tuple[Tensor, Tensor]:
    """Flat storage indices of frames t-K+1 … t+H of each anchor, clamped inside its clip.

    Args:
        anchor: flat storage index of frame t (only its shape is used; the clip fields locate t).
        frame_index: 0-based index of t in its clip.
        clip_length: T of the anchor's clip.
        clip_start: flat storage index of the clip's first frame.
        history_len: K.
        horizon: H.

    Shapes:
        anchor, frame_index, clip_length, clip_start: [B]. Returns ``(index, valid)``, both
        [B, K+H]: int64 indices and a bool mask, False where t-K+1+j lies outside the clip
        (those indices repeat the clip's first or last frame).

    Examples:
        >>> import torch
        >>> index, valid = window_index(torch.tensor([11]), torch.tensor([1]), torch.tensor([4]),
        ...                             torch.tensor([10]), history_len=3, horizon=3)
        >>> index.tolist(), valid.tolist()
        ([[10, 10, 11, 12, 13, 13]], [[False, True, True, True, True, False]])
    """
    offsets = torch.arange(-(history_len - 1), horizon + 1, device=frame_index.device)  # [K+H]
    wanted = frame_index.unsqueeze(-1) + offsets  # [B, K+H]
    length = clip_length.unsqueeze(-1)
    valid = (wanted >= 0) & (wanted < length)
    index = clip_start.unsqueeze(-1) + torch.minimum(wanted.clamp_min(0), length - 1)
    return index.reshape(*anchor.shape, -1), valid.reshape(*anchor.shape, -1)


SAMPLER_STATE_FILE = "window_sampler.pt"  # WindowSampler.dumps/loads
_SAMPLER_STATE_KEYS = ("history_len", "horizon", "generator_state")


class WindowSampler(Sampler):
    """Draws anchor frames uniformly over a frame storage and returns the frames of their windows.

    ``sample(storage, batch_size)`` draws ``batch_size`` anchors t uniformly over every frame of
    the storage and returns the flat indices [B, K+H] of frames t-K+1 … t+H, clamped inside the
    anchor's clip (the storage must hold the ``INFO_*`` bookkeeping written by
    :class:`~torchrl_riskworld.data.clip_dataset.ClipDataset`); ``info`` carries ``keys.WINDOW_ANCHOR`` [B]
    and ``keys.WINDOW_VALID`` [B, K+H], which :class:`~torchrl.data.TensorDictReplayBuffer` writes into the
    sample. Anchors are drawn
    with replacement; the sampler keeps no state besides its generator (``requires_shared_state``
    is False).

    A subclass of TorchRL's :class:`~torchrl.data.replay_buffers.Sampler`: any
    :class:`~torchrl.data.TensorDictReplayBuffer` built on ``ClipDataset.storage`` samples windows with it.
    TorchRL's :class:`~torchrl.data.replay_buffers.SliceSampler` works on that storage too
    (``slice_len = K + H``, ``traj_key = INFO_CLIP``; its flat sample reshaped to [B, K+H] for
    :class:`~torchrl_riskworld.data.windows.WindowTransform`), but it is not used for training because of
    the edge rule: a slice must lie whole inside its clip, so SliceSampler never anchors at a clip's first
    K-1 frames (too little history) nor its last H (too little future), while this sampler anchors at every
    frame, clamps the window inside the clip and marks the missing frames invalid (``keys.WINDOW_VALID``;
    their inputs and targets are masked). Those anchors matter: at the paper's H = 60 (3 s at 20 FPS) the
    last 3 s of a collision clip, which ends at most about 1 s after the impact, would never be trained on,
    and a monitor must answer from a clip's first frames with a short history.
    ``tests/data/test_window_sampler.py`` samples both.

    Args:
        history_len: K, observed frames including t.
        horizon: H, future frames.

    Keyword Args:
        generator: a ``torch.Generator`` for the anchors. Default: the buffer's generator (its
            ``generator`` argument), else torch's global one.
        seed: shortcut for ``generator=torch.Generator().manual_seed(seed)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> storage = LazyTensorStorage(6)  # two clips of 3 frames
        >>> storage.set(range(6), TensorDict({INFO_FRAME_INDEX: torch.tensor([0, 1, 2, 0, 1, 2]),
        ...     INFO_CLIP_LENGTH: torch.full((6,), 3),
        ...     INFO_CLIP_START: torch.tensor([0, 0, 0, 3, 3, 3])}, [6]))
        >>> index, info = WindowSampler(2, 2, seed=0).sample(storage, 4)
        >>> # a window never leaves its clip
        >>> bool(((index >= 3) == (info[keys.WINDOW_ANCHOR] >= 3).unsqueeze(-1)).all())
        True
    """

    requires_shared_state = False

    def __init__(
        self,
        history_len: int,
        horizon: int,
        *,
        generator: torch.Generator | None = None,
        seed: int | None = None,
    ):
        _check_sizes(history_len, horizon, 1)
        if generator is not None and seed is not None:
            raise ValueError("pass either generator or seed, not both")
        self.history_len = history_len
        self.horizon = horizon
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else generator

    def _generator(self) -> torch.Generator | None:
        return self.generator if self.generator is not None else self._rng

    def sample(self, storage: Storage, batch_size: int) -> tuple[Tensor, dict]:
        """Shapes: returns ``index`` [B, K+H] int64 and ``info`` {keys.WINDOW_ANCHOR: [B], keys.WINDOW_VALID:
        [B, K+H]}."""
        num_frames = len(storage)
        if num_frames == 0:
            raise RuntimeError("Cannot sample from an empty storage.")
        generator = self._generator()
        device = generator.device if generator is not None else torch.device("cpu")
        anchor = torch.randint(num_frames, (batch_size,), generator=generator, device=device).cpu()
        index, valid = self.window_index(storage, anchor)
        return index, {keys.WINDOW_ANCHOR: anchor, keys.WINDOW_VALID: valid}

    def window_index(self, storage: Storage, anchor: Tensor) -> tuple[Tensor, Tensor]:
        """The window of given anchors: flat indices and validity, both [B, K+H] (see
        :func:`window_index`)."""
        frames = storage[:]  # a view: only the rows read below leave the memory map
        if not isinstance(frames, TensorDictBase) or INFO_CLIP_START not in frames.keys(include_nested=True):
            raise KeyError(
                f"WindowSampler needs a storage of frames with the {CLIP_INFO!r} bookkeeping of ClipDataset"
            )
        return window_index(
            anchor,
            frames.get(INFO_FRAME_INDEX)[anchor],
            frames.get(INFO_CLIP_LENGTH)[anchor],
            frames.get(INFO_CLIP_START)[anchor],
            history_len=self.history_len,
            horizon=self.horizon,
        )

    def _empty(self) -> None:
        return

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"history_len": self.history_len, "horizon": self.horizon}
        if self.generator is not None:
            state["generator_state"] = self.generator.get_state()
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        unknown = sorted(set(state_dict) - set(_SAMPLER_STATE_KEYS))
        if unknown:
            raise ValueError(f"WindowSampler state: unknown keys {unknown} (expected {_SAMPLER_STATE_KEYS})")
        self.history_len = int(state_dict["history_len"])
        self.horizon = int(state_dict["horizon"])
        if "generator_state" in state_dict:
            if self.generator is None:
                self.generator = torch.Generator()
            self.generator.set_state(state_dict["generator_state"])

    def dumps(self, path: str | os.PathLike) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / SAMPLER_STATE_FILE)

    def loads(self, path: str | os.PathLike) -> None:
        """Read :meth:`dumps`'s file (``weights_only``: tensors and plain values only, never a pickle)."""
        file = Path(path) / SAMPLER_STATE_FILE
        state = load_tensors(file, ValueError, what="sampler state")
        if not isinstance(state, dict):
            raise ValueError(f"{file}: sampler state must be a dict, got {type(state).__name__}")
        try:
            self.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{file}: invalid sampler state ({err})") from err

    def __repr__(self) -> str:
        return f"{type(self).__name__}(history_len={self.history_len}, horizon={self.horizon})"
