import math

import pytest
import torch

from tests.data.hand_clips import hand_clip, static
from torchrl_riskworld.data.labels import (
    DetectorThresholds,
    ego_actor_ttc,
    first_contact,
    interaction_frames,
    interaction_interval,
    leader_slot,
    object_risk_target,
    obstacle_interval,
    temporal_risk_curve,
)


def curve(t, a, b, horizon=6, decay=2.0):
    return temporal_risk_curve(torch.tensor(t), torch.tensor(a), torch.tensor(b), horizon=horizon, decay=decay)


def test_point_event_rises_then_drops():
    # t = 10, event at a = b = 13: frames 11, 12, 13 are exp(-2/2), exp(-1/2), 1; after b it is 0.
    expected = torch.tensor([math.exp(-1.0), math.exp(-0.5), 1.0, 0.0, 0.0, 0.0])
    torch.testing.assert_close(curve(10, 13, 13), expected)


def test_interval_plateau():
    torch.testing.assert_close(curve(10, 9, 14), torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0, 0.0]))


def test_only_within_h_before_the_event():
    # a - H ≤ t + k: with H = 6 and a = 20, frames before 14 are 0.
    values = curve(10, 20, 20)
    assert (values[:3] == 0).all()  # frames 11, 12, 13
    torch.testing.assert_close(values[3:], torch.tensor([math.exp(-3.0), math.exp(-2.5), math.exp(-2.0)]))


def test_past_event_is_zero():
    assert (curve(30, 10, 20) == 0).all()


def test_broadcast():
    out = temporal_risk_curve(torch.tensor([[10, 11], [12, 13]]), torch.tensor(13), torch.tensor(15),
                              horizon=4, decay=1.0)
    assert out.shape == (2, 2, 4)
    torch.testing.assert_close(out[0, 1], curve(11, 13, 15, horizon=4, decay=1.0))


def test_object_risk_target_windows():
    frames = torch.tensor([3, 5, 9, 5, 0, 5])
    types = torch.tensor([0, 0, 2, 1, 1, 3])  # interactive, interactive, obstacle, collision, collision, non-inter.
    start, end = torch.full((6,), 4), torch.full((6,), 8)
    actor = torch.tensor([[True, False]] * 6)
    y = object_risk_target(frames, actor, types, start, end)
    assert y[:, 1].sum() == 0  # never the other object
    assert y[:, 0].tolist() == [False, True, False, True, True, False]


# --- event detectors on hand-built clips -------------------------------------------------------

DT = 0.05


def test_ttc_of_a_stopped_car_ahead_and_one_alongside():
    # The ego at 10 m/s; a stopped car 30 m ahead: 26 m between bumpers -> 2.6 s. One in the next lane: never.
    clip = hand_clip([0.0], [static(30.0, 0.0, 1), static(30.0, 4.0, 1)])
    ttc = ego_actor_ttc(clip)
    assert ttc[0, 0].item() == pytest.approx(2.6, abs=1e-4)
    assert torch.isinf(ttc[0, 1])


def test_ttc_ignores_vehicles_behind_unless_asked():
    fast_follower = (torch.tensor([[-10.0, 0.0]]), torch.tensor([[20.0, 0.0]]), torch.ones(1, dtype=torch.bool))
    clip = hand_clip([0.0], [fast_follower])
    assert torch.isinf(ego_actor_ttc(clip)[0, 0])
    # 6 m between bumpers closing at 10 m/s: 0.6 s.
    assert ego_actor_ttc(clip, ahead_only=False)[0, 0].item() == pytest.approx(0.6, abs=1e-4)


def test_absent_actor_has_no_ttc():
    actor = (torch.tensor([[30.0, 0.0]]), torch.zeros(1, 2), torch.zeros(1, dtype=torch.bool))
    assert torch.isinf(ego_actor_ttc(hand_clip([0.0], [actor]))[0, 0])


def test_first_contact_is_the_frame_before_overlap_is_registered():
    # The ego drives at 10 m/s (0.5 m per frame) into a stopped car 10 m ahead: bumpers 6 m apart.
    T = 20
    ego_x = [0.5 * t for t in range(T)]
    clip = hand_clip(ego_x, [static(10.0, 0.0, T), static(10.0, 6.0, T)])
    contact = first_contact(clip, dt=DT)
    # Overlap (touching counts) once ego_x >= 6, i.e. t = 12; predicted within the step one frame earlier.
    assert contact.tolist() == [11, -1]


def test_leader_is_the_nearest_actor_in_the_corridor():
    T = 1
    clip = hand_clip([0.0], [static(30.0, 0.0, T), static(15.0, 3.5, T), static(20.0, 1.0, T), static(-5.0, 0.0, T)])
    assert leader_slot(clip).tolist() == [2]  # 20 m ahead, 1 m off-centre; 15 m one lane over is not
    assert leader_slot(hand_clip([0.0], [static(60.0, 0.0, T)])).tolist() == [-1]  # beyond 40 m


def test_interaction_frames_by_ttc_and_by_braking():
    T = 6
    braking = [0.0, -3.0, -3.0, 0.0, 0.0, 0.0]
    # A car 35 m ahead at the ego's speed: no TTC, but the ego brakes for it in frames 1-2.
    leader = (torch.tensor([[35.0, 0.0]] * T), torch.tensor([[10.0, 0.0]] * T), torch.ones(T, dtype=torch.bool))
    clip = hand_clip([0.0] * T, [leader, static(20.0, 4.0, T)], acceleration=braking)
    active = interaction_frames(clip, ego_actor_ttc(clip))
    assert active[:, 0].tolist() == [False, True, True, False, False, False]
    assert not active[:, 1].any()
    assert interaction_interval(active[:, 0]) == (1, 2)


def test_obstacle_interval_until_passing():
    # The ego approaches a cone at x = 40 at 10 m/s, swerves to y = 4 and passes it.
    T = 120
    ego_x = [0.5 * t for t in range(T)]
    ego_y = [0.0 if x < 25 else 4.0 for x in ego_x]
    clip = hand_clip(ego_x, [static(40.0, 0.0, T)], ego_y=ego_y)
    ttc = ego_actor_ttc(clip)
    a, b = obstacle_interval(clip, 0, ttc[:, 0], DetectorThresholds(obstacle_ttc=4.0))
    # TTC < 4 s from 36 m between bumpers... i.e. the first frame with gap 36 - 0.5 t < 40 -> t = 0.
    assert a == 0
    # Passed when the cone is behind the ego's rear: ego_x > 44, first at t = 89 -> b = 88.
    assert b == 88


def test_obstacle_interval_when_the_ego_stops():
    T = 40
    ego_x = [min(0.5 * t, 10.0) for t in range(T)]
    clip = hand_clip(ego_x, [static(20.0, 0.0, T)])
    a, b = obstacle_interval(clip, 0, ego_actor_ttc(clip)[:, 0])
    assert (a, b) == (0, T - 1)
