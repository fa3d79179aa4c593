"""Does the spread of sampled futures flag the model's wrong decisions?

Each valid candidate of each window gets the deterministic decision ``σ(r_t^i) ≥ η`` (the default
inference path, η the checkpoint's) and the spread of S sampled rollouts,
``("pred", "risk_std")`` (:class:`~torchrl_riskworld.modules.uncertainty.SampledRollouts`). A
decision is *wrong* when it disagrees with the label y_t^i. If the spread carries information
about errors it is larger on wrong decisions: the AUROC of the spread as a detector of wrong
decisions is then above 0.5 (0.5 = chance). As a reference, the AUROC of the *margin* detector
−|σ(r) − η| (closeness to the threshold, needing no sampling) is reported next to it, pooled and
per scenario type. Run through ``python -m torchrl_riskworld.experiments.calibration --num-samples S``.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.evaluation.predict import candidate_scores
from torchrl_riskworld.modules.uncertainty import SampledRollouts

#: The sampled statistics collected per candidate.
SAMPLED_KEYS = (keys.RISK_MEAN, keys.RISK_STD, keys.MIN_DIST_STD, keys.TTR_CROSSED)


def auroc(score: Tensor, positive: Tensor) -> float | None:
    """Area under the ROC curve of ``score`` for detecting ``positive`` (Mann–Whitney U, ties count ½).

    Shapes:
        score: [P]; positive: [P] bool. Returns a float in [0, 1], None without positives or negatives.

    Examples:
        >>> auroc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([False, False, True, True]))
        0.75
        >>> auroc(torch.tensor([1.0, 1.0]), torch.tensor([True, False]))  # a tie is a coin flip
        0.5
    """
    if score.dim() != 1 or positive.shape != score.shape:
        raise ValueError(
            f"score and positive must be [P] alike, got {tuple(score.shape)}, {tuple(positive.shape)}"
        )
    positive = positive.bool()
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    # Average ranks (1-based) with ties sharing the mean of their ranks.
    values, inverse, counts = torch.unique(score.double(), return_inverse=True, return_counts=True)
    last = torch.cumsum(counts, 0).double()  # rank of the last member of each tie group
    mean_rank = last - (counts.double() - 1) / 2
    ranks = mean_rank[inverse]
    u = float(ranks[positive].sum()) - n_pos * (n_pos + 1) / 2
    return u / (n_pos * n_neg)


def sampled_candidate_scores(
    model: torch.nn.Module,
    dataset: ClipDataset,
    *,
    num_samples: int,
    batch_size: int = 256,
    samples_per_pass: int | None = None,
) -> dict[str, Tensor]:
    """:func:`~torchrl_riskworld.evaluation.predict.candidate_scores` plus the sampled statistics.

    Returns:
        ``{"logit", "label", "type_index"}`` (the deterministic path) and each key of :data:`SAMPLED_KEYS`,
        all [P], one row per valid candidate of every window.
    """
    sampled = SampledRollouts(model, num_samples=num_samples, samples_per_pass=samples_per_pass)
    return candidate_scores(sampled, dataset, batch_size, extra_keys=SAMPLED_KEYS)


def error_detection(prob: Tensor, spread: Tensor, label: Tensor, eta: float) -> dict:
    """Wrong decisions at η and how well the spread (and the margin) detects them.

    Shapes:
        prob, spread, label: [P].

    Returns:
        ``{"candidates", "wrong", "spread_wrong", "spread_right", "auroc_spread", "auroc_margin"}``
        (mean spreads and AUROCs null where a side is empty).

    Examples:
        >>> out = error_detection(torch.tensor([0.9, 0.8, 0.2, 0.6]), torch.tensor([0.3, 0.01, 0.02, 0.2]),
        ...                       torch.tensor([False, True, False, True]), eta=0.5)
        >>> out["wrong"], out["auroc_spread"], round(out["spread_wrong"], 3)
        (1, 1.0, 0.3)
    """
    label = label.bool()
    wrong = (prob >= eta) != label
    out = {"candidates": int(prob.numel()), "wrong": int(wrong.sum())}
    out["spread_wrong"] = float(spread[wrong].mean()) if bool(wrong.any()) else None
    out["spread_right"] = float(spread[~wrong].mean()) if bool((~wrong).any()) else None
    out["auroc_spread"] = auroc(spread, wrong)
    out["auroc_margin"] = auroc(-(prob - eta).abs(), wrong)
    return out


def uncertainty_analysis(scores: Mapping[str, Tensor], eta: float, *, num_samples: int) -> dict:
    """:func:`error_detection` of :func:`sampled_candidate_scores`' output, pooled ("all") and per type.

    Returns:
        ``{"num_samples", "threshold", "groups": {"all" | type: error_detection(...)}}``.
    """
    prob = torch.sigmoid(scores["logit"])
    spread, label, type_index = scores[keys.RISK_STD], scores["label"], scores["type_index"]
    groups = {"all": torch.ones_like(label, dtype=torch.bool)}
    for index, scenario_type in enumerate(keys.SCENARIO_TYPES):
        if bool((type_index == index).any()):
            groups[scenario_type] = type_index == index
    return {
        "num_samples": num_samples,
        "threshold": eta,
        "groups": {
            name: error_detection(prob[rows], spread[rows], label[rows], eta) for name, rows in groups.items()
        },
    }
