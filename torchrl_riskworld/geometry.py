"""Planar geometry in pure torch: ego-frame transforms, distances, oriented-box overlap and gap, TTC.

Conventions: world frame x, y [m]; headings [rad] counter-clockwise from +x; the ego frame at t
has x forward and y to the left of the ego. Every function broadcasts over leading dimensions.

Examples:
    >>> import torch
    >>> from torchrl_riskworld.geometry import time_to_collision
    >>> # a car 50 m ahead, closing at 10 m/s: 5 s
    >>> time_to_collision(torch.tensor([50.0, 0.0]), torch.tensor([-10.0, 0.0]))
    tensor(5.)
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def wrap_angle(angle: Tensor) -> Tensor:
    """Angle wrapped to [-π, π)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def rotate(xy: Tensor, angle: Tensor) -> Tensor:
    """Rotate vectors counter-clockwise by ``angle``.

    Shapes:
        xy: [*, 2]; angle: [*] (broadcast against ``xy[..., 0]``). Returns [*, 2].
    """
    cos, sin = torch.cos(angle), torch.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack((cos * x - sin * y, sin * x + cos * y), dim=-1)


def to_ego_frame(xy: Tensor, ego_xy: Tensor, ego_heading: Tensor) -> Tensor:
    """World positions expressed in the ego frame (x forward, y left).

    Shapes:
        xy: [*, 2] [m]; ego_xy: [*, 2] [m]; ego_heading: [*] [rad]. Returns [*, 2] [m].
    """
    return rotate(xy - ego_xy, -ego_heading)


def vector_to_ego_frame(vec: Tensor, ego_heading: Tensor) -> Tensor:
    """A free vector (velocity, acceleration) expressed in the ego frame.

    Shapes:
        vec: [*, 2]; ego_heading: [*] [rad]. Returns [*, 2].
    """
    return rotate(vec, -ego_heading)


def distance(xy: Tensor, other: Tensor | None = None) -> Tensor:
    """Euclidean distance between centres (to the origin when ``other`` is None).

    Shapes:
        xy: [*, 2]; other: [*, 2] or None. Returns [*] [m].
    """
    delta = xy if other is None else xy - other
    return torch.linalg.vector_norm(delta, dim=-1)


def box_corners(center: Tensor, heading: Tensor, length: Tensor, width: Tensor) -> Tensor:
    """Corners of oriented rectangles, counter-clockwise from the front-left.

    Shapes:
        center: [*, 2] [m]; heading, length, width: [*]. Returns [*, 4, 2] [m].
    """
    half = torch.stack((length / 2, width / 2), dim=-1)  # [*, 2]
    signs = center.new_tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # [4, 2]
    local = half.unsqueeze(-2) * signs  # [*, 4, 2]
    return rotate(local, heading.unsqueeze(-1)) + center.unsqueeze(-2)


def _projection_gap(corners_a: Tensor, corners_b: Tensor, axes: Tensor) -> Tensor:
    # Separation of the two polygons' projections on each axis; > 0 means a separating axis.
    proj_a = torch.einsum("...cd,...ad->...ac", corners_a, axes)  # [*, A, 4]
    proj_b = torch.einsum("...cd,...ad->...ac", corners_b, axes)  # [*, A, 4]
    gap_ab = proj_b.amin(-1) - proj_a.amax(-1)
    gap_ba = proj_a.amin(-1) - proj_b.amax(-1)
    return torch.maximum(gap_ab, gap_ba)  # [*, A]


def boxes_overlap(corners_a: Tensor, corners_b: Tensor) -> Tensor:
    """Whether two oriented rectangles overlap (separating-axis test; touching counts).

    Shapes:
        corners_a, corners_b: [*, 4, 2] from :func:`box_corners`. Returns [*] bool.
    """
    edges = torch.cat(
        (corners_a[..., 1:3, :] - corners_a[..., 0:2, :], corners_b[..., 1:3, :] - corners_b[..., 0:2, :]),
        dim=-2,
    )  # [*, 4, 2]: two edge directions per rectangle
    axes = torch.stack((-edges[..., 1], edges[..., 0]), dim=-1)  # [*, 4, 2] edge normals
    axes = axes / torch.linalg.vector_norm(axes, dim=-1, keepdim=True).clamp_min(1e-9)
    return (_projection_gap(corners_a, corners_b, axes) <= 0).all(dim=-1)


def time_to_collision(rel_xy: Tensor, rel_velocity: Tensor, radius: float | Tensor = 0.0) -> Tensor:
    """Time until the centre distance shrinks to ``radius`` along the line of sight.

    TTC = (d - radius) / closing speed, with closing speed = -d/dt |p| = -(p · v) / |p|.
    Returns +inf when the object is not closing in, and 0 when already within ``radius``.

    Shapes:
        rel_xy: [*, 2] [m]; rel_velocity: [*, 2] [m/s]. Returns [*] [s].
    """
    dist = distance(rel_xy)
    closing = -(rel_xy * rel_velocity).sum(-1) / dist.clamp_min(1e-9)
    gap = (dist - radius).clamp_min(0.0)
    ttc = torch.where(closing > 0, gap / closing.clamp_min(1e-9), torch.full_like(dist, math.inf))
    return torch.where(gap <= 0, torch.zeros_like(ttc), ttc)


def constant_velocity_ttc(
    xy_a: Tensor,
    heading_a: Tensor,
    velocity_a: Tensor,
    length_a: Tensor,
    width_a: Tensor,
    xy_b: Tensor,
    heading_b: Tensor,
    velocity_b: Tensor,
    length_b: Tensor,
    width_b: Tensor,
    *,
    horizon: float = 5.0,
    step: float = 0.1,
) -> Tensor:
    """Earliest time at which two oriented boxes moving at constant velocity overlap.

    Both boxes keep their heading and velocity; times 0, step, 2·step, ... up to ``horizon`` are
    tested with :func:`boxes_overlap`. Returns 0 when they overlap now and +inf when they do
    not within the horizon. This is the path-aware TTC used by the label rules and the Kalman
    baseline (centre-distance TTC would flag vehicles passing in adjacent lanes).

    Shapes:
        xy_*, velocity_*: [*, 2] [m], [m/s]; heading_*, length_*, width_*: [*]. Returns [*] [s].

    Examples:
        >>> import torch
        >>> z, one = torch.zeros(()), torch.ones(())
        >>> # a 4 m car 20 m ahead of another, closing at 5 m/s: the gap of 16 m closes in 3.2 s
        >>> constant_velocity_ttc(torch.tensor([0.0, 0.0]), z, torch.tensor([5.0, 0.0]), 4 * one, 2 * one,
        ...                       torch.tensor([20.0, 0.0]), z, torch.zeros(2), 4 * one, 2 * one)
        tensor(3.2000)
    """
    times = torch.arange(0.0, horizon + step / 2, step, dtype=xy_a.dtype, device=xy_a.device)  # [S]
    shift = (-1,) + (1,) * (xy_a.ndim - 1)

    def corners_at(xy, heading, velocity, length, width):
        moved = xy.unsqueeze(0) + velocity.unsqueeze(0) * times.reshape(*shift, 1)  # [S, *, 2]
        return box_corners(
            moved,
            heading.expand(moved.shape[:-1]),
            length.expand(moved.shape[:-1]),
            width.expand(moved.shape[:-1]),
        )

    overlap = boxes_overlap(
        corners_at(xy_a, heading_a, velocity_a, length_a, width_a),
        corners_at(xy_b, heading_b, velocity_b, length_b, width_b),
    )  # [S, *]
    first = overlap.to(torch.uint8).argmax(dim=0)
    return torch.where(overlap.any(dim=0), times[first], torch.full(first.shape, math.inf, dtype=xy_a.dtype))


def _point_segment_distance(points: Tensor, start: Tensor, end: Tensor) -> Tensor:
    # [*, P, 2] points to [*, S, 2] segments -> [*, P, S] [m]
    edge = (end - start).unsqueeze(-3)  # [*, 1, S, 2]
    offset = points.unsqueeze(-2) - start.unsqueeze(-3)  # [*, P, S, 2]
    along = ((offset * edge).sum(-1) / (edge * edge).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)  # [*, P, S]
    return distance(offset, along.unsqueeze(-1) * edge)


def box_gap(corners_a: Tensor, corners_b: Tensor) -> Tensor:
    """The distance between two oriented rectangles (0 when they overlap or touch).

    For disjoint convex polygons the closest pair always involves a corner of one of them, so
    the gap is the smallest corner-to-edge distance, both ways.

    Shapes:
        corners_a, corners_b: [*, 4, 2] [m], broadcastable (e.g. from
        :func:`~torchrl_riskworld.geometry.box_corners`, in order around the box). Returns [*] [m].

    Examples:
        >>> import torch
        >>> z = torch.zeros(())
        >>> car = box_corners(torch.zeros(2), z, 4 + z, 2 + z)
        >>> ahead = box_corners(torch.tensor([10.0, 0.0]), z, 4 + z, 2 + z)  # bumpers 6 m apart
        >>> diagonal = box_corners(torch.tensor([7.0, 6.0]), z, 4 + z, 2 + z)  # corners (2, 1), (5, 5)
        >>> box_gap(car, ahead).item(), box_gap(car, diagonal).item(), box_gap(car, car).item()
        (6.0, 5.0, 0.0)
    """
    if corners_a.shape[-2:] != (4, 2) or corners_b.shape[-2:] != (4, 2):
        raise ValueError(
            f"corners must be [*, 4, 2], got {list(corners_a.shape)} and {list(corners_b.shape)}"
        )
    corners_a, corners_b = torch.broadcast_tensors(corners_a, corners_b)
    next_a, next_b = corners_a.roll(-1, dims=-2), corners_b.roll(-1, dims=-2)
    gap = torch.minimum(
        _point_segment_distance(corners_a, corners_b, next_b).flatten(-2).amin(-1),
        _point_segment_distance(corners_b, corners_a, next_a).flatten(-2).amin(-1),
    )
    return torch.where(boxes_overlap(corners_a, corners_b), torch.zeros_like(gap), gap)


def segment_hits_box(start: Tensor, end: Tensor, corners: Tensor) -> Tensor:
    """Whether line segments cross (or touch) oriented rectangles: a sight-line test.

    The segment is clipped against the rectangle's two slabs in the rectangle's own frame
    (Liang–Barsky); a segment with an end inside the rectangle counts as crossing it.

    Shapes:
        start, end: [*, 2] [m]; corners: [*, 4, 2] [m] from :func:`box_corners`. Returns [*] bool.

    Examples:
        >>> import torch
        >>> z = torch.zeros(())
        >>> car = box_corners(torch.tensor([10.0, 0.0]), z, 4 + z, 2 + z)  # x in [8, 12], y in [-1, 1]
        >>> o = torch.zeros(2)
        >>> segment_hits_box(o, torch.tensor([20.0, 0.0]), car).item(), segment_hits_box(o,
        ...     torch.tensor([20.0, 5.0]), car).item()
        (True, False)
        >>> segment_hits_box(o, torch.tensor([7.0, 0.0]), car).item()  # stops short of it
        False
    """
    center = corners.mean(-2)  # [*, 2]
    along = corners[..., 0, :] - corners[..., 1, :]  # front-left minus rear-left: the length axis
    across = corners[..., 0, :] - corners[..., 3, :]  # front-left minus front-right: the width axis
    half_length = torch.linalg.vector_norm(along, dim=-1) / 2
    half_width = torch.linalg.vector_norm(across, dim=-1) / 2
    axes = torch.stack(
        (
            along / (2 * half_length.clamp_min(1e-9)).unsqueeze(-1),
            across / (2 * half_width.clamp_min(1e-9)).unsqueeze(-1),
        ),
        dim=-2,
    )  # [*, 2, 2]
    p0 = torch.einsum("...ad,...d->...a", axes, start - center)  # [*, 2] in the box frame
    delta = torch.einsum("...ad,...d->...a", axes, end - start)  # [*, 2]
    half = torch.stack((half_length, half_width), dim=-1)  # [*, 2]
    flat = delta.abs() < 1e-9
    safe = torch.where(flat, torch.ones_like(delta), delta)
    t_a, t_b = (-half - p0) / safe, (half - p0) / safe
    enter = (
        torch.where(flat, torch.full_like(delta, -math.inf), torch.minimum(t_a, t_b)).amax(-1).clamp_min(0.0)
    )
    leave = (
        torch.where(flat, torch.full_like(delta, math.inf), torch.maximum(t_a, t_b)).amin(-1).clamp_max(1.0)
    )
    inside_flat = (~flat | (p0.abs() <= half)).all(-1)  # a segment parallel to a slab must lie within it
    return inside_flat & (enter <= leave)


def distance_to_path(points: Tensor, path: Tensor) -> Tensor:
    """Each point's distance to a polyline (the closest of its segments) [m].

    Shapes:
        points: [P, 2] [m]; path: [S, 2] [m] with S >= 1 (one point: the distance to it). Returns [P] [m].

    Examples:
        >>> import torch
        >>> path = torch.tensor([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
        >>> distance_to_path(torch.tensor([[5.0, 3.0], [12.0, 5.0], [-4.0, 3.0]]), path)
        tensor([3., 2., 5.])
    """
    if path.shape[0] == 1:
        return distance(points, path)
    return _point_segment_distance(points, path[:-1], path[1:]).amin(-1)


def constant_velocity_track(xy: Tensor, velocity: Tensor, horizon: int, dt: float) -> Tensor:
    """Positions at t + k·Δt, k = 1..H, of points keeping their velocity: xy + k·Δt·v.

    Args:
        xy: positions at t [m].
        velocity: velocities at t [m/s], in the same frame.
        horizon: H, number of future steps.
        dt: Δt, duration of one step [s].

    Shapes:
        xy, velocity: [*, 2] (broadcast). Returns [*, H, 2] [m].

    Examples:
        >>> import torch
        >>> # 20 m ahead, closing at 10 m/s: 19.5 m after one step of 0.05 s, 15 m after 0.5 s
        >>> track = constant_velocity_track(torch.tensor([20.0, 0.0]), torch.tensor([-10.0, 0.0]), 10, 0.05)
        >>> track[0].tolist(), track[-1].tolist()
        ([19.5, 0.0], [15.0, 0.0])
    """
    xy, velocity = torch.broadcast_tensors(xy, velocity)
    steps = torch.arange(1, horizon + 1, dtype=xy.dtype, device=xy.device) * dt  # [H] [s]
    return xy.unsqueeze(-2) + steps.unsqueeze(-1) * velocity.unsqueeze(-2)  # [*, H, 2]


def ego_displacement(speed: Tensor, action: Tensor, dt: float) -> Tensor:
    """Where the ego is at t + k·Δt, k = 1..H, in its own frame at t, driving the given actions.

    ``action[..., k-1, :]`` = (acceleration [m/s²], yaw rate [rad/s]) during the step into t + k,
    as ``("ego", "future_action")`` holds them. Integrated as highway-env moves a vehicle: each step
    first advances the position at the speed and heading the step starts with, then updates heading
    and speed; the speed never goes below 0 (no reversing). Zero actions give ``k·Δt·(speed, 0)``:
    the ego's constant-velocity track.

    Args:
        speed: ego speed at t [m/s].
        action: the ego's actions over the H steps.
        dt: Δt [s].

    Shapes:
        speed: [*]; action: [*, H, 2]. Returns [*, H, 2] [m].

    Examples:
        >>> import torch
        >>> # 10 m/s, braking at 5 m/s² for 4 steps of 0.5 s: 5 m, then 3.75, 2.5, 1.25 more
        >>> ego_displacement(torch.tensor(10.0), torch.tensor([[-5.0, 0.0]] * 4), 0.5)[:, 0].tolist()
        [5.0, 8.75, 11.25, 12.5]
    """
    assert action.shape[-1] == 2 and speed.shape == action.shape[:-2], (speed.shape, action.shape)
    # speed and heading at the start of every step: cumulative sums of the previous steps' actions
    start = torch.cat((torch.zeros_like(action[..., :1, :]), action[..., :-1, :]), dim=-2)  # [*, H, 2]
    rates = start.cumsum(dim=-2) * dt  # [*, H, 2]: speed change [m/s], heading change [rad]
    free = speed.unsqueeze(-1) + rates[..., 0]  # [*, H]: the speeds without the floor at 0
    # Flooring the speed at 0 after every step is the running minimum's reflection of the free speeds
    # (s_k = S_k - min(0, min_{j<=k} S_j)): exact, without a loop over the steps.
    step_speed = free - free.cummin(dim=-1).values.clamp_max(0.0)  # [*, H]
    heading = rates[..., 1]  # [*, H]
    step = torch.stack((torch.cos(heading), torch.sin(heading)), dim=-1) * (step_speed * dt).unsqueeze(-1)
    return step.cumsum(dim=-2)  # [*, H, 2]


def relative_kinematic_track(
    xy: Tensor,
    velocity: Tensor,
    ego_speed: Tensor,
    dt: float,
    *,
    horizon: int,
    ego_action: Tensor | None = None,
) -> Tensor:
    """The kinematic prior of an ego-relative track: the actor keeps its velocity, the ego its plan.

    ``xy`` and ``velocity`` are the actor minus the ego at t in the ego frame at t (the schema's
    ``("objects", "state")`` fields). Without ``ego_action`` both keep their velocity:
    xy + k·Δt·v (constant relative velocity). With the ego's actions, the actor keeps its own
    velocity v + (speed, 0) and the ego drives :func:`ego_displacement`; zero actions give the same
    track as no actions.

    Shapes:
        xy, velocity: [*B, N, 2]; ego_speed: [*B]; ego_action: [*B, H, 2]. Returns [*B, N, H, 2] [m].

    Examples:
        >>> import torch
        >>> # a stopped car 30 m ahead, the ego at 20 m/s
        >>> xy, v, speed = torch.tensor([[[30.0, 0.0]]]), torch.tensor([[[-20.0, 0.0]]]), torch.tensor([20.0])
        >>> relative_kinematic_track(xy, v, speed, 0.5, horizon=3)[0, 0, :, 0].tolist()
        [20.0, 10.0, 0.0]
        >>> brake = torch.tensor([[[-10.0, 0.0]] * 3])  # the ego brakes at 10 m/s²
        >>> relative_kinematic_track(xy, v, speed, 0.5, horizon=3, ego_action=brake)[0, 0, :, 0].tolist()
        [20.0, 12.5, 7.5]
    """
    if ego_action is None:
        return constant_velocity_track(xy, velocity, horizon, dt)  # [*B, N, H, 2]
    assert ego_action.shape[-2] == horizon, (ego_action.shape, horizon)
    ego_velocity = torch.stack((ego_speed, torch.zeros_like(ego_speed)), dim=-1)  # [*B, 2]
    actor = constant_velocity_track(xy, velocity + ego_velocity.unsqueeze(-2), horizon, dt)  # [*B, N, H, 2]
    return actor - ego_displacement(ego_speed, ego_action, dt).unsqueeze(-3)  # [*B, N, H, 2]
