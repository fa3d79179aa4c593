import math

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.evaluation.metrics import evaluate_type, precision_recall_f1
from torchrl_riskworld.evaluation.predict import (
    NOT_INPUTS,
    choose_threshold,
    model_inputs,
    model_outputs,
    predict_clips,
    threshold_predictions,
)
from torchrl_riskworld.testing import make_dummy_dataset


def tiny_cfg():
    return RiskWorldConfig.tiny(use_world_features=False)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return make_riskworld(tiny_cfg())


def _load(root, split="test"):
    return ClipDataset.from_config(root, tiny_cfg(), split=split, progress=False)


def test_every_frame_once(tmp_path, model):
    dataset = _load(make_dummy_dataset(tmp_path))
    scores = predict_clips(model, dataset, batch_size=7)
    assert set(scores) == set(keys.SCENARIO_TYPES)
    seen = {
        (name, frame)
        for scenarios in scores.values()
        for name, frames in scenarios.items()
        for frame in frames
    }
    expected = {
        (a.name, f)
        for a, T in zip(dataset.annotations, dataset.clip_lengths.tolist(), strict=True)
        for f in range(1, T + 1)
    }
    assert seen == expected
    values = [s for sc in scores.values() for fr in sc.values() for a in fr.values() for s in a.values()]
    assert values and all(0.0 <= v <= 1.0 for v in values)
    assert model.training  # mode restored


def test_causality_future_corruption_changes_nothing_up_to_t(tmp_path, model):
    t = 14  # 0-based index; frames 1..t+1 must not change
    target = "dummy-8_00000_s8_clear_"  # the first test clip (interactive)

    def corrupt(name, clip):
        if name != target:
            return
        g = torch.Generator().manual_seed(123)
        for key in (
            keys.CLIP_ACTOR_XY,
            keys.CLIP_ACTOR_VELOCITY,
            keys.CLIP_EGO_XY,
            keys.CLIP_EGO_SPEED,
            keys.CLIP_EGO_HEADING,
        ):
            value = clip.get(key)
            value[t + 1 :] = torch.randn(value[t + 1 :].shape, generator=g) * 30

    clean = predict_clips(model, _load(make_dummy_dataset(tmp_path / "clean")), batch_size=16)
    changed = predict_clips(
        model, _load(make_dummy_dataset(tmp_path / "changed", corrupt=corrupt)), batch_size=16
    )
    for scenario_type, scenarios in clean.items():
        for name, frames in scenarios.items():
            for frame, actors in frames.items():
                if name != target or frame <= t + 1:
                    assert changed[scenario_type][name][frame] == pytest.approx(actors, abs=1e-6), (
                        name,
                        frame,
                    )
    # The corruption is real: some later frame of the clip changes.
    later = [f for f in clean["interactive"][target] if f > t + 1]
    assert any(clean["interactive"][target][f] != changed["interactive"][target][f] for f in later)


def test_the_model_is_fed_no_label_and_no_logged_future(tmp_path):
    dataset = _load(make_dummy_dataset(tmp_path))
    window = next(dataset.iterate_windows(4))
    assert keys.EGO_FUTURE_ACTION in window.keys(True) and keys.SCENARIO_TYPE in window.keys(True)
    inputs = model_inputs(window)
    assert not set(inputs.keys(True)) & set(NOT_INPUTS)
    assert keys.OBJECT_HISTORY in inputs.keys(True) and keys.OBJECT_ID in inputs.keys(True)
    conditioned = make_riskworld(tiny_cfg().replace(action_dim=2))
    with pytest.raises(ValueError, match="action-conditioned"):
        next(model_outputs(conditioned, dataset))
    # Knowingly given the logged actions (training's validation): it runs.
    assert keys.EGO_FUTURE_ACTION in model_inputs(window, logged_actions=True).keys(True)
    assert predict_clips(conditioned, dataset, logged_actions=True).keys() == set(keys.SCENARIO_TYPES)


def test_threshold_predictions():
    assert threshold_predictions({"a": {1: {"7": 0.2, "8": 0.9}}}, 0.5) == {"a": {1: {"7": False, "8": True}}}


def test_choose_threshold_matches_brute_force(tmp_path, model):
    root = make_dummy_dataset(tmp_path)
    scores = predict_clips(model, _load(root), batch_size=32)
    # Make the scores informative enough that F1 varies over the grid.
    g = torch.Generator().manual_seed(0)
    for scenarios in scores.values():
        for frames in scenarios.values():
            for actors in frames.values():
                for actor in actors:
                    bump = 0.5 if actor == "100" else 0.0
                    actors[actor] = min(1.0, float(torch.rand((), generator=g)) * 0.5 + bump)
    grid = [0.1, 0.3, 0.5, 0.55, 0.7, 0.9]
    eta, f1 = choose_threshold(scores, root, grid=grid)
    brute = []
    for candidate in grid:
        totals = dict(TP=0, FP=0, FN=0)
        for scenario_type, scenarios in scores.items():
            result = evaluate_type(threshold_predictions(scenarios, candidate), scenario_type, root)
            for k in totals:
                totals[k] += result[k]
        brute.append(precision_recall_f1(totals["TP"], totals["FP"], totals["FN"])[2])
    assert f1 == pytest.approx(max(brute))
    assert eta == grid[brute.index(max(brute))]
    assert len(set(brute)) > 1


def test_non_finite_model_output_raises(tmp_path):
    from torchrl_riskworld.evaluation.predict import NonFiniteScoreError

    torch.manual_seed(0)
    broken = make_riskworld(tiny_cfg())
    with torch.no_grad():
        broken.heads.module.pool.net.net[-1].bias.fill_(math.nan)  # every risk logit NaN
    dataset = _load(make_dummy_dataset(tmp_path))
    with pytest.raises(NonFiniteScoreError, match=r"non-finite risk logits at \['dummy-\d+_\w+ frame \d+'"):
        predict_clips(broken, dataset, batch_size=16)
    with pytest.raises(
        NonFiniteScoreError, match=r"score nan at \['interactive', 'clip', 3, '7'\] is not finite"
    ):
        threshold_predictions({"interactive": {"clip": {3: {"7": math.nan}}}}, 0.5)
    assert threshold_predictions({"interactive": {"clip": {3: {"7": 0.6}}}}, 0.5) == {
        "interactive": {"clip": {3: {"7": True}}}
    }
