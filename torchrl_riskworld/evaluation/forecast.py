"""Forecasting of a trained RiskWorld checkpoint against kinematic baselines, on each test split.

    python -m torchrl_riskworld.evaluation.forecast --checkpoint runs/train/best.pt --data DIR --out DIR

Scores the decoded rollout ``("pred", "xy")`` of every valid candidate of every window against the logged
future (ADE/FDE at the first step and at 1, 2, 3 s, minimum-distance and time-to-risk errors) beside
constant velocity, constant-velocity and constant-acceleration Kalman filters over the observed history,
zero motion, the train split's mean and constant velocity given the ego's logged future, with 95 %
intervals from a bootstrap over whole clips; ``--num-samples S`` adds S sampled rollouts (minADE/minFDE,
miss rate, coverage, NLL). What the baselines fit (the mean, the Kalman noises) comes from ``--train-split``,
never from a test split. Writes ``OUT/forecast.json`` (every number) and ``OUT/forecast.md`` (the tables);
an ``OUT`` that is not empty is refused unless ``--force``. Definitions: docs/metrics.md, "Forecasting".
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

from torchrl_riskworld.cli import refuse_existing, run_main
from torchrl_riskworld.evaluation.forecast_args import ForecastArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import load_checkpoint, model_from_checkpoint, resolve_features
from torchrl_riskworld.data.atomic import write_json_atomic, write_text_atomic
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.clip_format import TEST_SPLITS
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.evaluation.clip_scoring import clip_directories
from torchrl_riskworld.evaluation.forecast_metrics import (
    BOOTSTRAP_LEVEL,
    MISS_THRESHOLD,
    NLL_STD_FLOOR,
    SAMPLE_INTERVAL,
)
from torchrl_riskworld.evaluation.forecasting import (
    METHODS,
    fit_train_statistics,
    forecast_split,
    method_labels,
    report_steps,
)
from torchrl_riskworld.evaluation.tables import forecast_tables

__all__ = ["ForecastArgs", "forecast_checkpoint", "main", "run_forecast"]


def _dataset(data, cfg, split: str, **kwargs) -> ClipDataset:
    return ClipDataset.from_config(data, cfg, split=None if split == "all" else split, **kwargs)


def _has_clips(data, split: str) -> bool:
    # As the other evaluation commands skip a split (clip_scoring.clip_directories: FileNotFoundError without
    # clips at all).
    return next(iter(clip_directories(data, None if split == "all" else split)), None) is not None


def forecast_checkpoint(
    checkpoint: str | os.PathLike,
    data: str | os.PathLike,
    *,
    splits: Sequence[str] = TEST_SPLITS,
    train_split: str = "train",
    perception: str = "camera",
    features: str | None = "auto",
    batch_size: int = 256,
    num_samples: int = 0,
    resamples: int = 1000,
    seed: int = 0,
    progress: bool = False,
) -> dict:
    """The forecasting figures of a checkpoint on each split of ``splits`` that has clips.

    Args:
        checkpoint: a checkpoint of the training recipe.
        data: the dataset directory.
        splits: splits to report (``"all"``: every clip); those without clips are skipped.
        train_split: where the train mean and the Kalman noises are fitted (not a test split).
        perception: how the windows perceive the actors (``"camera"`` or ``"oracle"``); the model and
            every baseline read the same windows.
        features: feature-cache tag for a model that reads world features; ``"auto"``: the checkpoint's.
        batch_size: windows per forward.
        num_samples: sampled rollouts per window (0: none).
        resamples, seed: the clip bootstrap (and the seed of the samples).
        progress: tqdm bars.

    Returns:
        What ``forecast.json`` holds: the settings (config, recipe, horizons, baselines' parameters,
        bootstrap) and ``"splits": {split: score_forecasts(...)}``.

    Raises:
        ValueError: ``train_split`` is a test split or has no clips; no split of ``splits`` has clips; a
            bad option. NonFiniteScoreError: the model decoded NaN or infinity.
    """
    if train_split in TEST_SPLITS or train_split == "all":
        raise ValueError(f"--train-split {train_split!r}: the baselines are never fitted on a test split")
    if batch_size < 1 or num_samples < 0 or resamples < 1:
        raise ValueError(
            f"--batch-size and --bootstrap must be >= 1 and --num-samples >= 0, got {batch_size}, "
            f"{resamples}, {num_samples}"
        )
    reported = [split for split in dict.fromkeys(splits) if _has_clips(data, split)]
    if not reported:
        raise ValueError(f"no clip in the splits {list(splits)} of {data}")
    if not _has_clips(data, train_split):
        raise ValueError(f"no clip in the {train_split!r} split of {data}: the train mean is fitted there")
    model, cfg, _ = model_from_checkpoint(checkpoint)
    stored = load_checkpoint(checkpoint)
    features = resolve_features(checkpoint, cfg, features)
    logged = keys.EGO_FUTURE_ACTION in set(model.in_keys)
    dt, steps = cfg.frame_dt, report_steps(cfg.horizon, cfg.frame_dt)
    train = fit_train_statistics(
        _dataset(data, cfg, train_split, perception=perception, progress=progress),
        dt=dt,
        batch_size=batch_size,
        split=train_split,
        progress=progress,
    )
    scores = {}
    for split in reported:
        dataset = _dataset(data, cfg, split, features=features, perception=perception, progress=progress)
        scores[split] = forecast_split(
            model,
            dataset,
            train,
            dt=dt,
            ttr_threshold=cfg.ttr_threshold,
            steps=steps,
            batch_size=batch_size,
            num_samples=num_samples,
            resamples=resamples,
            seed=seed,
            progress=progress,
        )
        del dataset  # its memory maps go before the next split's are written
    labels = method_labels(logged)
    return {
        "checkpoint": str(checkpoint),
        "data": str(data),
        "config": cfg.to_dict(),
        "recipe": stored["extra"].get("args"),
        "epoch": stored["epoch"],
        "step": stored["step"],
        "action_conditioned": logged,
        "logged_actions": logged,
        "perception": perception,
        "frame_dt": dt,
        "horizon": cfg.horizon,
        "steps": list(steps),
        "seconds": [k * dt for k in steps],
        "methods": [[name, labels[name]] for name in METHODS],
        "num_samples": num_samples,
        "sampled": {
            "miss_threshold": MISS_THRESHOLD,
            "interval": SAMPLE_INTERVAL,
            "nll_std_floor": NLL_STD_FLOOR,
        },
        "bootstrap": {"resamples": resamples, "seed": seed, "level": BOOTSTRAP_LEVEL, "unit": "clip"},
        "baselines": train.to_dict(),
        "splits": scores,
    }


@one_writer()
def run_forecast(args: ForecastArgs) -> dict:
    """:func:`forecast_checkpoint` as ``args`` say: writes ``forecast.json`` and ``forecast.md``, prints the
    tables.

    Raises:
        FileExistsError: ``out`` holds results and not ``force`` (before anything is read).
        FileNotFoundError: no such checkpoint. ValueError: see :func:`forecast_checkpoint`.
    """
    refuse_existing(args.out, force=args.force)
    args.check_checkpoint()
    result = forecast_checkpoint(
        args.checkpoint,
        args.data,
        splits=args.split,
        train_split=args.train_split,
        perception=args.perception,
        features=args.feature_tag(),
        batch_size=args.batch_size,
        num_samples=args.num_samples,
        resamples=args.bootstrap,
        seed=args.seed,
        progress=args.progress,
    )
    tables = forecast_tables(result)
    out = Path(args.out)
    write_json_atomic(out / "forecast.json", result)
    write_text_atomic(out / "forecast.md", f"# Forecasting\n\nCheckpoint `{args.checkpoint}`.\n\n{tables}\n")
    print(tables)
    print(f"\nforecast: {out / 'forecast.json'}")
    return result


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_forecast(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
