import math

import pytest
import torch

from tests.data.hand_clips import hand_clip, static
from torchrl_riskworld.data.labels import (
    CausalThresholds,
    EgoTrack,
    active_runs,
    anticipation_window,
    divergence,
    first_contact,
    materially_different,
    object_risk_target,
    reaction_window,
    strongest_reaction,
    temporal_risk_curve,
)


def curve(t, a, b, horizon=6, decay=2.0):
    return temporal_risk_curve(
        torch.tensor(t), torch.tensor(a), torch.tensor(b), horizon=horizon, decay=decay
    )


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
    out = temporal_risk_curve(
        torch.tensor([[10, 11], [12, 13]]), torch.tensor(13), torch.tensor(15), horizon=4, decay=1.0
    )
    assert out.shape == (2, 2, 4)
    torch.testing.assert_close(out[0, 1], curve(11, 13, 15, horizon=4, decay=1.0))


def test_object_risk_target_windows():
    frames = torch.tensor([3, 5, 9, 5, 0, 5])
    types = torch.tensor(
        [0, 0, 2, 1, 1, 3]
    )  # interactive, interactive, obstacle, collision, collision, non-inter.
    start, end = torch.full((6,), 4), torch.full((6,), 8)
    actor = torch.tensor([[True, False]] * 6)
    y = object_risk_target(frames, actor, types, start, end)
    assert y[:, 1].sum() == 0  # never the other object
    assert y[:, 0].tolist() == [False, True, False, True, True, False]


# --- causal labels: a factual ego against its counterfactual, built by hand ----------------------

DT = 0.05


def track(speed, y=None):
    """An ego along +x with the given speeds [m/s] per frame (and lateral positions y [m])."""
    speed = torch.tensor(speed, dtype=torch.float32)
    x = torch.cumsum(speed * DT, 0) - speed[0] * DT
    y = torch.zeros_like(x) if y is None else torch.tensor(y, dtype=torch.float32)
    return EgoTrack(torch.stack((x, y), -1), speed)


def braking(T=100, start=20, end=40, deceleration=3.0, recover=False):
    """10 m/s, braking at ``deceleration`` over frames start+1..end, then holding speed (or regaining it)."""
    speed, v = [], 10.0
    for t in range(T):
        if start < t <= end:
            v -= deceleration * DT
        elif recover and t > end and v < 10.0:
            v = min(10.0, v + deceleration * DT)
        speed.append(v)
    return track(speed)


def test_first_contact_is_the_frame_before_overlap_is_registered():
    # The ego drives at 10 m/s (0.5 m per frame) into a stopped car 10 m ahead: bumpers 6 m apart.
    T = 20
    ego_x = [0.5 * t for t in range(T)]
    clip = hand_clip(ego_x, [static(10.0, 0.0, T), static(10.0, 6.0, T)])
    contact = first_contact(clip, dt=DT)
    # Overlap (touching counts) once ego_x >= 6, i.e. t = 12; predicted within the step one frame earlier.
    assert contact.tolist() == [11, -1]


def test_active_runs_merge_short_gaps():
    active = torch.tensor([0, 1, 1, 0, 0, 1, 0, 0, 0, 1], dtype=torch.bool)
    assert active_runs(active, max_gap=2) == [(1, 5), (9, 9)]
    assert active_runs(active, max_gap=3) == [(1, 9)]
    assert active_runs(torch.zeros(4, dtype=torch.bool), max_gap=2) == []


def test_divergence_of_a_braking_ego():
    # 3 m/s² for 20 frames (1 s): 3 m/s slower than the counterfactual, on the same path.
    deficit, deviation = divergence(braking(), track([10.0] * 100))
    assert deficit[40].item() == pytest.approx(3.0, abs=1e-4)
    assert deficit[:21].abs().max().item() < 1e-5
    assert deviation.abs().max().item() < 1e-4


def test_divergence_measures_the_path_not_the_timing():
    # The factual ego is 1.5 m to the left of the counterfactual path, whatever their speeds.
    factual = track([8.0] * 50, y=[1.5] * 50)
    deficit, deviation = divergence(factual, track([10.0] * 50))
    torch.testing.assert_close(deviation, torch.full((50,), 1.5))
    torch.testing.assert_close(deficit, torch.full((50,), 2.0))


def test_material_change_thresholds():
    cruising = track([10.0] * 100)
    assert materially_different(braking(deceleration=3.0), cruising)  # 3 m/s > 1.5 m/s
    assert not materially_different(braking(deceleration=1.0), cruising)  # 1 m/s
    assert not materially_different(braking(start=60, deceleration=3.0), cruising, until=59)  # not yet
    lane_change = track([10.0] * 40, y=[0.0] * 20 + [2.0] * 20)
    assert materially_different(lane_change, track([10.0] * 40))
    assert not materially_different(lane_change, track([10.0] * 40), CausalThresholds(material_path=3.0))


def test_reaction_window_is_the_braking():
    # Acceleration gap 3 m/s² > 0.5 on frames 21..40; the held-back speed afterwards is no new reaction.
    assert reaction_window(braking(), track([10.0] * 100)) == (21, 40)


def test_recovering_is_not_reacting():
    # Braking over 21..40, regaining speed over 41..60: the window ends where the ego recovers.
    assert reaction_window(braking(recover=True), track([10.0] * 100)) == (21, 40)


def test_reaction_starts_at_the_onset_and_ignores_blips():
    cruising = track([10.0] * 100)
    # A 0.3 m/s dip (5 frames at 1.2 m/s²) is below half the material speed: no reaction.
    assert reaction_window(braking(start=10, end=15, deceleration=1.2), cruising) is None
    # Frames before the scripted manoeuvre's onset do not count.
    assert reaction_window(braking(start=20, end=40), cruising, onset=30) == (30, 40)


def test_swerving_is_a_reaction():
    # The ego moves 1 m/s to the left over frames 11..30 (1 m), at the counterfactual's speed.
    y = [0.0] * 11 + [0.05 * k for k in range(1, 21)] + [1.0] * 19
    assert reaction_window(track([10.0] * 50, y=y), track([10.0] * 50)) == (11, 30)


def test_strongest_reaction():
    speed = (
        [10.0] * 20
        + [10.0 - 0.05 * k for k in range(1, 11)]
        + [9.5 - 0.3 * k for k in range(1, 6)]
        + [8.0] * 15
    )
    window = reaction_window(track(speed), track([10.0] * 50))
    assert window == (20, 34)
    assert strongest_reaction(track(speed), track([10.0] * 50), window) == 30


def test_anticipation_window_opens_before_the_reaction_but_not_before_the_onset():
    assert anticipation_window((100, 130), lead=40) == (60, 130)
    assert anticipation_window((100, 130), lead=40, onset=80) == (80, 130)  # nothing to foresee before it
    assert anticipation_window((100, 130), lead=40, first_seen=90) == (90, 130)  # not before it is recorded
    assert anticipation_window((100, 130), lead=40, onset=120) == (100, 130)  # never after the reaction
    assert anticipation_window((100, 130), lead=0, onset=10) == (100, 130)  # RiskBench's window
    with pytest.raises(ValueError, match="lead"):
        anticipation_window((100, 130), lead=-1)
