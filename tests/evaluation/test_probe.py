"""The present-frame probe: its features at t alone, a reproducible fit on train, η on val."""

import sys

import numpy as np
import pytest
import torch

from tests.data.hand_clips import hand_clip
from tests.evaluation.rule_clips import closing, spying
from torchrl_riskworld import keys
from torchrl_riskworld.evaluation.probe import (
    MOTION_FEATURES,
    PROBE_FEATURES,
    PresentFrameProbe,
    history_features,
    present_features,
    subsample,
)
from torchrl_riskworld.testing import make_dummy_dataset


def feature(features, name):
    return features[..., PROBE_FEATURES.index(name)]


def test_present_features_closed_form():
    # A standing ego; a car 20 m ahead closing at 10 m/s: 16 m of box gap close in 1.6 s.
    clip = hand_clip([0.0], [closing(20.0, -10.0, 1)], ego_speed=0.0, acceleration=[-1.0])
    f = present_features(clip)[0, 0]
    assert f.shape == (len(PROBE_FEATURES),)
    assert (feature(f, "x").item(), feature(f, "vx").item(), feature(f, "distance").item()) == (
        20.0,
        -10.0,
        20.0,
    )
    assert feature(f, "ttc").item() == pytest.approx(1.6, abs=1e-5)
    assert (feature(f, "is_car").item(), feature(f, "ego_acceleration").item()) == (1.0, -1.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dummy_dataset(tmp_path_factory.mktemp("probe"), per_split=2, num_frames=30)


@pytest.fixture(scope="module")
def fitted(dataset):
    pytest.importorskip("sklearn.ensemble", reason="the probes need scikit-learn (the analysis extra)")
    load, read = spying(dataset)
    return PresentFrameProbe.fit(load, dataset, max_iter=20), read


def test_probe_is_fitted_on_train_and_val_only(fitted, dataset):
    probe, read = fitted
    assert set(read) == {"train", "val"}
    chosen = probe.parameters
    assert chosen["trained_on"] == "train" and chosen["chosen_on"] == "val" and chosen["random_state"] == 0
    assert probe.threshold == chosen["threshold"] and 0 < chosen["train_positives"] <= chosen["train_pairs"]
    again = PresentFrameProbe.fit(spying(dataset)[0], dataset, max_iter=20)  # fixed seed: the same probe
    assert again.parameters == chosen


def test_probe_reads_the_current_frame_only(fitted, dataset):
    probe, _ = fitted
    clip, annotation = spying(dataset)[0]("test")[0]
    t = 12
    before = probe.scores(clip, annotation)
    changed = clip.clone()
    for key in (
        keys.CLIP_ACTOR_XY,
        keys.CLIP_ACTOR_VELOCITY,
        keys.CLIP_EGO_XY,
        keys.CLIP_EGO_SPEED,
        keys.CLIP_EGO_ACCELERATION,
        keys.CLIP_ACTOR_HEADING,
    ):
        value = changed.get(key)
        noise = torch.randn_like(value) * 20
        noise[t] = 0  # every frame but t: its history and its future
        changed.set(key, value + noise)
    after = probe.scores(changed, annotation)
    assert torch.equal(after[t], before[t]) and not torch.equal(after, before)


def test_subsample_caps_the_pairs():
    y = np.array([True] * 50 + [False] * 1000)
    keep = subsample(y, max_pairs=110, negatives_per_positive=10, random_state=0)
    assert keep.size == 110 and int(y[keep].sum()) == 10
    assert np.array_equal(keep, subsample(y, max_pairs=110, negatives_per_positive=10, random_state=0))


def test_probe_without_scikit_learn_is_a_clear_error(dataset, monkeypatch):
    monkeypatch.setitem(sys.modules, "sklearn.ensemble", None)
    with pytest.raises(ImportError, match=r"pip install 'torchrl_riskworld\[analysis\]'"):
        PresentFrameProbe.fit(spying(dataset)[0], dataset)


def test_probe_without_ego_motion_ignores_the_ego(dataset):
    pytest.importorskip("sklearn.ensemble", reason="the probes need scikit-learn (the analysis extra)")
    clip = hand_clip([0.0], [closing(20.0, -10.0, 1)], ego_speed=0.0, acceleration=[-1.0])
    assert present_features(clip, ego_motion=False).shape[-1] == len(PROBE_FEATURES) - 2
    probe = PresentFrameProbe.fit_without_ego_motion(spying(dataset)[0], dataset, max_iter=20)
    assert not probe.ego_motion and probe.parameters["ego_motion"] is False
    assert probe.name == "Present-frame probe (no ego motion)"
    clip, annotation = spying(dataset)[0]("test")[0]
    before = probe.scores(clip, annotation)
    braking = (
        clip.clone()
    )  # the ego brakes harder: its speed enters the relative velocities, its acceleration nothing
    braking.set(keys.CLIP_EGO_ACCELERATION, braking.get(keys.CLIP_EGO_ACCELERATION) - 5.0)
    torch.testing.assert_close(probe.scores(braking, annotation), before)


def test_history_features_add_the_change_over_k_frames():
    # a car 20 m ahead braking at 2 m/s² relative to a standing ego: over K = 5 frames (0.2 s at 20 Hz)
    # its relative speed changed by -0.4 m/s; frames before the clip's start count as its first
    dt, K = 0.05, 5
    times = torch.arange(10) * dt
    x = 20.0 - 0.5 * 2.0 * times**2
    braking = (torch.stack((x, torch.zeros(10)), -1), torch.stack((-2.0 * times, torch.zeros(10)), -1))
    clip = hand_clip([0.0] * 10, [(*braking, torch.ones(10, dtype=torch.bool))], ego_speed=0.0)
    features = history_features(clip, frames=K)  # [T, M, F + F_motion + 1]
    F = len(PROBE_FEATURES)
    assert features.shape[-1] == F + len(MOTION_FEATURES) + 1
    torch.testing.assert_close(features[..., :F], present_features(clip))
    change = features[..., F : F + len(MOTION_FEATURES)]
    vx = MOTION_FEATURES.index("vx")
    assert change[9, 0, vx].item() == pytest.approx(-2.0 * (K - 1) * dt, abs=1e-5)
    assert change[2, 0, vx].item() == pytest.approx(-2.0 * 2 * dt, abs=1e-5)  # since frame 0
    assert (features[..., -1] == 1.0).all()  # perceived K - 1 frames ago
    with pytest.raises(ValueError, match="frames >= 2"):
        history_features(clip, frames=1)


def test_history_probe_reads_its_k_frames_only(dataset):
    pytest.importorskip("sklearn.ensemble", reason="the probes need scikit-learn (the analysis extra)")
    probe = PresentFrameProbe.fit_history(spying(dataset)[0], dataset, max_iter=20, history_frames=4)
    assert probe.name == "History probe (K = 4)" and probe.parameters["history_frames"] == 4
    clip, annotation = spying(dataset)[0]("test")[0]
    t = 12
    before = probe.scores(clip, annotation)
    changed = clip.clone()
    for key in (keys.CLIP_ACTOR_XY, keys.CLIP_ACTOR_VELOCITY, keys.CLIP_EGO_SPEED):
        value = changed.get(key)
        noise = torch.randn_like(value) * 20
        noise[t - 3 : t + 1] = 0  # frames t - 3 .. t kept; earlier history and the future changed
        changed.set(key, value + noise)
    after = probe.scores(changed, annotation)
    assert torch.equal(after[t], before[t]) and not torch.equal(after, before)
