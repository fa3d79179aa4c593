"""Forecast metrics of one row, pure torch: ADE/FDE, minimum distance, time-to-risk, sampled forecasts,
and the bootstrap over whole clips.

Every function takes rows (one per candidate and window) and returns per-row values, NaN where a row does
not count under the metric's row rule (docs/metrics.md, "Forecasting"); :func:`clip_bootstrap` averages
them with percentile intervals from resampling clips.

Examples:
    >>> import torch
    >>> target = torch.zeros(1, 3, 2)
    >>> pred = target + torch.tensor([1.0, 0.0])  # off by 1 m at every step
    >>> ade, fde = displacement_errors(pred, target, torch.ones(1, 3, dtype=torch.bool), (1, 3))
    >>> ade.tolist(), fde.tolist()
    ([[1.0, 1.0]], [[1.0, 1.0]])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "BOOTSTRAP_LEVEL",
    "MISS_THRESHOLD",
    "NLL_STD_FLOOR",
    "SAMPLE_INTERVAL",
    "bootstrap_weights",
    "clip_bootstrap",
    "displacement_errors",
    "min_distance_error",
    "sampled_errors",
    "time_to_risk_errors",
    "true_time_to_risk",
]

#: A sampled forecast misses a row when its best final displacement exceeds this [m].
MISS_THRESHOLD = 2.0
#: Central probability of the per-axis interval of the samples whose coverage of the truth is reported.
SAMPLE_INTERVAL = 0.9
#: Standard deviation added (in quadrature, per axis) to the samples' covariance in the NLL [m].
NLL_STD_FLOOR = 0.1
#: Confidence level of the bootstrap intervals.
BOOTSTRAP_LEVEL = 0.95


def _check_rows(pred: Tensor, target_xy: Tensor, future_mask: Tensor) -> tuple[int, int]:
    P, H, two = target_xy.shape
    assert two == 2 and pred.shape[-3:] == target_xy.shape, (pred.shape, target_xy.shape)
    assert future_mask.shape == (P, H) and future_mask.dtype == torch.bool, (
        future_mask.shape,
        future_mask.dtype,
    )
    return P, H


def _step_index(steps: Sequence[int], H: int) -> Tensor:
    index = torch.as_tensor(list(steps), dtype=torch.int64) - 1
    if index.numel() == 0 or int(index.min()) < 0 or int(index.max()) >= H:
        raise ValueError(f"steps must lie in 1..H = 1..{H}, got {list(steps)}")
    return index


def displacement_errors(
    pred_xy: Tensor, target_xy: Tensor, future_mask: Tensor, steps: Sequence[int]
) -> tuple[Tensor, Tensor]:
    """ADE and FDE of every row at each step T of ``steps``; NaN where the row does not count.

    FDE at T: ‖p̂_T − p*_T‖ for rows whose future is logged at step T. ADE up to T: the mean of ‖p̂_k − p*_k‖
    over k = 1..T for rows whose future is logged at every one of those steps.

    Shapes:
        pred_xy, target_xy: [P, H, 2] [m]; future_mask: [P, H] bool. Returns ADE, FDE: [P, S] [m],
        S = len(steps).

    Examples:
        >>> import torch
        >>> target = torch.zeros(1, 4, 2)
        >>> pred = torch.stack((torch.arange(1.0, 5.0), torch.zeros(4)), -1)[None]  # 1, 2, 3, 4 m off
        >>> ade, fde = displacement_errors(pred, target, torch.tensor([[True, True, True, False]]), (2, 3, 4))
        >>> ade.tolist(), fde.tolist()  # step 4 is not logged: neither counts there
        ([[1.5, 2.0, nan]], [[2.0, 3.0, nan]])
    """
    P, H = _check_rows(pred_xy, target_xy, future_mask)
    index = _step_index(steps, H)
    error = (pred_xy - target_xy).norm(dim=-1).masked_fill(~future_mask, 0.0)  # [P, H]
    logged_so_far = future_mask.long().cumprod(dim=-1).bool()  # [P, H]: logged at every step up to k
    ade = error.cumsum(dim=-1)[:, index] / (index + 1).to(error.dtype)  # [P, S]
    ade = ade.masked_fill(~logged_so_far[:, index], math.nan)
    fde = error[:, index].masked_fill(~future_mask[:, index], math.nan)  # [P, S]
    return ade, fde


def min_distance_error(pred_dist: Tensor, target_dist: Tensor, future_mask: Tensor) -> Tensor:
    """|min_k d̂_k − min_k d*_k| over the logged steps of each row; NaN for a row with none.

    Shapes:
        pred_dist, target_dist: [P, H] [m]; future_mask: [P, H] bool. Returns [P] [m].

    Examples:
        >>> import torch
        >>> pred, target = torch.tensor([[5.0, 1.0, 4.0]]), torch.tensor([[6.0, 3.0, 0.0]])
        >>> min_distance_error(pred, target, torch.tensor([[True, True, False]]))  # min 1 vs min 3
        tensor([2.])
    """
    assert pred_dist.shape == target_dist.shape == future_mask.shape, (pred_dist.shape, target_dist.shape)
    inf = torch.tensor(math.inf, dtype=pred_dist.dtype)
    error = (
        torch.where(future_mask, pred_dist, inf).amin(-1)
        - torch.where(future_mask, target_dist, inf).amin(-1)
    ).abs()
    return error.masked_fill(~future_mask.any(-1), math.nan)


def true_time_to_risk(curve: Tensor, future_mask: Tensor, *, threshold: float, dt: float) -> Tensor:
    """The logged time-to-risk: Δt · the first logged k with R*_{t+k} ≥ γ_ttr (the model's definition);
    NaN where the logged curve never reaches it.

    Shapes:
        curve: [P, H]; future_mask: [P, H] bool. Returns [P] [s].

    Examples:
        >>> import torch
        >>> curve = torch.tensor([[0.2, 0.6, 0.9], [0.1, 0.1, 0.1]])
        >>> true_time_to_risk(curve, torch.ones(2, 3, dtype=torch.bool), threshold=0.5, dt=0.05)
        tensor([0.1000,    nan])
    """
    assert curve.shape == future_mask.shape, (curve.shape, future_mask.shape)
    crossed = (curve >= threshold) & future_mask  # [P, H]
    first = crossed.long().argmax(dim=-1)  # [P], the first True (0 where none)
    ttr = (first + 1).to(curve.dtype) * dt
    return ttr.masked_fill(~crossed.any(-1), math.nan)


def time_to_risk_errors(pred_ttr: Tensor, true_ttr: Tensor, future_mask: Tensor) -> dict[str, Tensor]:
    """Per row: the absolute TTR error where both cross, and whether the model crosses where the truth does
    and where it does not (1.0 / 0.0; NaN where the row does not count).

    A row counts as "the truth does not cross" only when its whole future is logged (a truncated future may
    cross after the clip's end).

    Shapes:
        pred_ttr, true_ttr: [P] [s], NaN where never crossed; future_mask: [P, H] bool. Returns
        ``{"abs_error", "crossed_when_true", "crossed_when_false"}``, each [P].

    Examples:
        >>> import torch
        >>> nan = float("nan")
        >>> out = time_to_risk_errors(torch.tensor([1.0, nan, 0.5, nan]), torch.tensor([1.5, 2.0, nan, nan]),
        ...                           torch.ones(4, 2, dtype=torch.bool))
        >>> out["abs_error"].tolist(), out["crossed_when_true"].tolist(), out["crossed_when_false"].tolist()
        ([0.5, nan, nan, nan], [1.0, 0.0, nan, nan], [nan, nan, 1.0, 0.0])
    """
    assert pred_ttr.shape == true_ttr.shape == future_mask.shape[:1], (pred_ttr.shape, true_ttr.shape)
    pred_crosses, true_crosses = ~torch.isnan(pred_ttr), ~torch.isnan(true_ttr)
    nan = torch.tensor(math.nan, dtype=pred_ttr.dtype)
    crossed = pred_crosses.to(pred_ttr.dtype)
    return {
        "abs_error": (pred_ttr - true_ttr).abs(),  # NaN unless both cross
        "crossed_when_true": torch.where(true_crosses, crossed, nan),
        "crossed_when_false": torch.where(~true_crosses & future_mask.all(-1), crossed, nan),
    }


def sampled_errors(
    samples: Tensor,
    target_xy: Tensor,
    future_mask: Tensor,
    steps: Sequence[int],
    *,
    miss_threshold: float = MISS_THRESHOLD,
    interval: float = SAMPLE_INTERVAL,
    std_floor: float = NLL_STD_FLOOR,
) -> dict[str, Tensor]:
    """Per-row metrics of S sampled forecasts at each step T of ``steps``; NaN where the row does not count.

    - ``min_ade``, ``min_fde``: the best sample's ADE up to T / FDE at T (the rows of
      :func:`displacement_errors`).
    - ``miss``: 1.0 when ``min_fde`` exceeds ``miss_threshold`` [m], else 0.0.
    - ``coverage``: the fraction of the truth's two coordinates at T inside the samples' per-axis central
      ``interval`` (empirical quantiles, linear interpolation); nominal value ``interval``.
    - ``nll``: −log N(p*_T; mean, Σ + floor²·I) of the samples at T, Σ their population covariance [nats].

    Shapes:
        samples: [S, P, H, 2] [m]; target_xy: [P, H, 2]; future_mask: [P, H] bool. Returns
        ``{name: [P, len(steps)]}``.

    Examples:
        >>> import torch
        >>> target = torch.zeros(1, 2, 2)
        >>> samples = torch.stack([target + 3.0, target, target - 1.0])  # one sample is the truth
        >>> out = sampled_errors(samples, target, torch.ones(1, 2, dtype=torch.bool), (2,))
        >>> out["min_fde"].tolist(), out["miss"].tolist(), out["coverage"].tolist()
        ([[0.0]], [[0.0]], [[1.0]])
    """
    S = samples.shape[0]
    P, H = _check_rows(samples, target_xy, future_mask)
    assert samples.dim() == 4 and S >= 1, samples.shape
    index = _step_index(steps, H)
    per_sample = [displacement_errors(sample, target_xy, future_mask, steps) for sample in samples]
    min_ade = torch.stack([ade for ade, _ in per_sample]).amin(0)  # [P, T]; NaN rows stay NaN
    min_fde = torch.stack([fde for _, fde in per_sample]).amin(0)
    at = samples[:, :, index]  # [S, P, T, 2]
    truth = target_xy[:, index]  # [P, T, 2]
    low, high = torch.quantile(
        at, torch.tensor([(1 - interval) / 2, (1 + interval) / 2], dtype=at.dtype), dim=0
    )
    coverage = ((truth >= low) & (truth <= high)).to(at.dtype).mean(-1)  # [P, T]
    mean = at.mean(0)  # [P, T, 2]
    centred = at - mean
    cov = torch.einsum("spta,sptb->ptab", centred, centred) / S  # [P, T, 2, 2]
    cov = cov + std_floor**2 * torch.eye(2, dtype=at.dtype)
    d = truth - mean  # [P, T, 2]
    det = cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] * cov[..., 1, 0]
    quad = (
        cov[..., 1, 1] * d[..., 0] ** 2
        - 2 * cov[..., 0, 1] * d[..., 0] * d[..., 1]
        + cov[..., 0, 0] * d[..., 1] ** 2
    ) / det
    nll = 0.5 * quad + 0.5 * det.log() + math.log(2 * math.pi)
    at_step = future_mask[:, index]  # [P, T]
    nan = torch.tensor(math.nan, dtype=at.dtype)
    return {
        "min_ade": min_ade,
        "min_fde": min_fde,
        "miss": torch.where(at_step, (min_fde > miss_threshold).to(at.dtype), nan),
        "coverage": torch.where(at_step, coverage, nan),
        "nll": torch.where(at_step, nll, nan),
    }


# --- the bootstrap over clips ----------------------------------------------------------------------------


def bootstrap_weights(num_clips: int, resamples: int, seed: int = 0) -> Tensor:
    """How often each clip is drawn in each of ``resamples`` draws of ``num_clips`` clips with replacement.

    Every cell of a split is bootstrapped with the same weights, so that differences are paired.

    Shapes:
        Returns [R, C] float64 counts (each row sums to C).

    Examples:
        >>> w = bootstrap_weights(5, 3, seed=0)
        >>> w.shape, w.sum(1).tolist()
        (torch.Size([3, 5]), [5.0, 5.0, 5.0])
    """
    if resamples < 1 or num_clips < 0:
        raise ValueError(f"resamples must be >= 1 and num_clips >= 0, got {resamples}, {num_clips}")
    generator = torch.Generator().manual_seed(seed)
    draws = torch.randint(max(num_clips, 1), (resamples, num_clips), generator=generator)  # [R, C]
    return torch.zeros(resamples, num_clips, dtype=torch.float64).scatter_add_(
        1, draws, torch.ones(resamples, num_clips, dtype=torch.float64)
    )


def clip_bootstrap(values: Tensor, clip: Tensor, weights: Tensor, *, level: float = BOOTSTRAP_LEVEL) -> dict:
    """Means of per-row values with percentile intervals from resampling whole clips.

    A resample's mean is Σ_c w_c · (sum of clip c) / Σ_c w_c · (rows of clip c): the rows of one clip are
    drawn together. NaN values do not count (a row outside a metric's row rule).

    Args:
        values: per-row values, one column per metric (NaN: not counted).
        clip: each row's clip index in [0, C).
        weights: :func:`bootstrap_weights`.
        level: the interval's confidence level.

    Shapes:
        values: [P, M]; clip: [P] int64; weights: [R, C]. Returns ``{"value", "low", "high": [M] float64,
        "rows": [M] int64}``; NaN where no row counts (and intervals NaN where no resample has a row).

    Examples:
        >>> import torch
        >>> values = torch.tensor([[0.0], [1.0]])  # clip 0 holds a 0, clip 1 a 1
        >>> out = clip_bootstrap(values, torch.tensor([0, 1]), bootstrap_weights(2, 1000, seed=0))
        >>> out["value"].tolist(), out["low"].tolist(), out["high"].tolist()
        ([0.5], [0.0], [1.0])
    """
    P, M = values.shape
    R, C = weights.shape
    assert clip.shape == (P,), (clip.shape, values.shape)
    counted = ~torch.isnan(values)
    sums = torch.zeros(C, M, dtype=torch.float64).index_add_(0, clip, values.double().nan_to_num(0.0))
    counts = torch.zeros(C, M, dtype=torch.float64).index_add_(0, clip, counted.double())
    means = (weights @ sums) / (weights @ counts)  # [R, M], 0/0 = NaN
    alpha = (1 - level) / 2
    low, high = torch.nanquantile(means, torch.tensor([alpha, 1 - alpha], dtype=torch.float64), dim=0)
    return {"value": sums.sum(0) / counts.sum(0), "low": low, "high": high, "rows": counted.sum(0)}
