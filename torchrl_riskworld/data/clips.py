"""Clip storage in a TorchRL replay buffer, and training windows built at sampling time.

Every frame of every clip of a split is one item of a :class:`~torchrl.data.LazyMemmapStorage`
(on disk, memory-bounded): the clip's ``keys.CLIP_*`` tensors of that frame, actor slots padded
to the dataset's largest M with ``present=False`` (id -1), plus a little bookkeeping under
``"clip_info"`` (clip index, frame index in the clip, clip length, flat index of the clip's first
frame, scenario type, risk actor slot, event interval, behaviour window, critical frame).

Windows are never materialised per frame. :class:`WindowSampler` (a TorchRL
:class:`~torchrl.data.replay_buffers.Sampler`) draws anchor frames t uniformly and returns
the flat storage indices of frames t-K+1 … t+H, clamped inside the anchor's clip, with their
validity in ``info``; the buffer fetches exactly those [B, K+H] frames and
:class:`WindowTransform` (attached to the buffer) turns them into the window TensorDict of
``docs/schema.md`` with batch size [B] (:func:`build_windows`, vectorised over the batch).

Frames of a window: relative positions and velocities of every history frame j are taken
relative to the ego *at frame j* (actor minus ego, both at j) and then rotated into the ego
frame at t, as are headings (actor heading at j minus ego heading at t); the last history frame
equals ``("objects", "state")``. Future targets are actor minus ego at t+k, rotated into the
ego frame at t. Frames outside the anchor's clip are masked (never another clip's data) and
hold zeros.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from torchrl_riskworld.data.clip import save_clip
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

import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import Sampler
from torchrl.data.replay_buffers.storages import Storage
from torchrl.envs.transforms import Transform

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip import (
    OPTIONAL_CLIP_KEYS,
    REQUIRED_CLIP_KEYS,
    ClipAnnotation,
    find_clips,  # also importable from here: a deprecated alias
    load_clip,
)
from torchrl_riskworld.data.feature_cache import load_feature_meta, load_features
from torchrl_riskworld.data.labels import object_risk_target, temporal_risk_curve
from torchrl_riskworld.data.perception import check_perception, perceived
from torchrl_riskworld.data.safe_io import load_tensors
from torchrl_riskworld.geometry import distance, to_ego_frame, vector_to_ego_frame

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

# --- bookkeeping of a window (evaluation; never read by the model) ---------------------------

_FILL = {keys.CLIP_ACTOR_ID: -1}  # padding value of actor slots beyond a clip's M (default 0 / False)


def _check_sizes(history_len: int, horizon: int, max_objects: int, radius: float = 1.0,
                 curve_decay: float = 1.0) -> None:  # fmt: skip
    for name, value in (("history_len", history_len), ("horizon", horizon), ("max_objects", max_objects)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    for name, value in (("radius", radius), ("curve_decay", curve_decay)):
        if not value > 0:
            raise ValueError(f"{name} must be > 0, got {value!r}")


# ============================================================================================
# Sampling: anchor frames -> flat storage indices of their windows
# ============================================================================================


def window_index(
    anchor: Tensor, frame_index: Tensor, clip_length: Tensor, clip_start: Tensor, *, history_len: int, horizon: int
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
    :class:`ClipDataset`); ``info`` carries ``keys.WINDOW_ANCHOR`` [B] and ``keys.WINDOW_VALID`` [B, K+H],
    which :class:`~torchrl.data.TensorDictReplayBuffer` writes into the sample. Anchors are drawn
    with replacement; the sampler keeps no state besides its generator (``requires_shared_state``
    is False).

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
        ...     INFO_CLIP_LENGTH: torch.full((6,), 3), INFO_CLIP_START: torch.tensor([0, 0, 0, 3, 3, 3])}, [6]))
        >>> index, info = WindowSampler(2, 2, seed=0).sample(storage, 4)
        >>> bool(((index >= 3) == (info[keys.WINDOW_ANCHOR] >= 3).unsqueeze(-1)).all())  # never leaves the clip
        True
    """

    requires_shared_state = False

    def __init__(self, history_len: int, horizon: int, *, generator: torch.Generator | None = None,
                 seed: int | None = None):  # fmt: skip
        _check_sizes(history_len, horizon, 1)
        if generator is not None and seed is not None:
            raise ValueError("pass either generator or seed, not both")
        self.history_len = history_len
        self.horizon = horizon
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else generator

    def _generator(self) -> torch.Generator | None:
        return self.generator if self.generator is not None else self._rng

    def sample(self, storage: Storage, batch_size: int) -> tuple[Tensor, dict]:
        """Shapes: returns ``index`` [B, K+H] int64 and ``info`` {keys.WINDOW_ANCHOR: [B], keys.WINDOW_VALID: [B, K+H]}."""
        num_frames = len(storage)
        if num_frames == 0:
            raise RuntimeError("Cannot sample from an empty storage.")
        generator = self._generator()
        device = generator.device if generator is not None else torch.device("cpu")
        anchor = torch.randint(num_frames, (batch_size,), generator=generator, device=device).cpu()
        index, valid = self.window_index(storage, anchor)
        return index, {keys.WINDOW_ANCHOR: anchor, keys.WINDOW_VALID: valid}

    def window_index(self, storage: Storage, anchor: Tensor) -> tuple[Tensor, Tensor]:
        """The window of given anchors: flat indices and validity, both [B, K+H] (see :func:`window_index`)."""
        frames = storage[:]  # a view: only the rows read below leave the memory map
        if not isinstance(frames, TensorDictBase) or INFO_CLIP_START not in frames.keys(include_nested=True):
            raise KeyError(f"WindowSampler needs a storage of frames with the {CLIP_INFO!r} bookkeeping of ClipDataset")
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


# ============================================================================================
# Window building: [B, K+H] frames -> the window TensorDict of docs/schema.md
# ============================================================================================


def build_windows(
    frames: TensorDictBase,
    *,
    history_len: int,
    horizon: int,
    max_objects: int,
    radius: float = 50.0,
    curve_decay: float,
    feature_storage: Storage | TensorDictBase | None = None,
    perception: str = "camera",
) -> TensorDict:
    """The RiskWorld windows of fetched frames (the anchor t at position K-1 of each row).

    Candidates at t are the actors perceived at t within ``radius`` of the ego (centre distance),
    nearest first (ties by actor slot), at most N; padding has ``("objects", "mask")`` False,
    id -1 and zeros everywhere. With ``perception="camera"`` (the default) "perceived" means
    detected by the clip's front camera (:mod:`~torchrl_riskworld.data.perception`): candidates,
    their history mask and their observed positions and velocities come from the detections;
    ``"oracle"`` reads the ground truth instead. History frames j (t-K+1 … t) hold the actor
    relative to the ego at j, rotated into the ego frame at t (headings relative to the ego
    heading at t); targets hold the ground-truth actor minus ego at t+k rotated into the ego
    frame at t, wherever the actor is recorded (perceived or not). Everything outside the anchor's
    clip, or where the actor is absent, is masked and zero. ``("target", "risk")`` and
    ``("target", "curve")`` concern the clip's main risk actor only (the first annotated id:
    RiskBench's metrics count only that one); every other candidate's are zero.

    Args:
        frames: frames as stored by :class:`ClipDataset` (clip keys + ``INFO_*`` bookkeeping),
            e.g. ``storage[index]`` with ``index`` from :class:`WindowSampler`.
        history_len: K.
        horizon: H.
        max_objects: N.
        radius: candidate radius around the ego [m].
        curve_decay: T of the temporal risk target [frames].
        feature_storage: optional cached backbone features per frame (see "Cached features" below).
        perception: ``"camera"`` or ``"oracle"`` (see above).

    Shapes:
        frames: [B, K+H] with M actor slots. Returns a TensorDict of batch size [B] with the keys
        of ``docs/schema.md`` (object state [B, N, F_obj], history [B, N, K, F_obj], targets
        [B, N, H, ...], ego [B, F_ego] / [B, K, F_ego], masks, box, id, scenario type) plus the
        ``WINDOW_*`` bookkeeping, and the ego's logged actions ``keys.EGO_FUTURE_ACTION`` [B, H, 2]
        (acceleration [m/s²], yaw rate [rad/s] at t+1 … t+H, zero where ``keys.WINDOW_VALID[:, K:]``
        is False), which only an action-conditioned model (``action_dim=2``) reads.

    Cached features: ``feature_storage`` is indexed by flat storage index (``ClipDataset.feature_storage``,
    written from :mod:`torchrl_riskworld.data.features`) and holds ``keys.SCENE_FEATURE`` [D_v] and
    ``keys.OBJECT_FEATURE`` [M, D_v] per frame. Only the anchors' rows are fetched: the windows
    get ``keys.SCENE_FEATURE`` [B, D_v] at t and ``keys.OBJECT_FEATURE`` [B, N, D_v] at the
    candidates' slots, zero for padding. Without ``feature_storage`` neither key is written.
    """
    _check_sizes(history_len, horizon, max_objects, radius, curve_decay)
    K, H, N = history_len, horizon, max_objects
    if frames.batch_dims != 2 or frames.batch_size[1] != K + H:
        raise ValueError(f"frames must have batch size [B, K+H] = [B, {K + H}], got {list(frames.batch_size)}")
    B, L = frames.batch_size
    t = K - 1  # position of the anchor in a row
    present = frames.get(keys.CLIP_ACTOR_PRESENT)  # [B, L, M] ground truth: the targets
    detected, observed_xy, observed_velocity = perceived(frames, perception)  # [B, L, M], [B, L, M, 2] x2: the inputs

    # Validity of each fetched frame: same clip and the frame index the window asks for.
    clip = frames.get(INFO_CLIP)  # [B, L]
    frame_index = frames.get(INFO_FRAME_INDEX)  # [B, L]
    offsets = torch.arange(-t, H + 1, device=clip.device)  # [L]
    valid = (clip == clip[:, t : t + 1]) & (frame_index == frame_index[:, t : t + 1] + offsets)  # [B, L]

    ego_xy = frames.get(keys.CLIP_EGO_XY).float()  # [B, L, 2]
    ego_heading = frames.get(keys.CLIP_EGO_HEADING).float()  # [B, L]
    ego_speed = frames.get(keys.CLIP_EGO_SPEED).float()  # [B, L]
    ego_velocity = ego_speed.unsqueeze(-1) * torch.stack((torch.cos(ego_heading), torch.sin(ego_heading)), -1)
    heading_t = ego_heading[:, t]  # [B]

    # Candidates at t: perceived, within the radius, nearest first, at most N.
    actor_xy = frames.get(keys.CLIP_ACTOR_XY).float()  # [B, L, M, 2] ground truth
    seen_xy = torch.where(detected[:, :K].unsqueeze(-1), observed_xy[:, :K].float(), actor_xy[:, :K])  # [B, K, M, 2]
    dist_t = distance(seen_xy[:, t], ego_xy[:, t].unsqueeze(1))  # [B, M]
    eligible = detected[:, t] & (dist_t <= radius)  # [B, M]
    order = torch.sort(dist_t.masked_fill(~eligible, math.inf), dim=-1, stable=True).indices[:, :N]  # [B, min(N, M)]
    mask = eligible.gather(1, order)  # [B, min(N, M)]
    if order.shape[1] < N:
        pad = N - order.shape[1]
        order = torch.cat((order, order.new_zeros(B, pad)), dim=1)
        mask = torch.cat((mask, mask.new_zeros(B, pad)), dim=1)
    slot = order  # [B, N], meaningful where mask

    # Features are computed per actor slot (cheap: no candidate dimension yet), then gathered.
    heading = heading_t.view(B, 1, 1)
    rel_xy = to_ego_frame(actor_xy, ego_xy.unsqueeze(2), heading)  # [B, L, M, 2] ground truth (targets)
    seen_rel_xy = to_ego_frame(seen_xy, ego_xy[:, :K].unsqueeze(2), heading)  # [B, K, M, 2] as perceived (inputs)
    velocity = observed_velocity[:, :K].float()  # [B, K, M, 2]
    rel_velocity = vector_to_ego_frame(velocity - ego_velocity[:, :K].unsqueeze(2), heading)  # [B, K, M, 2]
    rel_heading = frames.get(keys.CLIP_ACTOR_HEADING)[:, :K].float() - heading  # [B, K, M]
    category = frames.get(keys.CLIP_ACTOR_CATEGORY)[:, :K].clamp(0, len(keys.OBJECT_CATEGORIES) - 1)
    features = torch.cat(
        (
            seen_rel_xy,
            rel_velocity,
            torch.cos(rel_heading).unsqueeze(-1),
            torch.sin(rel_heading).unsqueeze(-1),
            frames.get(keys.CLIP_ACTOR_LENGTH)[:, :K].float().unsqueeze(-1),
            frames.get(keys.CLIP_ACTOR_WIDTH)[:, :K].float().unsqueeze(-1),
            torch.nn.functional.one_hot(category, len(keys.OBJECT_CATEGORIES)).to(rel_xy.dtype),
        ),
        dim=-1,
    )  # [B, K, M, F_obj]

    rows = torch.arange(B, device=clip.device).view(B, 1, 1)
    slots = slot.unsqueeze(-1)  # [B, N, 1]

    def take(x: Tensor) -> Tensor:
        # [B, L', M, *] -> [B, N, L', *] at the candidates' slots
        return x[rows, torch.arange(x.shape[1], device=x.device).view(1, 1, -1), slots]

    seen = take(present) & valid.unsqueeze(1) & mask.unsqueeze(-1)  # [B, N, L] recorded (ground truth)
    history_mask = take(detected[:, :K]) & valid[:, :K].unsqueeze(1) & mask.unsqueeze(-1)  # [B, N, K] perceived
    # masked_fill, not a product: a NaN under a mask must become 0 too
    history = take(features).masked_fill_(~history_mask.unsqueeze(-1), 0.0)  # [B, N, K, F_obj]

    # Ego motion over t-K+1 … t.
    ego_mask = valid[:, :K]  # [B, K]
    ego_history = torch.stack(
        (ego_speed[:, :K], frames.get(keys.CLIP_EGO_ACCELERATION)[:, :K].float(),
         frames.get(keys.CLIP_EGO_YAW_RATE)[:, :K].float()), dim=-1,
    ).masked_fill_(~ego_mask.unsqueeze(-1), 0.0)  # fmt: skip  # [B, K, F_ego]

    # Ego actions over t+1 … t+H (keys.EGO_ACTION_FIELDS): the logged acceleration and yaw rate at
    # t+k are finite differences (v_{t+k} - v_{t+k-1}) / Δt, i.e. what the ego did during the step
    # into t+k, which is the action an action-conditioned rollout reads for its step k. Zero past the
    # clip's end; the mask is the window validity (keys.WINDOW_VALID[:, K:]), the ego has no other.
    future_valid = valid[:, K:]  # [B, H]
    ego_future_action = torch.stack(
        (frames.get(keys.CLIP_EGO_ACCELERATION)[:, K:].float(), frames.get(keys.CLIP_EGO_YAW_RATE)[:, K:].float()),
        dim=-1,
    ).masked_fill_(~future_valid.unsqueeze(-1), 0.0)  # [B, H, 2]

    # Future targets over t+1 … t+H, masked past the clip's end and where the actor is absent.
    future_mask = seen[:, :, K:]  # [B, N, H]
    target_xy = take(rel_xy[:, K:]).masked_fill_(~future_mask.unsqueeze(-1), 0.0)  # [B, N, H, 2]
    target_dist = distance(target_xy)  # [B, N, H], 0 under the mask

    # Labels of the main risk actor.
    info = frames[:, t]  # [B] bookkeeping and clip keys at the anchor
    frame_t = info.get(keys.CLIP_FRAME)  # [B]
    scenario_type = info.get(INFO_SCENARIO_TYPE)
    risk_slot = info.get(INFO_RISK_SLOT)
    is_risk = (slot == risk_slot.unsqueeze(-1)) & (risk_slot >= 0).unsqueeze(-1) & mask  # [B, N]
    risk = object_risk_target(frame_t, is_risk, scenario_type, info.get(INFO_BEHAVIOR_START), info.get(INFO_BEHAVIOR_END))
    curve = temporal_risk_curve(frame_t, info.get(INFO_EVENT_START), info.get(INFO_EVENT_END), horizon=H,
                                decay=curve_decay)  # fmt: skip  # [B, H]
    curve_on = is_risk & info.get(INFO_HAS_EVENT).unsqueeze(-1)  # [B, N]
    target_curve = curve.unsqueeze(1).masked_fill(~(curve_on.unsqueeze(-1) & future_mask), 0.0)  # [B, N, H]

    box = info.get(keys.CLIP_ACTOR_BOX).float()[rows[:, 0], slot].masked_fill_(~mask.unsqueeze(-1), 0.0)  # [B, N, 4]
    ids = info.get(keys.CLIP_ACTOR_ID)[rows[:, 0], slot]  # [B, N]
    dtype = torch.get_default_dtype()
    visual = {}
    if feature_storage is not None:  # --- cached backbone features (data.features): frame t only ---
        anchor = info.get(INFO_CLIP_START) + frame_index[:, t]  # [B] flat index of frame t
        at_t = feature_storage.get(anchor) if isinstance(feature_storage, Storage) else feature_storage[anchor]
        object_feature = at_t.get(keys.OBJECT_FEATURE)[rows[:, 0], slot]  # [B, N, D_v]
        visual = {
            keys.SCENE_FEATURE: at_t.get(keys.SCENE_FEATURE).to(dtype),  # [B, D_v]
            keys.OBJECT_FEATURE: object_feature.to(dtype).masked_fill_(~mask.unsqueeze(-1), 0.0),
        }
    return TensorDict(
        {
            **visual,
            keys.OBJECT_STATE: history[:, :, -1].to(dtype),
            keys.OBJECT_HISTORY: history.to(dtype),
            keys.OBJECT_HISTORY_MASK: history_mask,
            keys.OBJECT_MASK: mask,
            keys.OBJECT_BOX: box.to(dtype),
            keys.OBJECT_ID: torch.where(mask, ids, torch.full_like(ids, -1)),
            keys.EGO_STATE: ego_history[:, -1].to(dtype),
            keys.EGO_HISTORY: ego_history.to(dtype),
            keys.EGO_HISTORY_MASK: ego_mask,
            keys.EGO_FUTURE_ACTION: ego_future_action.to(dtype),
            keys.SCENARIO_TYPE: scenario_type,
            keys.TARGET_RISK: risk.to(dtype),
            keys.TARGET_XY: target_xy.to(dtype),
            keys.TARGET_DIST: target_dist.to(dtype),
            keys.TARGET_CURVE: target_curve.to(dtype),
            keys.FUTURE_MASK: future_mask,
            keys.WINDOW_CLIP: clip[:, t],
            keys.WINDOW_FRAME: frame_t,
            keys.WINDOW_FRAME_INDEX: frame_index[:, t],
            keys.WINDOW_CRITICAL_FRAME: info.get(INFO_CRITICAL_FRAME),
            keys.WINDOW_ANCHOR: info.get(INFO_CLIP_START) + frame_index[:, t],
            keys.WINDOW_VALID: valid,
        },
        batch_size=[B],
        device=frames.device,
    )


class WindowTransform(Transform):
    """A replay-buffer transform: the [B, K+H] frames a :class:`WindowSampler` fetched → windows [B].

    ``forward`` calls :func:`build_windows`; the inverse (run by ``extend``) leaves frames as
    they are. Keyword arguments are those of :func:`build_windows` (``feature_storage``: the
    per-frame cached features, None without).
    """

    def __init__(self, *, history_len: int, horizon: int, max_objects: int, radius: float = 50.0,
                 curve_decay: float, feature_storage: Storage | TensorDictBase | None = None,
                 perception: str = "camera"):  # fmt: skip
        super().__init__(in_keys=[], out_keys=[])
        self.feature_storage = feature_storage
        _check_sizes(history_len, horizon, max_objects, radius, curve_decay)
        check_perception(perception)
        self.perception = perception
        self.history_len = history_len
        self.horizon = horizon
        self.max_objects = max_objects
        self.radius = float(radius)
        self.curve_decay = float(curve_decay)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Shapes: tensordict [B, K+H] frames. Returns a window TensorDict of batch size [B]."""
        return build_windows(
            tensordict, history_len=self.history_len, horizon=self.horizon, max_objects=self.max_objects,
            radius=self.radius, curve_decay=self.curve_decay, feature_storage=self.feature_storage,
            perception=self.perception,
        )  # fmt: skip

    def extra_repr(self) -> str:
        return (f"history_len={self.history_len}, horizon={self.horizon}, max_objects={self.max_objects}, "
                f"radius={self.radius}, curve_decay={self.curve_decay}, perception={self.perception!r}")  # fmt: skip


# ============================================================================================
# The dataset: clips of a split -> frame storage -> replay buffer
# ============================================================================================


def _perception_items(td: TensorDictBase) -> dict:
    # The clip's camera detections, or its ground truth as detections when it has none (oracle).
    if keys.CLIP_ACTOR_DETECTED in td.keys(include_nested=True):
        sources = dict(zip(OPTIONAL_CLIP_KEYS, OPTIONAL_CLIP_KEYS, strict=True))
    else:
        sources = {keys.CLIP_ACTOR_DETECTED: keys.CLIP_ACTOR_PRESENT, keys.CLIP_ACTOR_OBSERVED_XY: keys.CLIP_ACTOR_XY,
                   keys.CLIP_ACTOR_OBSERVED_VELOCITY: keys.CLIP_ACTOR_VELOCITY}
    items = {}
    for key, source in sources.items():
        value = torch.as_tensor(td.get(source)).clone()
        items[key] = value.to(torch.float32) if value.is_floating_point() else value
    return items


def _frame_items(td: TensorDictBase, annotation: ClipAnnotation, *, clip: int, start: int, slots: int) -> TensorDict:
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
    for key, value in _perception_items(td).items():  # every stored frame has them (ground truth if the clip has none)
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
    items.set(INFO_CRITICAL_FRAME, column(-1 if annotation.critical_frame is None else annotation.critical_frame))
    return items


# --- optional: cached backbone features (data.feature_cache), read with from_directory(features=tag) ---


def _check_feature_caches(clip_dirs: list[Path], tag: str | None, history_len: int) -> tuple[int | None, torch.dtype]:
    # Pass 1 for the features: every clip has a cache of the same K, D_v and dtype (metadata only).
    if tag is None:
        return None, torch.float32
    metas = [load_feature_meta(path, tag) for path in clip_dirs]
    for path, meta in zip(clip_dirs, metas, strict=True):
        if meta["history_len"] != history_len:
            raise ValueError(f"{path}: feature cache {tag!r} was computed over K={meta['history_len']} frames, the "
                             f"windows use history_len={history_len}; re-cache with --history-len {history_len}")  # fmt: skip
        for name in ("feature_dim", "dtype"):
            if meta[name] != metas[0][name]:
                raise ValueError(f"{path}: feature cache {tag!r} has {name} {meta[name]}, "
                                 f"{clip_dirs[0]} has {metas[0][name]}")  # fmt: skip
    return metas[0]["feature_dim"], getattr(torch, metas[0]["dtype"])


def _write_features(storage: LazyMemmapStorage, path: Path, tag: str, td: TensorDictBase, *, start: int, slots: int,
                    dtype: torch.dtype) -> None:  # fmt: skip
    # One clip's cache -> its T items of the feature storage (actor slots padded with zeros to `slots`).
    T, M = td.get(keys.CLIP_ACTOR_ID).shape
    scene, objects, _, _ = load_features(path, tag, num_frames=T, num_slots=M)  # [T, D_v], [T, M, D_v]
    if M < slots:
        objects = torch.cat((objects, objects.new_zeros(T, slots - M, objects.shape[-1])), dim=1)
    items = TensorDict({keys.SCENE_FEATURE: scene.to(dtype), keys.OBJECT_FEATURE: objects.to(dtype)}, batch_size=[T])
    storage.set(torch.arange(start, start + T), items)


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, unit="clip", desc="loading clips")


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
        annotations: the clips' :class:`ClipAnnotation`, in storage order (``INFO_CLIP``/``keys.WINDOW_CLIP`` index it).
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
        self.history_len, self.horizon, self.max_objects = transform.history_len, transform.horizon, transform.max_objects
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

        Clips are read twice with :func:`~torchrl_riskworld.data.clip.load_clip` (once to size
        and validate, digests included, once to write), never all at once: frames go into the storage with
        ``extend`` in chunks of about ``chunk_frames``.

        Args:
            dataset_dir: a dataset in the ``generate`` layout (``clips/{type}/{name}/``, ``split.json``).
            split: one of :data:`~torchrl_riskworld.data.clip.SPLITS`, or None.
            history_len, horizon, max_objects: K, H, N of the windows (each >= 1).
            radius: candidate radius [m].
            curve_decay: T of the temporal risk target [frames].
            scratch_dir: directory of the memory maps (created; its files are overwritten). Default:
                a fresh temporary directory, removed when the storage is garbage-collected or at exit.
            batch_size: default batch size of ``buffer.sample()``.
            seed: seed of the window sampler's generator (reproducible sampling); None: torch's global one.
            chunk_frames: frames per ``extend`` call.
            progress: show a tqdm progress bar when tqdm is installed.
            features: tag of a feature cache (:mod:`torchrl_riskworld.data.features`) to read into
                the windows' ``("features", "scene")`` / ``("features", "objects")``; None: no
                visual features (the default, nothing else changes).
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
        found = find_clips(dataset_dir, split)
        clip_dirs = [path for path, _ in found]
        # Pass 1: validate every clip and size the storage (memory maps only, dropped at once).
        lengths, slots, annotations = [], 1, []
        for path in clip_dirs:
            td, annotation = load_clip(path)
            lengths.append(td.batch_size[0])
            slots = max(slots, td.get(keys.CLIP_ACTOR_ID).shape[1])
            annotations.append(annotation)
            del td
        feature_dim, feature_dtype = _check_feature_caches(clip_dirs, features, history_len)
        clip_lengths = torch.tensor(lengths, dtype=torch.int64)
        total = int(clip_lengths.sum())
        if scratch_dir is None:
            scratch = Path(tempfile.mkdtemp(prefix="riskworld-clips-"))
            storage = LazyMemmapStorage(total, scratch_dir=scratch, existsok=True, auto_cleanup=True)
        else:
            scratch = Path(scratch_dir)
            scratch.mkdir(parents=True, exist_ok=True)
            storage = LazyMemmapStorage(total, scratch_dir=scratch, existsok=True, auto_cleanup=False)
        transform = WindowTransform(history_len=history_len, horizon=horizon, max_objects=max_objects,
                                    radius=radius, curve_decay=curve_decay, perception=perception)  # fmt: skip
        sampler = WindowSampler(history_len, horizon, seed=seed)
        feature_storage = None
        if features is not None:  # a second storage, fetched at the anchors only (see build_windows)
            feature_storage = LazyMemmapStorage(total, scratch_dir=scratch / "features", existsok=True,
                                                auto_cleanup=scratch_dir is None)  # fmt: skip
            transform.feature_storage = feature_storage
        buffer = TensorDictReplayBuffer(storage=storage, sampler=sampler, transform=transform, batch_size=batch_size)
        # Pass 2: write the frames, a chunk at a time.
        bar = _progress(len(clip_dirs), progress)
        pending: list[TensorDict] = []
        pending_frames = start = 0
        try:
            for clip, path in enumerate(clip_dirs):
                td, annotation = load_clip(path, verify=False)  # its digests were verified in pass 1
                pending.append(_frame_items(td, annotation, clip=clip, start=start, slots=slots))
                if feature_storage is not None:
                    _write_features(feature_storage, path, features, td, start=start, slots=slots, dtype=feature_dtype)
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
        dataset = cls(buffer, annotations, clip_dirs, clip_lengths, num_slots=slots, scratch_dir=scratch,
                      window_transform=transform)  # fmt: skip
        dataset.features, dataset.feature_dim = features, feature_dim
        return dataset

    @property
    def feature_storage(self) -> LazyMemmapStorage | None:
        """Per-frame cached features (``from_directory(features=...)``), indexed like :attr:`storage`; else None."""
        return self.transform.feature_storage

    @classmethod
    def from_config(cls, dataset_dir: str | os.PathLike, cfg, split: str | None = None, **kwargs) -> ClipDataset:
        """:meth:`from_directory` with K, H, N, T and the batch size read from a config.

        ``cfg`` is anything with ``history_len``, ``horizon``, ``max_objects``, ``curve_decay``
        (and optionally ``batch_size``) attributes, e.g. a ``RiskWorldConfig``; other keyword
        arguments go to :meth:`from_directory`.
        """
        kwargs.setdefault("batch_size", getattr(cfg, "batch_size", None))
        return cls.from_directory(
            dataset_dir, split, history_len=cfg.history_len, horizon=cfg.horizon, max_objects=cfg.max_objects,
            curve_decay=cfg.curve_decay, **kwargs,
        )  # fmt: skip

    # --- parts ------------------------------------------------------------------------------
    @property
    def storage(self) -> LazyMemmapStorage:
        return self.buffer.storage

    @property
    def sampler(self) -> WindowSampler:
        return self.buffer.sampler

    @property
    def transform(self) -> WindowTransform:
        """The buffer's :class:`WindowTransform` (transforms appended after it are not applied by :meth:`windows`)."""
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
        return (f"{type(self).__name__}(clips={len(self.annotations)}, frames={self.num_frames}, "
                f"slots={self.num_slots}, K={self.history_len}, H={self.horizon}, N={self.max_objects})")  # fmt: skip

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


def observation_windows(
    clip: TensorDictBase, frame_index: Tensor | None = None, *, history_len: int, max_objects: int, radius: float = 50.0,
    perception: str = "camera",
) -> TensorDict:
    """Model inputs at frames of one clip held in memory, from frames up to t only (live use).

    The windows of :func:`build_windows` without their targets, bookkeeping and logged future
    ego actions (``keys.EGO_FUTURE_ACTION``): what a RiskWorld model or an online monitor reads
    at frame t of a clip that is still being recorded (a simulation, a robot's log). Nothing
    after t is read, and no annotation.

    Args:
        clip: a clip in the on-disk clip format (:mod:`torchrl_riskworld.data.clip`) of T frames,
            e.g. ``Simulation.to_clip()``.
        frame_index: 0-based frames t to build windows at (default: the last frame).
        history_len: K.
        max_objects: N.
        radius: candidate radius around the ego [m].
        perception: ``"camera"`` or ``"oracle"`` (:func:`build_windows`).

    Shapes:
        clip: [T] with M actor slots; frame_index: [B]. Returns a TensorDict of batch size [B] with
        the model's input keys of ``docs/schema.md`` plus ``("objects", "id")`` and ``("objects", "box")``.
    """
    _check_sizes(history_len, 1, max_objects, radius)
    if clip.batch_dims != 1 or clip.batch_size[0] < 1:
        raise ValueError(f"clip must have batch size [T] with T >= 1, got {list(clip.batch_size)}")
    T, M = clip.batch_size[0], clip.get(keys.CLIP_ACTOR_ID).shape[1]
    frame_index = torch.tensor([T - 1]) if frame_index is None else torch.as_tensor(frame_index).reshape(-1)
    if frame_index.numel() and not (0 <= int(frame_index.min()) and int(frame_index.max()) < T):
        raise IndexError(f"frame indices must lie in [0, {T}), got {frame_index.tolist()}")
    unlabelled = ClipAnnotation(name="observed", scenario_type=keys.SCENARIO_TYPES[-1])  # labels are dropped anyway
    items = _frame_items(clip, unlabelled, clip=0, start=0, slots=max(M, 1))  # a frame may hold no actor
    index, _ = window_index(frame_index, frame_index, torch.tensor(T), torch.tensor(0), history_len=history_len,
                            horizon=1)  # fmt: skip
    windows = build_windows(items[index], history_len=history_len, horizon=1, max_objects=max_objects,
                            radius=radius, curve_decay=1.0, perception=perception)  # fmt: skip
    # The logged future actions are the future of this clip, not a decision of whoever reads it live.
    return windows.exclude(keys.TARGET, keys.WINDOW, keys.SCENARIO_TYPE, keys.EGO_FUTURE_ACTION)


def iterate_windows(dataset: ClipDataset, batch_size: int) -> Iterator[TensorDict]:
    """Every (clip, frame) of a :class:`ClipDataset` once, in order, as window batches (see its method)."""
    return dataset.iterate_windows(batch_size)
