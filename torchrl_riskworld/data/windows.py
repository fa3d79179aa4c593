"""Training windows: the [B, K+H] frames fetched around each anchor → the window TensorDict of
``docs/schema.md``.

:func:`build_windows` is vectorised over the batch; :class:`WindowTransform` runs it inside a replay buffer
and
:func:`observation_windows` builds the inputs at frames of one clip held in memory (live use). The frames of
a window and their coordinate frames are described in ``docs/data.md``, "Windows".
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data.replay_buffers.storages import Storage
from torchrl.envs.transforms import Transform

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation
from torchrl_riskworld.data.frame_storage import (
    INFO_BEHAVIOR_END,
    INFO_BEHAVIOR_START,
    INFO_CLIP,
    INFO_CLIP_START,
    INFO_CRITICAL_FRAME,
    INFO_EVENT_END,
    INFO_EVENT_START,
    INFO_FRAME_INDEX,
    INFO_HAS_EVENT,
    INFO_RISK_SLOT,
    INFO_SCENARIO_TYPE,
    _check_sizes,
    _frame_items,
    window_index,
)
from torchrl_riskworld.data.labels import object_risk_target, temporal_risk_curve
from torchrl_riskworld.data.perception import check_perception, perceived
from torchrl_riskworld.geometry import distance, to_ego_frame, vector_to_ego_frame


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

    Candidates are the actors perceived at t (``perception``: ``"camera"`` detections, else ``"oracle"``
    ground truth) within ``radius`` of the ego, nearest first, at most N; history frames hold the actor
    relative to the ego at j, rotated into the ego frame at t; targets the ground-truth actor minus ego
    at t+k in the same frame. Outside the anchor's clip everything is masked and zero. Risk and curve
    targets concern the main risk actor only. ``feature_storage`` (``ClipDataset.feature_storage``) adds
    the cached features at t. Details: ``docs/data.md``, "Windows".

    Args:
        frames: frames as stored by :class:`~torchrl_riskworld.data.clip_dataset.ClipDataset`, e.g.
            ``storage[index]`` with ``index`` from
            :class:`~torchrl_riskworld.data.frame_storage.WindowSampler`.
        history_len, horizon, max_objects: K, H, N.
        radius: candidate radius around the ego [m]. curve_decay: T of the temporal risk target [frames].

    Shapes:
        frames: [B, K+H] with M actor slots. Returns a TensorDict of batch size [B] with the keys of
        ``docs/schema.md``, the ``WINDOW_*`` bookkeeping and ``keys.EGO_FUTURE_ACTION`` [B, H, 2].
    """
    _check_sizes(history_len, horizon, max_objects, radius, curve_decay)
    K, H = history_len, horizon
    if frames.batch_dims != 2 or frames.batch_size[1] != K + H:
        raise ValueError(
            f"frames must have batch size [B, K+H] = [B, {K + H}], got {list(frames.batch_size)}"
        )
    valid = _frame_validity(frames, K - 1, H)  # [B, L]
    ego = _ego_motion(frames)
    objects = _object_windows(
        frames, valid, ego, K, max_objects=max_objects, radius=radius, perception=perception
    )
    slot, mask, history = objects["slot"], objects["mask"], objects["history"]
    info = frames[:, K - 1]  # [B] bookkeeping and clip keys at the anchor
    risk, curve = _risk_targets(info, slot, mask, objects["future_mask"], horizon=H, curve_decay=curve_decay)
    dtype = torch.get_default_dtype()
    visual = {} if feature_storage is None else _cached_features(feature_storage, info, slot, mask, dtype)
    ego_history, ego_future_action = _ego_history(frames, ego["speed"], valid, K)
    return TensorDict(
        {
            **visual,
            keys.OBJECT_STATE: history[:, :, -1].to(dtype),
            keys.OBJECT_HISTORY: history.to(dtype),
            keys.OBJECT_HISTORY_MASK: objects["history_mask"],
            keys.OBJECT_MASK: mask,
            keys.OBJECT_BOX: objects["box"].to(dtype),
            keys.OBJECT_ID: objects["id"],
            keys.EGO_STATE: ego_history[:, -1].to(dtype),
            keys.EGO_HISTORY: ego_history.to(dtype),
            keys.EGO_HISTORY_MASK: valid[:, :K],
            keys.EGO_FUTURE_ACTION: ego_future_action.to(dtype),
            keys.SCENARIO_TYPE: info.get(INFO_SCENARIO_TYPE),
            keys.TARGET_RISK: risk.to(dtype),
            keys.TARGET_XY: objects["target_xy"].to(dtype),
            keys.TARGET_DIST: distance(objects["target_xy"]).to(dtype),  # [B, N, H], 0 under the mask
            keys.TARGET_CURVE: curve.to(dtype),
            keys.FUTURE_MASK: objects["future_mask"],
            keys.WINDOW_CLIP: info.get(INFO_CLIP),
            keys.WINDOW_FRAME: info.get(keys.CLIP_FRAME),
            keys.WINDOW_FRAME_INDEX: info.get(INFO_FRAME_INDEX),
            keys.WINDOW_CRITICAL_FRAME: info.get(INFO_CRITICAL_FRAME),
            keys.WINDOW_ANCHOR: info.get(INFO_CLIP_START) + info.get(INFO_FRAME_INDEX),
            keys.WINDOW_VALID: valid,
        },
        batch_size=frames.batch_size[:1],
        device=frames.device,
    )


# --- the stages of build_windows --------------------------------------------------------------


def _frame_validity(frames: TensorDictBase, t: int, horizon: int) -> Tensor:
    # Each fetched frame is valid when it is of the anchor's clip and the frame index the window asks for.
    clip = frames.get(INFO_CLIP)  # [B, L]
    frame_index = frames.get(INFO_FRAME_INDEX)  # [B, L]
    offsets = torch.arange(-t, horizon + 1, device=clip.device)  # [L]
    return (clip == clip[:, t : t + 1]) & (frame_index == frame_index[:, t : t + 1] + offsets)  # [B, L]


def _object_windows(
    frames: TensorDictBase,
    valid: Tensor,
    ego: dict[str, Tensor],
    K: int,
    *,
    max_objects: int,
    radius: float,
    perception: str,
) -> dict[str, Tensor]:
    # The candidates at t and their history, masks, future targets, boxes and ids, gathered at their slots.
    t = K - 1
    present = frames.get(keys.CLIP_ACTOR_PRESENT)  # [B, L, M] ground truth: the targets
    detected, observed_xy, observed_velocity = perceived(
        frames, perception
    )  # [B, L, M], [B, L, M, 2] x2: the inputs
    actor_xy = frames.get(keys.CLIP_ACTOR_XY).float()  # [B, L, M, 2] ground truth
    seen_xy = torch.where(
        detected[:, :K].unsqueeze(-1), observed_xy[:, :K].float(), actor_xy[:, :K]
    )  # [B, K, M, 2]
    slot, mask = _candidates(
        seen_xy[:, t], ego["xy"][:, t], detected[:, t], max_objects=max_objects, radius=radius
    )
    rel_xy, features = _actor_features(frames, actor_xy, seen_xy, observed_velocity[:, :K].float(), ego, t)
    seen = (
        _at_slots(present, slot) & valid.unsqueeze(1) & mask.unsqueeze(-1)
    )  # [B, N, L] recorded (ground truth)
    history_mask = (
        _at_slots(detected[:, :K], slot) & valid[:, :K].unsqueeze(1) & mask.unsqueeze(-1)
    )  # [B, N, K]
    # masked_fill, not a product: a NaN under a mask must become 0 too
    history = _at_slots(features, slot).masked_fill_(~history_mask.unsqueeze(-1), 0.0)  # [B, N, K, F_obj]
    # Future targets over t+1 … t+H, masked past the clip's end and where the actor is absent.
    future_mask = seen[:, :, K:]  # [B, N, H]
    target_xy = _at_slots(rel_xy[:, K:], slot).masked_fill_(~future_mask.unsqueeze(-1), 0.0)  # [B, N, H, 2]
    at_t = frames[:, t]
    rows = torch.arange(slot.shape[0], device=slot.device).unsqueeze(-1)  # [B, 1]
    box = (
        at_t.get(keys.CLIP_ACTOR_BOX).float()[rows, slot].masked_fill_(~mask.unsqueeze(-1), 0.0)
    )  # [B, N, 4]
    ids = at_t.get(keys.CLIP_ACTOR_ID)[rows, slot]  # [B, N]
    return {
        "slot": slot,
        "mask": mask,
        "history": history,
        "history_mask": history_mask,
        "future_mask": future_mask,
        "target_xy": target_xy,
        "box": box,
        "id": torch.where(mask, ids, torch.full_like(ids, -1)),
    }


def _ego_motion(frames: TensorDictBase) -> dict[str, Tensor]:
    # The ego's pose and velocity at every fetched frame: xy [B, L, 2], heading [B, L], speed [B, L],
    # velocity.
    heading = frames.get(keys.CLIP_EGO_HEADING).float()
    speed = frames.get(keys.CLIP_EGO_SPEED).float()
    velocity = speed.unsqueeze(-1) * torch.stack((torch.cos(heading), torch.sin(heading)), -1)  # [B, L, 2]
    return {
        "xy": frames.get(keys.CLIP_EGO_XY).float(),
        "heading": heading,
        "speed": speed,
        "velocity": velocity,
    }


def _candidates(
    seen_xy: Tensor, ego_xy: Tensor, detected: Tensor, *, max_objects: int, radius: float
) -> tuple[Tensor, Tensor]:
    # Candidates at t: perceived, within the radius, nearest first (ties by slot), at most N.
    # seen_xy [B, M, 2], ego_xy [B, 2], detected [B, M] -> slot [B, N] (meaningful where mask), mask [B, N].
    B, N = seen_xy.shape[0], max_objects
    dist_t = distance(seen_xy, ego_xy.unsqueeze(1))  # [B, M]
    eligible = detected & (dist_t <= radius)  # [B, M]
    order = torch.sort(dist_t.masked_fill(~eligible, math.inf), dim=-1, stable=True).indices[
        :, :N
    ]  # [B, min(N, M)]
    mask = eligible.gather(1, order)  # [B, min(N, M)]
    if order.shape[1] < N:
        pad = N - order.shape[1]
        order = torch.cat((order, order.new_zeros(B, pad)), dim=1)
        mask = torch.cat((mask, mask.new_zeros(B, pad)), dim=1)
    return order, mask


def _actor_features(
    frames: TensorDictBase,
    actor_xy: Tensor,
    seen_xy: Tensor,
    velocity: Tensor,
    ego: dict[str, Tensor],
    t: int,
) -> tuple[Tensor, Tensor]:
    # Per actor slot (cheap: no candidate dimension yet): ground-truth positions relative to the ego,
    # rotated into the ego frame at t, for the targets [B, L, M, 2], and the perceived history
    # features [B, K, M, F_obj] (actor minus ego at each frame j, rotated into the ego frame at t).
    K = t + 1
    heading = ego["heading"][:, t].view(-1, 1, 1)
    rel_xy = to_ego_frame(actor_xy, ego["xy"].unsqueeze(2), heading)  # [B, L, M, 2] ground truth (targets)
    seen_rel_xy = to_ego_frame(
        seen_xy, ego["xy"][:, :K].unsqueeze(2), heading
    )  # [B, K, M, 2] perceived (inputs)
    rel_velocity = vector_to_ego_frame(
        velocity - ego["velocity"][:, :K].unsqueeze(2), heading
    )  # [B, K, M, 2]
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
    return rel_xy, features


def _at_slots(x: Tensor, slot: Tensor) -> Tensor:
    # [B, L', M, *] -> [B, N, L', *] at the candidates' slots [B, N]
    B = x.shape[0]
    rows = torch.arange(B, device=x.device).view(B, 1, 1)
    return x[rows, torch.arange(x.shape[1], device=x.device).view(1, 1, -1), slot.unsqueeze(-1)]


def _ego_history(frames: TensorDictBase, ego_speed: Tensor, valid: Tensor, K: int) -> tuple[Tensor, Tensor]:
    # Ego motion over t-K+1 … t [B, K, F_ego], zero outside the clip, and the ego's actions over
    # t+1 … t+H [B, H, 2] (keys.EGO_ACTION_FIELDS): the logged acceleration and yaw rate at t+k are
    # finite differences (v_{t+k} - v_{t+k-1}) / Δt, i.e. what the ego did during the step into t+k,
    # which is the action an action-conditioned rollout reads for its step k. Zero past the clip's
    # end; the mask is the window validity (keys.WINDOW_VALID[:, K:]), the ego has no other.
    acceleration = frames.get(keys.CLIP_EGO_ACCELERATION).float()  # [B, L]
    yaw_rate = frames.get(keys.CLIP_EGO_YAW_RATE).float()  # [B, L]
    history = torch.stack((ego_speed[:, :K], acceleration[:, :K], yaw_rate[:, :K]), dim=-1)
    history = history.masked_fill_(~valid[:, :K].unsqueeze(-1), 0.0)  # [B, K, F_ego]
    future_action = torch.stack((acceleration[:, K:], yaw_rate[:, K:]), dim=-1)
    return history, future_action.masked_fill_(~valid[:, K:].unsqueeze(-1), 0.0)  # [B, H, 2]


def _risk_targets(
    info: TensorDictBase, slot: Tensor, mask: Tensor, future_mask: Tensor, *, horizon: int, curve_decay: float
) -> tuple[Tensor, Tensor]:
    # Labels of the clip's main risk actor at the anchor: risk [B, N] and temporal risk curve [B, N, H],
    # zero for every other candidate and, for the curve, wherever the future is masked.
    frame_t = info.get(keys.CLIP_FRAME)  # [B]
    risk_slot = info.get(INFO_RISK_SLOT)
    is_risk = (slot == risk_slot.unsqueeze(-1)) & (risk_slot >= 0).unsqueeze(-1) & mask  # [B, N]
    risk = object_risk_target(
        frame_t,
        is_risk,
        info.get(INFO_SCENARIO_TYPE),
        info.get(INFO_BEHAVIOR_START),
        info.get(INFO_BEHAVIOR_END),
    )
    curve = temporal_risk_curve(
        frame_t, info.get(INFO_EVENT_START), info.get(INFO_EVENT_END), horizon=horizon, decay=curve_decay
    )  # [B, H]
    curve_on = is_risk & info.get(INFO_HAS_EVENT).unsqueeze(-1)  # [B, N]
    return risk, curve.unsqueeze(1).masked_fill(~(curve_on.unsqueeze(-1) & future_mask), 0.0)  # [B, N, H]


def _cached_features(
    feature_storage: Storage | TensorDictBase,
    info: TensorDictBase,
    slot: Tensor,
    mask: Tensor,
    dtype: torch.dtype,
) -> dict[tuple[str, str], Tensor]:
    # Cached backbone features (data.features) of frame t only: scene [B, D_v], candidates [B, N, D_v].
    anchor = info.get(INFO_CLIP_START) + info.get(INFO_FRAME_INDEX)  # [B] flat index of frame t
    at_t = feature_storage.get(anchor) if isinstance(feature_storage, Storage) else feature_storage[anchor]
    rows = torch.arange(slot.shape[0], device=slot.device).unsqueeze(-1)  # [B, 1]
    object_feature = at_t.get(keys.OBJECT_FEATURE)[rows, slot]  # [B, N, D_v]
    return {
        keys.SCENE_FEATURE: at_t.get(keys.SCENE_FEATURE).to(dtype),  # [B, D_v]
        keys.OBJECT_FEATURE: object_feature.to(dtype).masked_fill_(~mask.unsqueeze(-1), 0.0),
    }


# --- in a replay buffer, and live ---------------------------------------------------------------


class WindowTransform(Transform):
    """A replay-buffer transform: the [B, K+H] frames a :class:`WindowSampler` fetched → windows [B].

    ``forward`` calls :func:`build_windows`; the inverse (run by ``extend``) leaves frames as
    they are. Keyword arguments are those of :func:`build_windows` (``feature_storage``: the
    per-frame cached features, None without).
    """

    def __init__(
        self,
        *,
        history_len: int,
        horizon: int,
        max_objects: int,
        radius: float = 50.0,
        curve_decay: float,
        feature_storage: Storage | TensorDictBase | None = None,
        perception: str = "camera",
    ):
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
            tensordict,
            history_len=self.history_len,
            horizon=self.horizon,
            max_objects=self.max_objects,
            radius=self.radius,
            curve_decay=self.curve_decay,
            feature_storage=self.feature_storage,
            perception=self.perception,
        )

    def extra_repr(self) -> str:
        return (
            f"history_len={self.history_len}, horizon={self.horizon}, max_objects={self.max_objects}, "
            f"radius={self.radius}, curve_decay={self.curve_decay}, perception={self.perception!r}"
        )


def observation_windows(
    clip: TensorDictBase,
    frame_index: Tensor | None = None,
    *,
    history_len: int,
    max_objects: int,
    radius: float = 50.0,
    perception: str = "camera",
) -> TensorDict:
    """Model inputs at frames of one clip held in memory, from frames up to t only (live use).

    The windows of :func:`build_windows` without their targets, bookkeeping and logged future
    ego actions (``keys.EGO_FUTURE_ACTION``): what a RiskWorld model or an online monitor reads
    at frame t of a clip that is still being recorded (a simulation, a robot's log). Nothing
    after t is read, and no annotation.

    Args:
        clip: a clip in the on-disk clip format (:mod:`torchrl_riskworld.data.clip_format`) of T frames,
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
    unlabelled = ClipAnnotation(
        name="observed", scenario_type=keys.SCENARIO_TYPES[-1]
    )  # labels are dropped anyway
    items = _frame_items(clip, unlabelled, clip=0, start=0, slots=max(M, 1))  # a frame may hold no actor
    index, _ = window_index(
        frame_index, frame_index, torch.tensor(T), torch.tensor(0), history_len=history_len, horizon=1
    )
    windows = build_windows(
        items[index],
        history_len=history_len,
        horizon=1,
        max_objects=max_objects,
        radius=radius,
        curve_decay=1.0,
        perception=perception,
    )
    # The logged future actions are the future of this clip, not a decision of whoever reads it live.
    return windows.exclude(keys.TARGET, keys.WINDOW, keys.SCENARIO_TYPE, keys.EGO_FUTURE_ACTION)
