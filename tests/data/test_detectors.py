"""The present-frame detectors (the TTC rule's parts) on hand-built clips."""

import pytest
import torch

from tests.data.hand_clips import hand_clip, static
from torchrl_riskworld.data.detectors import ego_actor_ttc, interaction_frames, leader_slot


def test_ttc_of_a_stopped_car_ahead_and_one_alongside():
    # The ego at 10 m/s; a stopped car 30 m ahead: 26 m between bumpers -> 2.6 s. One in the next lane: never.
    clip = hand_clip([0.0], [static(30.0, 0.0, 1), static(30.0, 4.0, 1)])
    ttc = ego_actor_ttc(clip)
    assert ttc[0, 0].item() == pytest.approx(2.6, abs=1e-4)
    assert torch.isinf(ttc[0, 1])


def test_ttc_ignores_vehicles_behind_unless_asked():
    fast_follower = (
        torch.tensor([[-10.0, 0.0]]),
        torch.tensor([[20.0, 0.0]]),
        torch.ones(1, dtype=torch.bool),
    )
    clip = hand_clip([0.0], [fast_follower])
    assert torch.isinf(ego_actor_ttc(clip)[0, 0])
    # 6 m between bumpers closing at 10 m/s: 0.6 s.
    assert ego_actor_ttc(clip, ahead_only=False)[0, 0].item() == pytest.approx(0.6, abs=1e-4)


def test_absent_actor_has_no_ttc():
    actor = (torch.tensor([[30.0, 0.0]]), torch.zeros(1, 2), torch.zeros(1, dtype=torch.bool))
    assert torch.isinf(ego_actor_ttc(hand_clip([0.0], [actor]))[0, 0])


def test_leader_is_the_nearest_actor_in_the_corridor():
    T = 1
    clip = hand_clip(
        [0.0], [static(30.0, 0.0, T), static(15.0, 3.5, T), static(20.0, 1.0, T), static(-5.0, 0.0, T)]
    )
    assert leader_slot(clip).tolist() == [2]  # 20 m ahead, 1 m off-centre; 15 m one lane over is not
    assert leader_slot(hand_clip([0.0], [static(60.0, 0.0, T)])).tolist() == [-1]  # beyond 40 m


def test_interaction_frames_by_ttc_and_by_braking():
    T = 6
    braking = [0.0, -3.0, -3.0, 0.0, 0.0, 0.0]
    # A car 35 m ahead at the ego's speed: no TTC, but the ego brakes for it in frames 1-2.
    leader = (
        torch.tensor([[35.0, 0.0]] * T),
        torch.tensor([[10.0, 0.0]] * T),
        torch.ones(T, dtype=torch.bool),
    )
    clip = hand_clip([0.0] * T, [leader, static(20.0, 4.0, T)], acceleration=braking)
    active = interaction_frames(clip, ego_actor_ttc(clip))
    assert active[:, 0].tolist() == [False, True, True, False, False, False]
    assert not active[:, 1].any()
