"""The TTC rule and the future-aware reference: closed-form flags, exact shortcuts, parameters chosen on
val."""

import math

import pytest
import torch

from tests.data.hand_clips import hand_clip, static
from tests.evaluation.rule_clips import closing, rule_dataset, spying
from torchrl_riskworld import keys
from torchrl_riskworld.data.detectors import ego_velocity
from torchrl_riskworld.evaluation.clip_scoring import split_loader
from torchrl_riskworld.evaluation.rules import FutureReference, TTCRule, box_gaps_within, perceived_ttc
from torchrl_riskworld.geometry import box_corners, box_gap, constant_velocity_ttc
from torchrl_riskworld.testing import make_dummy_clip


def test_ttc_rule_flags_an_actor_closing_fast_not_one_closing_slowly():
    # A standing ego, 4 m boxes: 20 m ahead closing at 10 m/s, the 16 m gap closes in 1.6 s; at 2 m/s in 8 s.
    fast = hand_clip([0.0], [closing(20.0, -10.0, 1)], ego_speed=0.0)
    slow = hand_clip([0.0], [closing(20.0, -2.0, 1)], ego_speed=0.0)
    assert perceived_ttc(fast).item() == pytest.approx(1.6, abs=1e-5)
    assert perceived_ttc(slow).item() == math.inf  # beyond the 5 s horizon
    rule = TTCRule(tau=2.5)
    assert rule.flags(fast).tolist() == [[True]] and rule.flags(slow).tolist() == [[False]]
    assert not TTCRule(tau=1.5).flags(fast).any()


def test_ttc_rule_flags_the_braking_egos_leader_only():
    T = 3
    leader = closing(30.0, 10.0, T)  # as fast as the ego: no TTC
    beside = closing(10.0, 10.0, T, y=4.0)  # the next lane
    braking = hand_clip([0.5 * t for t in range(T)], [leader, beside], acceleration=[-2.0] * T)
    coasting = hand_clip([0.5 * t for t in range(T)], [leader, beside], acceleration=[-1.0] * T)
    assert TTCRule().flags(braking).tolist() == [[True, False]] * T
    assert not TTCRule().flags(coasting).any()


def test_ttc_rule_latches_the_nearest_in_lane_obstacle_until_the_ego_has_passed_it():
    T = 140
    ego_x = [0.5 * t for t in range(T)]  # 10 m/s
    ego_y = [0.0] * 40 + [4.0] * (T - 40)  # into the next lane at frame 40
    clip = hand_clip(ego_x, [static(55.0, 0.0, T), static(55.0, 8.0, T)], ego_y=ego_y)
    clip.set(keys.CLIP_ACTOR_CATEGORY, torch.full((T, 2), keys.OBJECT_CATEGORIES.index("obstacle")))
    flags = TTCRule(tau=1.0).flags(clip)  # τ small: only the latch flags
    # TTC (51 - x) / 10 falls below 4 s once the ego is 12 m along (frame 24); passed beyond x = 59 (frame
    # 118).
    assert not flags[:20].any() and flags[30:110, 0].all() and not flags[125:].any()
    assert not flags[:, 1].any()  # parked off the lane


def test_perceived_ttc_shortcut_is_exact():
    clip, _ = make_dummy_clip(num_frames=30, num_actors=8, generator=torch.Generator().manual_seed(3))
    T, M = clip.get(keys.CLIP_ACTOR_PRESENT).shape

    def ego(key):
        return clip.get(key).unsqueeze(1).expand(T, M, *clip.get(key).shape[1:])

    every = constant_velocity_ttc(
        ego(keys.CLIP_EGO_XY),
        ego(keys.CLIP_EGO_HEADING),
        ego_velocity(clip).unsqueeze(1).expand(T, M, 2),
        ego(keys.CLIP_EGO_LENGTH),
        ego(keys.CLIP_EGO_WIDTH),
        clip.get(keys.CLIP_ACTOR_XY),
        clip.get(keys.CLIP_ACTOR_HEADING),
        clip.get(keys.CLIP_ACTOR_VELOCITY),
        clip.get(keys.CLIP_ACTOR_LENGTH),
        clip.get(keys.CLIP_ACTOR_WIDTH),
    )  # every pair stepped through, no pre-filter
    # The dummy ego drives along +x: ahead means a larger x.
    ahead = clip.get(keys.CLIP_ACTOR_XY)[..., 0] >= clip.get(keys.CLIP_EGO_XY)[:, :1]
    expected = every.masked_fill(~(clip.get(keys.CLIP_ACTOR_PRESENT) & ahead), math.inf)
    assert torch.isfinite(expected).any()
    torch.testing.assert_close(perceived_ttc(clip, "oracle"), expected)


def test_box_gaps_within_is_exact_up_to_its_bound():
    g = torch.Generator().manual_seed(0)
    a = box_corners(
        torch.randn(500, 2, generator=g) * 8,
        torch.rand(500, generator=g) * 6,
        4 + torch.zeros(500),
        2 + torch.zeros(500),
    )
    b = box_corners(
        torch.randn(500, 2, generator=g) * 8,
        torch.rand(500, generator=g) * 6,
        1 + torch.zeros(500),
        1 + torch.zeros(500),
    )
    exact, fast = box_gap(a, b), box_gaps_within(a, b, 3.0)
    near = exact <= 3.0
    torch.testing.assert_close(fast[near], exact[near])
    assert (fast[~near] > 3.0).all() and (fast[~near] <= exact[~near] + 1e-5).all()


def test_future_reference_flags_an_actor_whose_logged_future_comes_close():
    T = 60
    # Standing 15 m ahead until frame 20, then towards the standing ego at 10 m/s: gap 11 - 0.5 (f - 20) <= 1
    # m
    # from frame 40 on. A car in the next lane stays 2 m away.
    x = [15.0] * 20 + [15.0 - 0.5 * (f - 20) for f in range(20, T)]
    approaching = (torch.tensor([[v, 0.0] for v in x]), torch.zeros(T, 2), torch.ones(T, dtype=torch.bool))
    clip = hand_clip([0.0] * T, [approaching, static(10.0, 4.0, T)], ego_speed=0.0)
    reference = FutureReference(horizon=1.0, gap=1.0)
    flags = reference.flags(clip)
    assert flags[:, 0].tolist() == [t >= 20 for t in range(T)]  # 1 s = 20 frames ahead
    assert not flags[:, 1].any()
    assert "reads the logged future" in reference.name
    assert torch.equal(FutureReference(horizon=1.0, gap=1.0, ego="constant_velocity").flags(clip), flags)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return rule_dataset(tmp_path_factory.mktemp("rules"))


def test_tau_is_chosen_on_val_never_on_test(dataset):
    load, read = spying(dataset)
    rule = TTCRule.fit(load, dataset)
    assert read == ["val"]
    assert rule.tau == 3.25 and rule.parameters["chosen_on"] == "val"
    assert rule.parameters["val_all_f1"] == pytest.approx(1.0, abs=1e-4)
    assert (
        TTCRule.fit(split_loader(dataset), dataset, val_split="test").tau == 1.75
    )  # test would choose another


def test_fit_refuses_clips_of_another_split(dataset):
    clips = split_loader(dataset)
    with pytest.raises(ValueError, match="chosen on 'val' only"):
        TTCRule.fit(lambda split: clips("test"), dataset)
    with pytest.raises(ValueError, match="no clip in the 'val' split"):
        FutureReference.fit(lambda split: [], dataset)


def test_future_reference_is_fitted_on_val(dataset):
    load, read = spying(dataset)
    reference = FutureReference.fit(load, dataset, horizons=(0.5, 1.0), gaps=(1.0, 2.0))
    assert set(read) == {"val"}
    chosen = reference.parameters
    assert chosen["chosen_on"] == "val" and chosen["ego"] in ("logged", "constant_velocity")
    assert (reference.horizon, reference.gap) == (chosen["horizon_s"], chosen["gap_m"])
