"""Synthetic, well-formed batches in the RiskWorld schema, for tests, doctests and benchmarks.

The batch is random but physically consistent: candidates move at constant ego-relative
acceleration, so their history, their logged future (targets) and their distances agree; some
candidates are padding; the risk actor, its event interval and both targets follow the label
rules of :mod:`torchrl_riskworld.data.labels`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import torch
from tensordict import TensorDict
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, save_clip
from torchrl_riskworld.data.labels import object_risk_target, temporal_risk_curve
from torchrl_riskworld.data.metadata import write_metadata
from torchrl_riskworld.geometry import distance

# Typical sizes [m] per category, in the order of keys.OBJECT_CATEGORIES.
_LENGTH = (4.5, 10.0, 0.6, 1.5, 2.2, 1.8)
_WIDTH = (1.9, 2.5, 0.6, 1.5, 0.9, 0.7)
_PIXELS_PER_METRE = 2.5
_IMAGE_SIZE = 256


def make_dummy_batch(
    cfg,
    batch_size: int | Sequence[int],
    num_objects: int | None = None,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """A random, valid RiskWorld batch: every input key, targets, ids, boxes and scenario types.

    Args:
        cfg: a :class:`~torchrl_riskworld.RiskWorldConfig` (sizes K, H, D_v, Δt, T come from it).
        batch_size: leading batch shape ``*B`` (an int or a sequence, e.g. ``[2, 3]``).
        num_objects: N, candidates per frame (default ``cfg.max_objects``). When N > 1 every row
            has at least one padded candidate; the first candidates are the valid ones.
        generator: a ``torch.Generator`` for reproducible batches.

    Returns:
        A :class:`~tensordict.TensorDict` with batch size ``*B``; padded candidates hold zeros.

    Examples:
        >>> import torch
        >>> from torchrl_riskworld import RiskWorldConfig
        >>> cfg = RiskWorldConfig.tiny()
        >>> td = make_dummy_batch(cfg, [2, 3], num_objects=5, generator=torch.Generator().manual_seed(0))
        >>> td["objects", "state"].shape, td["target", "curve"].shape
        (torch.Size([2, 3, 5, 14]), torch.Size([2, 3, 5, 8]))
    """
    B = (batch_size,) if isinstance(batch_size, int) else tuple(batch_size)
    N = cfg.max_objects if num_objects is None else num_objects
    K, H, dt = cfg.history_len, cfg.horizon, cfg.frame_dt
    if N < 1:
        raise ValueError(f"num_objects must be >= 1, got {N}")
    R = math.prod(B)
    g = generator
    # The stages draw from ``g`` in this order; reordering them changes every seeded batch.
    num_valid, mask = _validity(R, N, g)
    objects = _current_objects(R, N, g)
    past = torch.arange(-(K - 1), 1).float()  # [K], the current frame last
    # Some tracks start late: frames before a random first observation are unobserved.
    first_seen = torch.randint(0, K, (R, N), generator=g)
    history_mask = (torch.arange(K) >= first_seen.unsqueeze(-1)) & mask.unsqueeze(-1)  # [R, N, K]
    ego_history, frame, ego_history_mask = _ego_motion(R, K, H, past, dt, g)
    remaining = torch.randint(H // 2, 2 * H, (R,), generator=g)  # frames logged after t
    future_mask = (torch.arange(1, H + 1) <= remaining.unsqueeze(-1)).unsqueeze(-2) & mask.unsqueeze(-1)
    scenario_type, risk, curve = _risk_labels(frame, num_valid, mask, H, cfg.curve_decay, g)
    ids = torch.argsort(torch.rand(R, N, generator=g), dim=-1) + 1
    # Drawn last, so that every other stage keeps its draws: the tracks are not constant velocity, so that
    # a kinematically decoded model (a residual on constant velocity) has something to learn.
    objects = objects._replace(acceleration=torch.randn(R, N, 2, generator=g))  # [m/s²]
    history = objects.features(past, dt)  # [R, N, K, F]
    future = objects.features(torch.arange(1, H + 1).float(), dt)[..., :2]  # [R, N, H, 2], k = 1..H

    valid = mask.unsqueeze(-1)
    td = TensorDict(
        {
            keys.OBJECT_STATE: history[..., -1, :] * valid,
            keys.OBJECT_HISTORY: history * history_mask.unsqueeze(-1),
            keys.OBJECT_HISTORY_MASK: history_mask,
            keys.OBJECT_MASK: mask,
            keys.OBJECT_BOX: _top_down_boxes(objects) * valid,
            keys.OBJECT_ID: torch.where(mask, ids, torch.full_like(ids, -1)),
            keys.EGO_STATE: ego_history[:, -1],
            keys.EGO_HISTORY: ego_history * ego_history_mask.unsqueeze(-1),
            keys.EGO_HISTORY_MASK: ego_history_mask,
            keys.SCENE_FEATURE: torch.randn(R, cfg.visual_dim, generator=g),
            keys.OBJECT_FEATURE: torch.randn(R, N, cfg.visual_dim, generator=g) * valid,
            keys.SCENARIO_TYPE: scenario_type,
            keys.TARGET_RISK: risk.float(),
            keys.TARGET_XY: future * future_mask.unsqueeze(-1),
            keys.TARGET_DIST: distance(future) * future_mask,
            keys.TARGET_CURVE: curve * future_mask,
            keys.FUTURE_MASK: future_mask,
        },
        batch_size=[R],
    )
    return td.reshape(*B)


def randomize_residual(model, std: float = 0.1, generator: torch.Generator | None = None):
    """Give a kinematically decoded model's residual rows random weights, in place; returns the model.

    An untrained kinematic step head decodes exactly constant velocity, whatever the rollout: its
    residual rows start at zero. Tests whose point is that a decode reads the rollout (sampling,
    quantisation, gradients reaching the encoder) start from non-zero rows instead. An absolute
    decoding is left as it is.

    Examples:
        >>> import torch
        >>> from torchrl_riskworld import RiskWorldConfig, make_riskworld
        >>> model = randomize_residual(make_riskworld(RiskWorldConfig.tiny()), generator=torch.Generator())
        >>> bool(model.heads.module.step.net.net[-1].weight[:3].abs().sum() > 0)
        True
    """
    step = model.heads.module.step
    if step.decoding == "kinematic":
        last = step.net.net[-1]  # MLP: Linear, LayerNorm, SiLU, Linear; rows x, y, dist, curve
        with torch.no_grad():
            last.weight[:3] = torch.randn(last.weight[:3].shape, generator=generator) * std
    return model


def _uniform(low: float, high: float, *shape: int, generator: torch.Generator | None) -> Tensor:
    return low + (high - low) * torch.rand(*shape, generator=generator)


def _validity(R: int, N: int, g: torch.Generator | None) -> tuple[Tensor, Tensor]:
    # Rows keep between ceil(N/2) and N-1 candidates (all of them when N = 1): (num_valid [R], mask [R, N]).
    low = max(1, (N + 1) // 2)
    high = max(low, N - 1)
    num_valid = torch.randint(low, high + 1, (R,), generator=g)
    return num_valid, torch.arange(N) < num_valid.unsqueeze(-1)


class _Objects(NamedTuple):
    """Candidates at t, moving at constant ego-relative acceleration."""

    xy: Tensor  # [R, N, 2] [m]
    velocity: Tensor  # [R, N, 2] [m/s]
    heading: Tensor  # [R, N] [rad]
    length: Tensor  # [R, N] [m]
    width: Tensor  # [R, N] [m]
    one_hot: Tensor  # [R, N, C] category
    acceleration: Tensor | None = None  # [R, N, 2] [m/s²]; None: constant velocity

    def features(self, offset_steps: Tensor, dt: float) -> Tensor:
        """Object features at t + offset (offset in frames, negative = past): [T] -> [R, N, T, F]."""
        R, N = self.heading.shape
        T = offset_steps.shape[-1]
        tau = (offset_steps * dt).unsqueeze(-1)  # [T, 1] [s]
        position = self.xy.unsqueeze(-2) + self.velocity.unsqueeze(-2) * tau
        velocity = self.velocity.unsqueeze(-2).expand(R, N, T, 2)
        if self.acceleration is not None:
            position = position + 0.5 * self.acceleration.unsqueeze(-2) * tau**2
            velocity = velocity + self.acceleration.unsqueeze(-2) * tau
        cos, sin = torch.cos(self.heading), torch.sin(self.heading)
        shape_and_heading = torch.stack((cos, sin, self.length, self.width), dim=-1)  # [R, N, 4]
        static = torch.cat((shape_and_heading, self.one_hot), dim=-1)  # [R, N, 4 + C]
        static = static.unsqueeze(-2).expand(R, N, T, -1)
        return torch.cat((position, velocity, static), dim=-1)  # [R, N, T, F]


def _current_objects(R: int, N: int, g: torch.Generator | None) -> _Objects:
    xy = torch.stack(
        (_uniform(-30.0, 50.0, R, N, generator=g), _uniform(-10.0, 10.0, R, N, generator=g)), dim=-1
    )  # [R, N, 2]
    velocity = torch.stack(
        (torch.randn(R, N, generator=g) * 5.0, torch.randn(R, N, generator=g) * 0.8), dim=-1
    )  # [R, N, 2]
    heading = torch.randn(R, N, generator=g) * 0.1
    category = torch.multinomial(torch.tensor([0.7, 0.15, 0.05, 0.1]), R * N, replacement=True, generator=g)
    category = category.reshape(R, N)
    length = torch.tensor(_LENGTH)[category] * _uniform(0.9, 1.1, R, N, generator=g)
    width = torch.tensor(_WIDTH)[category] * _uniform(0.9, 1.1, R, N, generator=g)
    one_hot = torch.nn.functional.one_hot(category, len(keys.OBJECT_CATEGORIES)).float()
    return _Objects(xy, velocity, heading, length, width, one_hot)


def _ego_motion(
    R: int, K: int, H: int, past: Tensor, dt: float, g: torch.Generator | None
) -> tuple[Tensor, Tensor, Tensor]:
    # Speed, acceleration and yaw rate, consistent over the history (past [K] in frames, 0 last), the
    # current frame's index in its clip, and which history frames the clip holds.
    ego_speed = _uniform(5.0, 30.0, R, generator=g)
    ego_acc = torch.randn(R, generator=g)
    ego_yaw_rate = torch.randn(R, generator=g) * 0.05
    ego_history = torch.stack(
        (
            ego_speed.unsqueeze(-1) + ego_acc.unsqueeze(-1) * past * dt,
            ego_acc.unsqueeze(-1).expand(R, K),
            ego_yaw_rate.unsqueeze(-1).expand(R, K),
        ),
        dim=-1,
    )  # [R, K, F_ego]
    frame = torch.randint(K - 1, K - 1 + 4 * H, (R,), generator=g)  # current frame index in its clip
    ego_history_mask = torch.arange(K) >= (K - 1 - frame).clamp_min(0).unsqueeze(-1)  # [R, K]
    return ego_history, frame, ego_history_mask


def _risk_labels(
    frame: Tensor, num_valid: Tensor, mask: Tensor, H: int, decay: float, g: torch.Generator | None
) -> tuple[Tensor, Tensor, Tensor]:
    # Scenario type [R], risk target [R, N] and temporal risk curve [R, N, H], by the label rules.
    R, N = mask.shape
    scenario_type = torch.randint(0, len(keys.SCENARIO_TYPES), (R,), generator=g)
    risk_index = (torch.rand(R, generator=g) * num_valid).long()  # a valid candidate
    has_risk = scenario_type != keys.SCENARIO_TYPES.index("non-interactive")
    is_risk_actor = (torch.arange(N) == risk_index.unsqueeze(-1)) & has_risk.unsqueeze(-1) & mask
    start = frame + torch.randint(-H // 2, H + 1, (R,), generator=g)
    point_event = scenario_type == keys.SCENARIO_TYPES.index("collision")
    end = torch.where(point_event, start, start + torch.randint(0, H, (R,), generator=g))
    curve = temporal_risk_curve(frame, start, end, horizon=H, decay=decay)  # [R, H]
    curve = curve.unsqueeze(-2) * is_risk_actor.unsqueeze(-1)  # [R, N, H]
    risk = object_risk_target(frame, is_risk_actor, scenario_type, start, end)
    return scenario_type, risk, curve


def _top_down_boxes(objects: _Objects) -> Tensor:
    # Pixel boxes [R, N, 4] in a top-down, ego-centred view (x forward = up, y left = left).
    centre_u = _IMAGE_SIZE / 2 - objects.xy[..., 1] * _PIXELS_PER_METRE
    centre_v = _IMAGE_SIZE / 2 - objects.xy[..., 0] * _PIXELS_PER_METRE
    half_u, half_v = objects.width * _PIXELS_PER_METRE / 2, objects.length * _PIXELS_PER_METRE / 2
    box = torch.stack((centre_u - half_u, centre_v - half_v, centre_u + half_u, centre_v + half_v), dim=-1)
    return box.clamp(0, _IMAGE_SIZE)


def make_dummy_clip(
    num_frames: int = 60,
    num_actors: int = 6,
    scenario_type: str = "interactive",
    generator: torch.Generator | None = None,
    name: str = "dummy",
):
    """A small, valid clip in the on-disk clip format (:mod:`torchrl_riskworld.data.clip_format`).

    The ego drives along +x at 15 m/s; actors move at constant velocity around it and some
    enter late or leave early. Actor slot 0 is the risk actor (unless non-interactive), present
    throughout; its event is a window in the middle of the clip (a point event for collisions).

    Returns:
        ``(td, annotation)``: a TensorDict of batch size [T] and a ``ClipAnnotation``.

    Examples:
        >>> td, annotation = make_dummy_clip(num_frames=10, num_actors=3)
        >>> td["actors", "xy"].shape, annotation.scenario_type
        (torch.Size([10, 3, 2]), 'interactive')
    """
    T, M, g = num_frames, num_actors, generator
    dt = 0.05
    time = torch.arange(T, dtype=torch.float32) * dt  # [T] [s]
    ego_x = 15.0 * time
    start = torch.stack(
        (torch.rand(M, generator=g) * 80 - 30, (torch.randint(-1, 2, (M,), generator=g) * 4.0)), -1
    )
    velocity = torch.stack((10.0 + 10 * torch.rand(M, generator=g), torch.zeros(M)), -1)  # [M, 2] [m/s]
    xy = start + velocity * time[:, None, None]  # [T, M, 2]
    enter = torch.randint(0, max(1, T // 3), (M,), generator=g)
    leave = T - torch.randint(0, max(1, T // 3), (M,), generator=g)
    present = (torch.arange(T)[:, None] >= enter) & (torch.arange(T)[:, None] < leave)  # [T, M]
    present[:, 0] = True
    category = torch.randint(0, len(keys.OBJECT_CATEGORIES), (M,), generator=g)
    box_xy = 128 + (xy - torch.stack((ego_x, torch.zeros(T)), -1)[:, None]) * _PIXELS_PER_METRE
    box = torch.cat((box_xy - 5, box_xy + 5), -1)
    td = TensorDict(
        {
            keys.CLIP_FRAME: torch.arange(T) + 1,
            keys.CLIP_EGO_XY: torch.stack((ego_x, torch.zeros(T)), -1),
            keys.CLIP_EGO_HEADING: torch.zeros(T),
            keys.CLIP_EGO_SPEED: torch.full((T,), 15.0),
            keys.CLIP_EGO_ACCELERATION: torch.zeros(T),
            keys.CLIP_EGO_YAW_RATE: torch.zeros(T),
            keys.CLIP_EGO_LENGTH: torch.full((T,), 4.5),
            keys.CLIP_EGO_WIDTH: torch.full((T,), 1.9),
            keys.CLIP_ACTOR_ID: (torch.arange(M) + 100).expand(T, M).clone(),
            keys.CLIP_ACTOR_PRESENT: present,
            keys.CLIP_ACTOR_XY: xy,
            keys.CLIP_ACTOR_HEADING: torch.zeros(T, M),
            keys.CLIP_ACTOR_VELOCITY: velocity.expand(T, M, 2).clone(),
            keys.CLIP_ACTOR_LENGTH: torch.tensor(_LENGTH)[category].expand(T, M).clone(),
            keys.CLIP_ACTOR_WIDTH: torch.tensor(_WIDTH)[category].expand(T, M).clone(),
            keys.CLIP_ACTOR_CATEGORY: category.expand(T, M).clone(),
            keys.CLIP_ACTOR_BOX: box,
            keys.CLIP_ACTOR_BOX_VISIBLE: present.clone(),
        },
        batch_size=[T],
    )
    first, middle = 1, 1 + T // 2
    if scenario_type == "non-interactive":
        annotation = ClipAnnotation(
            name=name, scenario_type=scenario_type, road_family="highway", layout_id="dummy"
        )
    else:
        window = [middle, middle] if scenario_type == "collision" else [max(first, middle - 5), middle + 5]
        window[1] = min(window[1], T)
        annotation = ClipAnnotation(
            name=name,
            scenario_type=scenario_type,
            risk_actor_ids=[100],
            event_interval=list(window),
            behavior_window=None if scenario_type == "collision" else list(window),
            critical_frame=window[0],
            road_family="highway",
            layout_id="dummy",
        )
    return td, annotation


def make_dummy_dataset(root, *, per_split: int = 1, num_frames: int = 30, num_actors: int = 5, corrupt=None):
    """A dataset directory of :func:`make_dummy_clip` clips: every type in every split, with metadata.

    Args:
        root: the directory to write (``root/clips/{type}/{name}``, RiskBench-format metadata, split.json).
        per_split: clips of each type in each split.
        num_frames, num_actors: size of every clip.
        corrupt: optional ``corrupt(name, clip)`` called on each clip before it is saved (tests of
            causality edit the future of a clip with it).

    Returns:
        ``root`` (a ``pathlib.Path``).
    """
    root = Path(root)
    index = 0
    for split in ("train", "val", "test"):
        for _ in range(per_split):
            for scenario_type in keys.SCENARIO_TYPES:
                name = f"dummy-{index}_00000_s{index}_clear_"
                clip, annotation = make_dummy_clip(
                    num_frames=num_frames,
                    num_actors=num_actors,
                    scenario_type=scenario_type,
                    name=name,
                    generator=torch.Generator().manual_seed(index),
                )
                annotation.split = split
                if corrupt is not None:
                    corrupt(name, clip)
                save_clip(root / "clips" / scenario_type / name, clip, annotation)
                index += 1
    write_metadata(root)
    return root
