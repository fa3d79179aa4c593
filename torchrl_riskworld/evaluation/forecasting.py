"""Forecasting: is the world model's imagined future the future? ADE/FDE, minimum-distance and time-to-risk
errors of the decoded rollout against kinematic baselines, with clip-bootstrap intervals.

:func:`collect_rows` keeps one row per valid candidate of every window of a split (the model's decodes,
the logged future, the state and history it saw); :func:`fit_train_statistics` computes what the
baselines take from the train split (the mean target per step, the Kalman noises);
:func:`score_forecasts` scores every method on the same rows, per subset (the metrics:
:mod:`~torchrl_riskworld.evaluation.forecast_metrics`; the baselines:
:mod:`~torchrl_riskworld.evaluation.forecast_baselines`).
Definitions, row rules and baselines: ``docs/metrics.md``, "Forecasting"; the command:
:mod:`torchrl_riskworld.evaluation.forecast`.

Examples:
    >>> report_steps(horizon=60, frame_dt=0.05)  # the first step, 1, 2 and 3 s
    (1, 20, 40, 60)
    >>> METHODS[:3]
    ('riskworld', 'cv', 'cv_kalman')
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass, field, fields

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.evaluation.forecast_baselines import (
    CA_KALMAN,
    CA_KALMAN_GRID,
    CV_KALMAN,
    CV_KALMAN_GRID,
    KalmanSettings,
    constant_velocity,
    constant_velocity_given_ego_future,
    kalman_track,
    kalman_tracks,
    mean_track,
    zero_motion,
)
from torchrl_riskworld.evaluation.forecast_metrics import (
    BOOTSTRAP_LEVEL,
    bootstrap_weights,
    clip_bootstrap,
    displacement_errors,
    min_distance_error,
    sampled_errors,
    time_to_risk_errors,
    true_time_to_risk,
)
from torchrl_riskworld.evaluation.ground_truth import ID_MODULUS
from torchrl_riskworld.evaluation.predict import NonFiniteScoreError, model_inputs, model_outputs

__all__ = [
    "METHODS",
    "METHOD_LABELS",
    "ForecastRows",
    "TrainStatistics",
    "collect_rows",
    "fit_train_statistics",
    "forecast_split",
    "method_labels",
    "method_tracks",
    "metric_names",
    "report_steps",
    "score_forecasts",
    "window_rows",
]

#: The methods scored, in table order: the model, then the baselines (docs/metrics.md, "Forecasting").
METHODS = ("riskworld", "cv", "cv_kalman", "ca_kalman", "zero_motion", "train_mean", "cv_ego_future")
METHOD_LABELS = {
    "riskworld": "RiskWorld",
    "cv": "Constant velocity",
    "cv_kalman": "CV Kalman (history)",
    "ca_kalman": "CA Kalman (history)",
    "zero_motion": "Zero motion",
    "train_mean": "Train mean",
    "cv_ego_future": "CV given the ego's logged future",
}
#: The baselines each model-minus-baseline difference is bootstrapped against (paired, same resamples).
DIFFERENCES = ("cv", "cv_ego_future")
_X, _Y, _VX, _VY = (keys.OBJECT_STATE_FIELDS.index(name) for name in ("x", "y", "vx", "vy"))
_SPEED = keys.EGO_STATE_FIELDS.index("speed")


def report_steps(
    horizon: int, frame_dt: float, seconds: Sequence[float] = (1.0, 2.0, 3.0)
) -> tuple[int, ...]:
    """The rollout steps reported: the first (k = 1) and k = round(T / Δt) for each T of ``seconds`` within
    the horizon, plus the last step H when the horizon ends before the last T.

    Examples:
        >>> report_steps(60, 0.05), report_steps(8, 0.05), report_steps(30, 0.05)
        ((1, 20, 40, 60), (1, 8), (1, 20, 30))
    """
    steps = {1} | {round(T / frame_dt) for T in seconds if round(T / frame_dt) <= horizon}
    if seconds and round(max(seconds) / frame_dt) > horizon:
        steps.add(horizon)
    return tuple(sorted(k for k in steps if k >= 1))


# --- rows --------------------------------------------------------------------------------------------------


@dataclass
class ForecastRows:
    """One row per valid candidate (P rows) of every window of a split: what the model decoded, the logged
    future, and what the baselines read. Tensors are float32 (int64 / bool where named).

    Attributes:
        pred_xy [P, H, 2], pred_dist [P, H], pred_min_dist [P], pred_ttr [P] (NaN: never crossed): the model's
        ``("pred", ...)`` decodes. target_xy [P, H, 2], target_dist [P, H], future_mask [P, H] bool,
        target_curve [P, H]: the logged future. xy, velocity [P, 2]: the detected state at t (ego frame
        at t). history_xy [P, K, 2], history_mask [P, K] bool: the observed track. ego_speed [P] [m/s],
        ego_action [P, H, 2]: the ego at t and its logged future actions. clip, frame, scenario_type [P]
        int64; risk_actor [P] bool (an annotated risk actor of its clip). sampled: per-row sampled-rollout
        metrics (:func:`sampled_errors`, [P, len(steps)] each), empty without samples; steps: their steps.
    """

    pred_xy: Tensor
    pred_dist: Tensor
    pred_min_dist: Tensor
    pred_ttr: Tensor
    target_xy: Tensor
    target_dist: Tensor
    future_mask: Tensor
    target_curve: Tensor
    xy: Tensor
    velocity: Tensor
    history_xy: Tensor
    history_mask: Tensor
    ego_speed: Tensor
    ego_action: Tensor
    clip: Tensor
    frame: Tensor
    scenario_type: Tensor
    risk_actor: Tensor
    sampled: dict[str, Tensor] = field(default_factory=dict)
    steps: tuple[int, ...] = ()
    num_samples: int = 0

    def __len__(self) -> int:
        return self.target_xy.shape[0]

    @property
    def horizon(self) -> int:
        return self.target_xy.shape[1]

    @classmethod
    def concat(cls, parts: Sequence[dict], **extra) -> ForecastRows:
        """Rows from per-batch dicts of the tensor fields (and ``"sampled"`` dicts)."""
        names = [f.name for f in fields(cls) if f.name not in ("sampled", "steps", "num_samples")]
        values = {name: torch.cat([part[name] for part in parts]) for name in names}
        sampled_names = parts[0].get("sampled", {}).keys() if parts else ()
        sampled = {name: torch.cat([part["sampled"][name] for part in parts]) for name in sampled_names}
        return cls(**values, sampled=sampled, **extra)


def _risk_ids(annotations) -> Tensor:
    # [C, A] int64: each clip's annotated risk actor ids, -1 padding.
    most = max([len(a.risk_actor_ids) for a in annotations] + [1])
    ids = torch.full((len(annotations), most), -1, dtype=torch.int64)
    for c, annotation in enumerate(annotations):
        if annotation.risk_actor_ids:
            ids[c, : len(annotation.risk_actor_ids)] = torch.tensor(
                annotation.risk_actor_ids, dtype=torch.int64
            )
    return ids


def window_rows(window: TensorDictBase, risk_ids: Tensor | None = None) -> dict[str, Tensor]:
    """The per-row fields a window gives without the model, for its valid candidates.

    Args:
        window: window batch (``ClipDataset.iterate_windows``).
        risk_ids: [C, A] annotated risk actor ids per clip, -1 padding; compared with the candidates' ids
            modulo 65536, as RiskBench compares ids. None: ``risk_actor`` is all False.

    Shapes:
        window: batch size [B] with N candidates. Returns tensors with P = number of valid candidates first.
    """
    mask = window.get(keys.OBJECT_MASK)  # [B, N]
    B, N = mask.shape
    state = window.get(keys.OBJECT_STATE)[mask].float()  # [P, F]
    history = window.get(keys.OBJECT_HISTORY)[mask].float()  # [P, K, F]

    def per_row(value: Tensor) -> Tensor:  # a per-window value [B, ...] repeated for its rows
        return value.unsqueeze(1).expand(B, N, *value.shape[1:])[mask]

    clip = per_row(window.get(keys.WINDOW_CLIP))  # [P]
    ids = window.get(keys.OBJECT_ID)[mask]  # [P]
    if risk_ids is None:
        risk = torch.zeros_like(ids, dtype=torch.bool)
    else:
        annotated = risk_ids[clip]  # [P, A]
        risk = (((ids % ID_MODULUS).unsqueeze(-1) == annotated % ID_MODULUS) & (annotated >= 0)).any(-1)
    return {
        "target_xy": window.get(keys.TARGET_XY)[mask].float(),
        "target_dist": window.get(keys.TARGET_DIST)[mask].float(),
        "future_mask": window.get(keys.FUTURE_MASK)[mask],
        "target_curve": window.get(keys.TARGET_CURVE)[mask].float(),
        "xy": state[:, [_X, _Y]],
        "velocity": state[:, [_VX, _VY]],
        "history_xy": history[..., [_X, _Y]],
        "history_mask": window.get(keys.OBJECT_HISTORY_MASK)[mask],
        "ego_speed": per_row(window.get(keys.EGO_STATE)[:, _SPEED].float()),
        "ego_action": per_row(window.get(keys.EGO_FUTURE_ACTION).float()),
        "clip": clip,
        "frame": per_row(window.get(keys.WINDOW_FRAME)),
        "scenario_type": per_row(window.get(keys.SCENARIO_TYPE)),
        "risk_actor": risk,
    }


def _check_finite(result: TensorDictBase, window: TensorDictBase, dataset: ClipDataset, what: str) -> None:
    # NonFiniteScoreError naming the clips and frames where a valid candidate's decoded position or
    # distance is not finite.
    mask = window.get(keys.OBJECT_MASK)
    finite = torch.isfinite(result.get(keys.PRED_XY)).flatten(-2).all(-1) & torch.isfinite(
        result.get(keys.PRED_DIST)
    ).all(-1)  # [B, N]
    bad = (~finite & mask).any(-1)  # [B]
    if bool(bad.any()):
        clip, frame = window.get(keys.WINDOW_CLIP)[bad], window.get(keys.WINDOW_FRAME)[bad]
        where = [
            f"{dataset.annotations[int(c)].name} frame {int(f)}" for c, f in zip(clip, frame, strict=True)
        ]
        more = f" and {len(where) - 5} more windows" if len(where) > 5 else ""
        raise NonFiniteScoreError(
            f"the model's {what} decoded non-finite positions or distances at {where[:5]}{more}"
        )


def _progress(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm ships with torchrl
        return None
    return tqdm(total=total, unit="window", desc=desc)


def _windows(batches: Iterator, total: int, progress: bool, desc: str) -> Iterator:
    # `batches` with a tqdm bar counting windows.
    bar = _progress(total, progress, desc)
    try:
        for item in batches:
            yield item
            if bar is not None:
                bar.update((item[0] if isinstance(item, tuple) else item).batch_size[0])
    finally:
        if bar is not None:
            bar.close()


def collect_rows(
    model: torch.nn.Module,
    dataset: ClipDataset,
    *,
    steps: Sequence[int],
    batch_size: int = 256,
    num_samples: int = 0,
    seed: int = 0,
    progress: bool = False,
) -> ForecastRows:
    """Run ``model`` over every window of ``dataset`` and keep one row per valid candidate.

    The model runs in eval mode under ``set_exploration_type(DETERMINISTIC)`` on the inputs of
    :func:`~torchrl_riskworld.evaluation.predict.model_inputs` (an action-conditioned model, one that reads
    ``("ego", "future_action")``, is given the logged ego actions). With ``num_samples = S > 0`` it runs S
    more times per batch under ``ExplorationType.RANDOM`` (the object RSSM samples z; seeded by ``seed``,
    torch's global generator restored afterwards) and keeps only the per-row metrics of those samples at
    ``steps`` (:func:`sampled_errors`), not the samples.

    Args:
        model: a TensorDict module over the schema's inputs writing ``("pred", ...)`` (a
            :class:`~torchrl_riskworld.modules.world_model.RiskWorldModel`), with the dataset's K, H, N.
        dataset: the split.
        steps: the steps of the sampled metrics (:func:`report_steps`).
        batch_size: windows per forward.
        num_samples: S, sampled rollouts per window (0: none).
        seed: seed of the samples.
        progress: a tqdm bar over the windows.

    Raises:
        NonFiniteScoreError: a decoded position or distance of a valid candidate is NaN or infinite.
    """
    if num_samples < 0:
        raise ValueError(f"num_samples must be >= 0, got {num_samples}")
    logged = keys.EGO_FUTURE_ACTION in set(getattr(model, "in_keys", ()))
    risk_ids = _risk_ids(dataset.annotations)
    parts = []
    batches = model_outputs(model, dataset, batch_size, logged_actions=logged)
    # closing: an error mid-split still gives the model its mode back at once (model_outputs' finally)
    with (
        closing(batches),
        torch.no_grad(),
        torch.random.fork_rng(),
        set_exploration_type(ExplorationType.DETERMINISTIC),
    ):
        torch.manual_seed(seed)
        for window, result in _windows(batches, dataset.num_frames, progress, "forecasting"):
            _check_finite(result, window, dataset, "rollout")
            mask = window.get(keys.OBJECT_MASK)
            part = window_rows(window, risk_ids)
            part["pred_xy"] = result.get(keys.PRED_XY)[mask].float()
            part["pred_dist"] = result.get(keys.PRED_DIST)[mask].float()
            part["pred_min_dist"] = result.get(keys.MIN_DIST)[mask].float()
            part["pred_ttr"] = result.get(keys.TTR)[mask].float()
            if num_samples:
                samples = []
                with set_exploration_type(ExplorationType.RANDOM):
                    for _ in range(num_samples):
                        sample = model(model_inputs(window, logged_actions=logged))
                        _check_finite(sample, window, dataset, "sampled rollout")
                        samples.append(sample.get(keys.PRED_XY)[mask].float())
                part["sampled"] = sampled_errors(
                    torch.stack(samples), part["target_xy"], part["future_mask"], steps
                )
            parts.append(part)
    return ForecastRows.concat(parts, steps=tuple(steps), num_samples=num_samples)


# --- what the baselines take from the train split ----------------------------------------------------------


@dataclass(frozen=True)
class TrainStatistics:
    """What the baselines take from the train split (never from a test split).

    Attributes:
        mean_xy: [H, 2] mean of ``("target", "xy")`` over the valid train rows at each step [m] (0 where no
            row is logged). counts: [H] int64, those rows per step.
        cv_kalman, ca_kalman: the Kalman settings chosen (:data:`CV_KALMAN_GRID`, :data:`CA_KALMAN_GRID`):
            lowest mean displacement error over every logged (row, step) of the split.
        search: ``{"cv_kalman" | "ca_kalman": [(settings dict, mean error [m]), ...]}``.
        split: where they were computed.
    """

    mean_xy: Tensor
    counts: Tensor
    cv_kalman: KalmanSettings = CV_KALMAN
    ca_kalman: KalmanSettings = CA_KALMAN
    search: dict = field(default_factory=dict)
    split: str = "train"

    def to_dict(self) -> dict:
        """Plain values, for JSON."""
        return {
            "split": self.split,
            "train_mean": {
                "rows_per_step_min": int(self.counts.min()),
                "rows_per_step_max": int(self.counts.max()),
            },
            "cv_kalman": {**self.cv_kalman.to_dict(), "chosen_on": self.split},
            "ca_kalman": {**self.ca_kalman.to_dict(), "chosen_on": self.split},
            "search": self.search,
        }


def fit_train_statistics(
    dataset: ClipDataset,
    *,
    dt: float,
    batch_size: int = 256,
    cv_grid: Sequence[KalmanSettings] = CV_KALMAN_GRID,
    ca_grid: Sequence[KalmanSettings] = CA_KALMAN_GRID,
    split: str = "train",
    progress: bool = False,
) -> TrainStatistics:
    """The train split's mean target per step and the Kalman settings of the grids that forecast it best.

    One pass over every window of ``dataset`` (no model), accumulating sums only: the memory does not grow
    with the split. A grid point's score is its mean displacement error over every logged (row, step).

    Args:
        dataset: the train split (a test split must never be given).
        dt: Δt [s].
        batch_size: windows per batch.
        cv_grid, ca_grid: the settings searched (one each: no search).
        split: its name, recorded.
        progress: a tqdm bar.

    Raises:
        ValueError: ``dataset`` has no valid candidate with a logged future step, or a grid is empty.
    """
    if not cv_grid or not ca_grid:
        raise ValueError("the Kalman grids must not be empty")
    H = dataset.horizon
    total, counts = torch.zeros(H, 2, dtype=torch.float64), torch.zeros(H, dtype=torch.int64)
    grids = {"cv_kalman": list(cv_grid), "ca_kalman": list(ca_grid)}
    errors = {name: torch.zeros(len(grid), dtype=torch.float64) for name, grid in grids.items()}
    with torch.no_grad():
        for window in _windows(
            dataset.iterate_windows(batch_size), dataset.num_frames, progress, f"fitting on {split}"
        ):
            rows = window_rows(window)
            logged = rows["future_mask"]  # [P, H]
            total += torch.where(logged.unsqueeze(-1), rows["target_xy"].double(), 0.0).sum(0)
            counts += logged.sum(0)
            for name, grid in grids.items():
                tracks = kalman_tracks(rows["history_xy"], rows["history_mask"], horizon=H, dt=dt, grid=grid)
                error = (tracks - rows["target_xy"]).norm(dim=-1)  # [G, P, H]
                errors[name] += torch.where(logged, error.double(), 0.0).sum((1, 2))
    if int(counts.sum()) == 0:
        raise ValueError(f"the {split} split has no candidate with a logged future: nothing to fit on")
    mean_xy = (total / counts.clamp_min(1).unsqueeze(-1)).float()  # 0 at steps no row reaches
    chosen, search = {}, {}
    for name, grid in grids.items():
        score = errors[name] / counts.sum()
        chosen[name] = grid[int(score.argmin())]
        search[name] = [[settings.to_dict(), float(s)] for settings, s in zip(grid, score, strict=True)]
    return TrainStatistics(
        mean_xy,
        counts,
        cv_kalman=chosen["cv_kalman"],
        ca_kalman=chosen["ca_kalman"],
        search=search,
        split=split,
    )


def _cells(names: Sequence[str], stats: dict) -> dict:
    # {name: {"value", "low", "high", "rows"}} with None for NaN (JSON has no NaN).
    def plain(x: Tensor) -> float | None:
        return None if math.isnan(float(x)) else float(x)

    return {
        name: {
            "value": plain(stats["value"][i]),
            "low": plain(stats["low"][i]),
            "high": plain(stats["high"][i]),
            "rows": int(stats["rows"][i]),
        }
        for i, name in enumerate(names)
    }


# --- scoring ---------------------------------------------------------------------------------------------


def method_tracks(
    rows: ForecastRows, *, dt: float, train: TrainStatistics
) -> Iterator[tuple[str, Tensor, Tensor]]:
    """``(method, xy [P, H, 2], dist [P, H])`` of every method of :data:`METHODS`, one at a time (memory).

    The model's distance is its own ``("pred", "dist")``; a baseline's is the norm of its positions.
    """
    H = rows.horizon
    yield "riskworld", rows.pred_xy, rows.pred_dist
    baselines = {
        "cv": lambda: constant_velocity(rows.xy, rows.velocity, horizon=H, dt=dt),
        "cv_kalman": lambda: kalman_track(
            rows.history_xy, rows.history_mask, horizon=H, dt=dt, settings=train.cv_kalman
        ),
        "ca_kalman": lambda: kalman_track(
            rows.history_xy, rows.history_mask, horizon=H, dt=dt, settings=train.ca_kalman
        ),
        "zero_motion": lambda: zero_motion(rows.xy, horizon=H),
        "train_mean": lambda: mean_track(train.mean_xy, len(rows)),
        "cv_ego_future": lambda: constant_velocity_given_ego_future(
            rows.xy, rows.velocity, rows.ego_speed, rows.ego_action, dt=dt
        ),
    }
    for name, track in baselines.items():
        xy = track()
        yield name, xy, xy.norm(dim=-1)


def metric_names(steps: Sequence[int]) -> list[str]:
    """The per-method metric names: ``ade@k``, ``fde@k`` for each step k, then ``min_dist``.

    Examples:
        >>> metric_names((1, 20))
        ['ade@1', 'fde@1', 'ade@20', 'fde@20', 'min_dist']
    """
    return [f"{kind}@{k}" for k in steps for kind in ("ade", "fde")] + ["min_dist"]


def _method_errors(rows: ForecastRows, xy: Tensor, dist: Tensor, steps: Sequence[int]) -> Tensor:
    # [P, M] in metric_names order
    ade, fde = displacement_errors(xy, rows.target_xy, rows.future_mask, steps)
    interleaved = torch.stack((ade, fde), dim=-1).flatten(-2)  # [P, 2 S]
    min_dist = min_distance_error(dist, rows.target_dist, rows.future_mask)
    return torch.cat((interleaved, min_dist.unsqueeze(-1)), dim=-1)


def _subsets(rows: ForecastRows) -> dict[str, Tensor]:
    subsets = {
        "all": torch.ones(len(rows), dtype=torch.bool),
        "risk_actors": rows.risk_actor,
        "others": ~rows.risk_actor,
    }
    for i, name in enumerate(keys.SCENARIO_TYPES):
        subsets[name] = rows.scenario_type == i
    return subsets


def score_forecasts(
    rows: ForecastRows,
    *,
    steps: Sequence[int],
    dt: float,
    ttr_threshold: float,
    train: TrainStatistics,
    num_clips: int,
    resamples: int = 1000,
    seed: int = 0,
    level: float = BOOTSTRAP_LEVEL,
) -> dict:
    """Every method's forecast errors on the same rows, per subset, with clip-bootstrap intervals.

    Subsets: ``all``, ``risk_actors`` (annotated risk actors of their clip), ``others`` and each scenario
    type. Each cell is ``{"value", "low", "high", "rows"}`` (None where no row counts); every cell of the
    split uses the same resamples, so the model-minus-baseline ``differences`` (:data:`DIFFERENCES`) are
    paired.

    Args:
        rows: :func:`collect_rows`.
        steps: the steps reported (:func:`report_steps`).
        dt: Δt [s]; ttr_threshold: γ_ttr (the model's).
        train: :func:`fit_train_statistics` of the train split.
        num_clips: C, the split's clips (``len(dataset.annotations)``; ``rows.clip`` indexes them).
        resamples, seed, level: the bootstrap.

    Returns:
        ``{"rows", "clips", "subsets": {subset: {"rows", "clips", "methods": {method: {metric: cell}},
        "differences": {"riskworld-" + baseline: {metric: cell}}, "ttr": {...}, "sampled": {...}}}}``.
    """
    names = metric_names(steps)
    errors = {
        name: _method_errors(rows, xy, dist, steps)
        for name, xy, dist in method_tracks(rows, dt=dt, train=train)
    }
    true_ttr = true_time_to_risk(rows.target_curve, rows.future_mask, threshold=ttr_threshold, dt=dt)
    ttr = time_to_risk_errors(rows.pred_ttr, true_ttr, rows.future_mask)
    ttr_values = torch.stack(list(ttr.values()), dim=-1)  # [P, 3]
    sampled_names = [f"{name}@{k}" for name in rows.sampled for k in rows.steps]
    sampled_values = torch.cat(list(rows.sampled.values()), dim=-1) if rows.sampled else None
    weights = bootstrap_weights(num_clips, resamples, seed)
    nan = torch.tensor(math.nan)
    out = {"rows": len(rows), "clips": num_clips, "subsets": {}}
    for subset, keep in _subsets(rows).items():
        inside = keep.unsqueeze(-1)

        def boot(values: Tensor, labels: Sequence[str], inside=inside) -> dict:
            return _cells(
                labels, clip_bootstrap(torch.where(inside, values, nan), rows.clip, weights, level=level)
            )

        cell = {
            "rows": int(keep.sum()),
            "clips": int(rows.clip[keep].unique().numel()),
            "methods": {name: boot(errors[name], names) for name in METHODS},
            "differences": {
                f"riskworld-{base}": boot(errors["riskworld"] - errors[base], names) for base in DIFFERENCES
            },
            "ttr": boot(ttr_values, list(ttr)),
        }
        if sampled_values is not None:
            cell["sampled"] = boot(sampled_values, sampled_names)
        out["subsets"][subset] = cell
    return out


def forecast_split(
    model: torch.nn.Module,
    dataset: ClipDataset,
    train: TrainStatistics,
    *,
    dt: float,
    ttr_threshold: float,
    steps: Sequence[int] | None = None,
    batch_size: int = 256,
    num_samples: int = 0,
    resamples: int = 1000,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """:func:`collect_rows` then :func:`score_forecasts` on one split (``steps``: :func:`report_steps`)."""
    steps = report_steps(dataset.horizon, dt) if steps is None else tuple(steps)
    rows = collect_rows(
        model,
        dataset,
        steps=steps,
        batch_size=batch_size,
        num_samples=num_samples,
        seed=seed,
        progress=progress,
    )
    return score_forecasts(
        rows,
        steps=steps,
        dt=dt,
        ttr_threshold=ttr_threshold,
        train=train,
        num_clips=len(dataset.annotations),
        resamples=resamples,
        seed=seed,
    )


def method_labels(logged_actions: bool) -> dict[str, str]:
    """:data:`METHOD_LABELS`, the model's naming the logged ego actions when it reads them."""
    labels = dict(METHOD_LABELS)
    if logged_actions:
        labels["riskworld"] = "RiskWorld (given the ego's logged actions)"
    return labels
