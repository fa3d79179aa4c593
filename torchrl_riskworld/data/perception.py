"""A front camera's view of a clip: which actors it detects, and where it sees them.

RiskBench lists the actors of its 120° front camera; a generated clip records every actor within
the radius. :func:`camera_perception` derives, from the recorded ground truth, the actors a front
camera would detect (inside the field of view, within range, not wholly hidden behind another
object, not dropped) and their noisy positions and velocities. :func:`perceived` is what every
consumer reads: the detections when a clip has them, the ground truth (oracle perception) otherwise.

Examples:
    >>> import torch
    >>> cfg = CameraConfig()
    >>> # an actor 20 m ahead is in the 120° field of view, one 20 m behind is not
    >>> in_field_of_view(torch.tensor([[20.0, 0.0], [-20.0, 0.0]]), cfg.field_of_view)
    tensor([ True, False])
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.geometry import box_corners, distance, segment_hits_box, to_ego_frame
from torchrl_riskworld.keys import PERCEPTIONS

__all__ = [
    "DEFAULT_CAMERA",
    "CameraConfig",
    "camera_perception",
    "check_perception",
    "in_field_of_view",
    "occluded",
    "perceived",
    "PERCEPTIONS",
]


@dataclass(frozen=True)
class CameraConfig:
    """The front camera's model.

    Attributes:
        field_of_view: horizontal field of view, centred on the ego's heading [deg] (RiskBench: 120).
        range: farthest detection, centre distance [m].
        position_noise: standard deviation of the detected position, ``a + b · distance`` [m]:
            ``(a, b)``.
        velocity_noise: standard deviation of the detected velocity, per axis [m/s].
        drop_probability: chance that a visible actor is missed in a frame.
        sample_points: an actor is hidden when the sight lines to its centre and to each of its
            four corners all pass through another object's box; these 5 points are sampled.
    """

    field_of_view: float = 120.0
    range: float = 50.0
    position_noise: tuple[float, float] = (0.05, 0.01)
    velocity_noise: float = 0.3
    drop_probability: float = 0.05


DEFAULT_CAMERA = CameraConfig()


def in_field_of_view(local_xy: Tensor, field_of_view: float) -> Tensor:
    """Whether points in the ego frame (x forward) lie inside a ``field_of_view`` [deg] cone ahead.

    Shapes:
        local_xy: [*, 2] [m]. Returns [*] bool.
    """
    bearing = torch.atan2(local_xy[..., 1], local_xy[..., 0]).abs()
    return (local_xy[..., 0] > 0) & (bearing <= math.radians(field_of_view) / 2)


def occluded(camera: Tensor, points: Tensor, corners: Tensor, present: Tensor) -> Tensor:
    """Whether each actor is wholly hidden: every sight line to its sample points crosses another box.

    Args:
        camera: the camera position per frame [m].
        points: each actor's sample points (centre and corners) [m].
        corners: each actor's box corners, the occluders [m].
        present: which actors exist (only those occlude).

    Shapes:
        camera: [T, 2]; points: [T, M, P, 2]; corners: [T, M, 4, 2]; present: [T, M]. Returns [T, M] bool.
    """
    T, M, P, _ = points.shape
    start = camera.view(T, 1, 1, 1, 2).expand(T, M, P, M, 2)
    end = points.unsqueeze(3).expand(T, M, P, M, 2)
    boxes = corners.view(T, 1, 1, M, 4, 2).expand(T, M, P, M, 4, 2)
    hits = segment_hits_box(start, end, boxes)  # [T, M(target), P, M(occluder)]
    others = ~torch.eye(M, dtype=torch.bool, device=present.device)  # an actor never hides itself
    hits = hits & (others.view(1, M, 1, M) & present.view(T, 1, 1, M))
    return hits.any(-1).all(-1)


def camera_perception(
    clip: TensorDictBase,
    config: CameraConfig = DEFAULT_CAMERA,
    *,
    generator: torch.Generator | None = None,
    seed: int | None = None,
) -> dict:
    """The front camera's detections of a clip's recorded actors.

    The drops and the noise come from ``generator``, drawn for all the clip's slots at once; or, with
    ``seed``, per actor from a generator seeded by ``(seed, actor id)``, so an actor's detections do
    not depend on which other actors the clip holds (a look-alike pair's two clips share them up to
    t_d although one branch may see an actor the other never meets).

    Returns:
        ``{keys.CLIP_ACTOR_DETECTED: [T, M] bool, keys.CLIP_ACTOR_OBSERVED_XY: [T, M, 2],
        keys.CLIP_ACTOR_OBSERVED_VELOCITY: [T, M, 2]}``: an actor is detected in a frame when it is
        present, its centre within ``range``, a corner or its centre inside the field of view, it is
        not wholly occluded (:func:`occluded`) and not dropped; observed values are zero where undetected.
    """
    if seed is not None and generator is not None:
        raise ValueError("camera_perception takes a generator or a seed, not both")
    present = clip.get(keys.CLIP_ACTOR_PRESENT)
    T, M = present.shape
    xy = clip.get(keys.CLIP_ACTOR_XY).float()
    ego_xy = clip.get(keys.CLIP_EGO_XY).float()
    ego_heading = clip.get(keys.CLIP_EGO_HEADING).float()
    corners = box_corners(
        xy,
        clip.get(keys.CLIP_ACTOR_HEADING).float(),
        clip.get(keys.CLIP_ACTOR_LENGTH).float(),
        clip.get(keys.CLIP_ACTOR_WIDTH).float(),
    )  # [T, M, 4, 2]
    points = torch.cat((xy.unsqueeze(2), corners), dim=2)  # [T, M, 5, 2]
    local = to_ego_frame(points, ego_xy.view(T, 1, 1, 2), ego_heading.view(T, 1, 1))  # [T, M, 5, 2]
    # The camera sits at the ego's front bumper.
    half_length = clip.get(keys.CLIP_EGO_LENGTH).float() / 2
    camera = ego_xy + half_length.unsqueeze(-1) * torch.stack(
        (torch.cos(ego_heading), torch.sin(ego_heading)), -1
    )
    local = local - torch.stack((half_length, torch.zeros_like(half_length)), -1).view(T, 1, 1, 2)
    visible = in_field_of_view(local, config.field_of_view).any(-1)  # [T, M]
    near = distance(xy, ego_xy.unsqueeze(1)) <= config.range
    candidate = present & near & visible
    hidden = occluded(camera, points, corners, present) if M > 1 else torch.zeros_like(candidate)
    if seed is None or M == 0:
        drop, position, speed = _draws(T, M, generator)
    else:
        per_actor = [
            _draws(T, 1, torch.Generator().manual_seed(zlib.crc32(f"{seed}:{actor}".encode())))
            for actor in clip.get(keys.CLIP_ACTOR_ID)[0].tolist()
        ]
        drop, position, speed = (torch.cat(parts, 1) for parts in zip(*per_actor, strict=True))
    detected = candidate & ~hidden & (drop >= config.drop_probability)
    gap = distance(xy, ego_xy.unsqueeze(1))  # [T, M]
    sigma = (config.position_noise[0] + config.position_noise[1] * gap).unsqueeze(-1)
    observed_xy = xy + sigma * position
    velocity = clip.get(keys.CLIP_ACTOR_VELOCITY).float()
    observed_velocity = velocity + config.velocity_noise * speed
    off = ~detected.unsqueeze(-1)
    return {
        keys.CLIP_ACTOR_DETECTED: detected,
        keys.CLIP_ACTOR_OBSERVED_XY: observed_xy.masked_fill(off, 0.0),
        keys.CLIP_ACTOR_OBSERVED_VELOCITY: observed_velocity.masked_fill(off, 0.0),
    }


def _draws(T: int, M: int, generator: torch.Generator | None) -> tuple[torch.Tensor, ...]:
    # The uniform draw that drops a detection [T, M] and the position and velocity noise [T, M, 2].
    return (
        torch.rand(T, M, generator=generator),
        torch.randn(T, M, 2, generator=generator),
        torch.randn(T, M, 2, generator=generator),
    )


def check_perception(perception: str) -> None:
    """Raise ``ValueError`` unless ``perception`` is one of :data:`PERCEPTIONS`."""
    if perception not in PERCEPTIONS:
        raise ValueError(f"perception must be one of {PERCEPTIONS}, got {perception!r}")


def perceived(clip: TensorDictBase, perception: str = "camera") -> tuple[Tensor, Tensor, Tensor]:
    """What a consumer of the clip perceives: ``(mask, xy, velocity)`` per frame and actor slot.

    ``"camera"``: the clip's detections (:func:`camera_perception`, stored by the generator), or
    the ground truth for clips without them (older datasets, RiskBench, live envs); ``"oracle"``:
    the ground truth (every recorded actor, exact values).

    Shapes:
        clip: batch size [*T] with M actor slots. Returns [*T, M] bool, [*T, M, 2] [m], [*T, M, 2] [m/s].
    """
    check_perception(perception)
    if perception == "camera" and keys.CLIP_ACTOR_DETECTED in clip.keys(include_nested=True):
        return (
            clip.get(keys.CLIP_ACTOR_DETECTED),
            clip.get(keys.CLIP_ACTOR_OBSERVED_XY),
            clip.get(keys.CLIP_ACTOR_OBSERVED_VELOCITY),
        )
    return clip.get(keys.CLIP_ACTOR_PRESENT), clip.get(keys.CLIP_ACTOR_XY), clip.get(keys.CLIP_ACTOR_VELOCITY)
