import math

import torch

from torchrl_riskworld.data.labels import object_risk_target, temporal_risk_curve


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
