import math

import pytest
import torch

from torchrl_riskworld.geometry import (
    box_corners,
    box_gap,
    boxes_overlap,
    distance,
    rotate,
    time_to_collision,
    to_ego_frame,
    vector_to_ego_frame,
    wrap_angle,
)


def test_ttc_closing_car():
    # 50 m ahead, closing at 10 m/s: 5 s.
    assert time_to_collision(torch.tensor([50.0, 0.0]), torch.tensor([-10.0, 0.0])).item() == pytest.approx(
        5.0
    )


def test_ttc_with_radius_and_opening():
    ttc = time_to_collision(
        torch.tensor([[50.0, 0.0], [50.0, 0.0], [3.0, 4.0]]),
        torch.tensor([[-10.0, 0.0], [10.0, 0.0], [-3.0, -4.0]]),
        radius=5.0,
    )
    assert ttc[0].item() == pytest.approx(4.5)  # 45 m gap at 10 m/s
    assert math.isinf(ttc[1].item())  # moving away
    assert ttc[2].item() == 0.0  # already within the radius (5 m)


def test_to_ego_frame():
    # Ego at (10, 5) heading north: a point 10 m further north is 10 m straight ahead.
    local = to_ego_frame(torch.tensor([10.0, 15.0]), torch.tensor([10.0, 5.0]), torch.tensor(math.pi / 2))
    torch.testing.assert_close(local, torch.tensor([10.0, 0.0]), atol=1e-5, rtol=0)
    # A point to the west is on the ego's left (+y).
    left = to_ego_frame(torch.tensor([7.0, 5.0]), torch.tensor([10.0, 5.0]), torch.tensor(math.pi / 2))
    torch.testing.assert_close(left, torch.tensor([0.0, 3.0]), atol=1e-5, rtol=0)
    v = vector_to_ego_frame(torch.tensor([0.0, 20.0]), torch.tensor(math.pi / 2))
    torch.testing.assert_close(v, torch.tensor([20.0, 0.0]), atol=1e-5, rtol=0)


def test_rotate_and_distance():
    torch.testing.assert_close(
        rotate(torch.tensor([1.0, 0.0]), torch.tensor(math.pi)), torch.tensor([-1.0, 0.0])
    )
    assert distance(torch.tensor([3.0, 4.0])).item() == 5.0
    assert distance(torch.tensor([4.0, 6.0]), torch.tensor([1.0, 2.0])).item() == 5.0


def test_wrap_angle():
    wrapped = wrap_angle(torch.tensor([3 * math.pi / 2, -3 * math.pi / 2, 0.5]))
    torch.testing.assert_close(wrapped, torch.tensor([-math.pi / 2, math.pi / 2, 0.5]))


def test_box_corners():
    corners = box_corners(torch.tensor([1.0, 2.0]), torch.tensor(0.0), torch.tensor(4.0), torch.tensor(2.0))
    expected = torch.tensor([[3.0, 3.0], [-1.0, 3.0], [-1.0, 1.0], [3.0, 1.0]])
    torch.testing.assert_close(corners, expected)


def _box(x, y, heading, length=4.0, width=2.0):
    return box_corners(torch.tensor([x, y]), torch.tensor(heading), torch.tensor(length), torch.tensor(width))


def test_boxes_overlap():
    a = _box(0.0, 0.0, 0.0)
    assert boxes_overlap(a, _box(3.0, 0.0, 0.0))  # 1 m overlap along x
    assert boxes_overlap(a, _box(4.0, 0.0, 0.0))  # touching
    assert not boxes_overlap(a, _box(4.5, 0.0, 0.0))
    assert not boxes_overlap(a, _box(0.0, 2.5, 0.0))
    # Two 2 m squares rotated 45° and offset along the diagonal: axis-aligned extents overlap, the boxes do
    # not.
    square = _box(0.0, 0.0, math.pi / 4, 2.0, 2.0)
    other = _box(1.6, 1.6, math.pi / 4, 2.0, 2.0)
    assert not boxes_overlap(square, other)
    assert boxes_overlap(square, _box(1.0, 1.0, math.pi / 4, 2.0, 2.0))


def test_boxes_overlap_batched():
    a = torch.stack([_box(0.0, 0.0, 0.0), _box(0.0, 0.0, 0.0)])
    b = torch.stack([_box(1.0, 0.0, 0.3), _box(10.0, 0.0, 0.3)])
    assert boxes_overlap(a, b).tolist() == [True, False]


def test_box_gap_closed_form():
    z = torch.zeros(())
    car = box_corners(torch.zeros(2), z, 4 + z, 2 + z)
    # A 2 m square turned 45° whose nearest corner sits 3 m past the car's front bumper (x = 2).
    square = box_corners(torch.tensor([5.0 + math.sqrt(2.0), 0.0]), z + math.pi / 4, 2 + z, 2 + z)
    assert box_gap(car, square).item() == pytest.approx(3.0, abs=1e-6)
    assert box_gap(square, car).item() == pytest.approx(3.0, abs=1e-6)
    overlapping = box_corners(torch.tensor([3.0, 1.0]), z, 4 + z, 2 + z)
    assert box_gap(car, overlapping).item() == 0.0
    # broadcasting: one ego box against three
    many = torch.stack((square, overlapping, car))
    assert box_gap(car, many).shape == (3,)


def test_constant_velocity_track_closed_form():
    # 20 m ahead, closing at 10 m/s, 1 m/s to the left: after k steps of 0.1 s, (20 - k, 0.1 k).
    from torchrl_riskworld.geometry import constant_velocity_track

    track = constant_velocity_track(torch.tensor([20.0, 0.0]), torch.tensor([-10.0, 1.0]), 5, 0.1)
    k = torch.arange(1, 6).float()
    torch.testing.assert_close(track, torch.stack((20.0 - k, 0.1 * k), -1))


def _ego_reference(speed: float, action: torch.Tensor, dt: float) -> torch.Tensor:
    # highway-env's order: move at the step's starting speed and heading, then turn and accelerate.
    x = y = heading = 0.0
    out = []
    for acceleration, yaw_rate in action.tolist():
        x, y = x + dt * speed * math.cos(heading), y + dt * speed * math.sin(heading)
        heading += yaw_rate * dt
        speed = max(speed + acceleration * dt, 0.0)
        out.append((x, y))
    return torch.tensor(out)


def test_ego_displacement_equals_step_by_step_integration():
    from torchrl_riskworld.geometry import ego_displacement

    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        action = torch.randn(40, 2, generator=g) * torch.tensor([6.0, 0.5])  # stops and restarts included
        speed = float(torch.rand(1, generator=g)) * 6.0
        torch.testing.assert_close(
            ego_displacement(torch.tensor(speed), action, 0.1),
            _ego_reference(speed, action, 0.1),
            atol=1e-4,
            rtol=1e-4,
        )


def test_ego_displacement_zero_actions_and_a_full_stop():
    from torchrl_riskworld.geometry import ego_displacement

    zero = ego_displacement(torch.tensor([20.0]), torch.zeros(1, 4, 2), 0.5)
    torch.testing.assert_close(zero[0, :, 0], torch.tensor([10.0, 20.0, 30.0, 40.0]))
    # 10 m/s braking at 10 m/s² with steps of 0.5 s: 5 m, then 2.5 m, then stopped (never reversing)
    stop = ego_displacement(torch.tensor(10.0), torch.tensor([[-10.0, 0.0]] * 4), 0.5)
    torch.testing.assert_close(stop[:, 0], torch.tensor([5.0, 7.5, 7.5, 7.5]))


def test_relative_kinematic_track_with_and_without_the_ego_plan():
    from torchrl_riskworld.geometry import constant_velocity_track, relative_kinematic_track

    g = torch.Generator().manual_seed(1)
    xy, velocity = torch.randn(3, 5, 2, generator=g) * 20, torch.randn(3, 5, 2, generator=g) * 5
    speed = torch.rand(3, generator=g) * 20
    cv = constant_velocity_track(xy, velocity, 8, 0.05)
    torch.testing.assert_close(relative_kinematic_track(xy, velocity, speed, 0.05, horizon=8), cv)
    # the ego keeping its speed and heading is constant relative velocity again
    keep = relative_kinematic_track(xy, velocity, speed, 0.05, horizon=8, ego_action=torch.zeros(3, 8, 2))
    torch.testing.assert_close(keep, cv, atol=1e-5, rtol=0)
    # a stopped ego: the actor moves at its own velocity, v + (speed, 0)
    stop_now = torch.zeros(3, 8, 2)
    stop_now[..., 0] = -speed.unsqueeze(-1) / 0.05  # one step of braking takes the whole speed
    stopped = relative_kinematic_track(xy, velocity, speed, 0.05, horizon=8, ego_action=stop_now)
    ego_first_step = torch.stack((speed * 0.05, torch.zeros(3)), -1)  # the first step still moves
    actor = constant_velocity_track(
        xy, velocity + torch.stack((speed, torch.zeros(3)), -1).unsqueeze(1), 8, 0.05
    )
    torch.testing.assert_close(stopped, actor - ego_first_step[:, None, None, :], atol=1e-4, rtol=0)
