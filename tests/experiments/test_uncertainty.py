import itertools

import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.experiments.uncertainty import auroc, error_detection, uncertainty_analysis


def _pairwise_auroc(score, positive):
    # P(score of a positive > score of a negative) + ½ P(tie), over every pair.
    pos, neg = score[positive].tolist(), score[~positive].tolist()
    wins = sum(1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg))
    return wins / (len(pos) * len(neg))


def test_auroc_matches_the_pairwise_definition():
    g = torch.Generator().manual_seed(0)
    score = torch.randint(0, 6, (200,), generator=g).float()  # many ties
    positive = torch.rand(200, generator=g) < 0.3
    assert auroc(score, positive) == pytest.approx(_pairwise_auroc(score, positive))
    assert auroc(torch.tensor([0.0, 1.0]), torch.tensor([False, True])) == 1.0
    assert auroc(torch.tensor([0.0, 1.0]), torch.tensor([True, False])) == 0.0
    assert auroc(torch.tensor([0.0, 1.0]), torch.tensor([True, True])) is None


def test_a_spread_that_is_larger_on_errors_detects_them():
    g = torch.Generator().manual_seed(1)
    prob = torch.rand(1000, generator=g)
    label = torch.rand(1000, generator=g) < prob  # calibrated scores: errors happen near η
    wrong = (prob >= 0.5) != label
    spread = torch.where(wrong, 0.2, 0.05) + 0.01 * torch.rand(1000, generator=g)
    out = error_detection(prob, spread, label, 0.5)
    assert out["wrong"] == int(wrong.sum()) and out["auroc_spread"] == 1.0
    assert out["spread_wrong"] > out["spread_right"]
    assert 0.5 < out["auroc_margin"] < 1.0  # closeness to η is informative, but not perfectly
    noise = error_detection(prob, torch.rand(1000, generator=g), label, 0.5)
    assert abs(noise["auroc_spread"] - 0.5) < 0.1


def test_analysis_groups_by_type():
    scores = {
        "logit": torch.tensor([2.0, -2.0, 0.1, -0.1]),
        "label": torch.tensor([True, False, False, True]),
        "type_index": torch.tensor([0, 0, 3, 3]),
        keys.RISK_STD: torch.tensor([0.0, 0.0, 0.3, 0.2]),
    }
    out = uncertainty_analysis(scores, 0.5, num_samples=4)
    assert set(out["groups"]) == {"all", "interactive", "non-interactive"}
    assert out["groups"]["interactive"]["wrong"] == 0 and out["groups"]["interactive"]["auroc_spread"] is None
    assert out["groups"]["all"]["wrong"] == 2 and out["groups"]["all"]["auroc_spread"] == 1.0
