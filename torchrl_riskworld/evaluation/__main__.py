"""Evaluate a trained RiskWorld checkpoint next to Table 2's baselines, on each test split.

    python -m torchrl_riskworld.evaluation --checkpoint runs/train/best.pt --data DIR --out DIR

Causal per-frame inference (:func:`~torchrl_riskworld.evaluation.predict.predict_clips`) thresholded at
the checkpoint's η (chosen on val); the fitted baselines choose their parameters on train / val. Per
reported split (default ``test test_novel``, a split without clips skipped) it writes
``OUT/{split}/{method}/{type}.json`` in RiskBench's format, ``OUT/{split}/RiskWorld/scores/{type}.json``
and ``OUT/{split}/metrics.json``; ``OUT/metrics.json`` is ``{"splits": {split: {method: metrics}}}``.
An ``OUT`` that is not empty (an earlier evaluation) is refused before anything is read, unless ``--force``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

from torchrl_riskworld.cli import refuse_existing, run_main
from torchrl_riskworld.evaluation.evaluate_args import EvaluateArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint, resolve_features
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.evaluation.baselines import (
    BASELINES,
    default_methods,
    evaluate_methods,
    left_out_note,
)
from torchrl_riskworld.evaluation.clip_scoring import TEST_SPLITS, score
from torchrl_riskworld.evaluation.predict import predict_clips, threshold_predictions
from torchrl_riskworld.evaluation.tables import riskbench_tables
from torchrl_riskworld.modules.quantization import quantize_int8

METHOD = "RiskWorld"


def _riskworld(
    model, cfg, eta: float, features, data, split: str, *, out: Path | None, batch_size: int, progress: bool
) -> dict:
    # RiskWorld's metrics on one split ("all": every clip), its predictions and scores written under `out`.
    dataset = ClipDataset.from_config(
        data, cfg, split=None if split == "all" else split, features=features, progress=progress
    )
    scores = predict_clips(model, dataset, batch_size)
    predictions = threshold_predictions(scores, eta)
    metrics = score(predictions, data)
    metrics["threshold"] = eta
    if out is not None:
        for scenario_type in keys.SCENARIO_TYPES:
            write_json_atomic(out / METHOD / f"{scenario_type}.json", predictions[scenario_type])
            write_json_atomic(out / METHOD / "scores" / f"{scenario_type}.json", scores[scenario_type])
    return metrics


@one_writer("out")
def evaluate_splits(
    checkpoint: str | os.PathLike | None,
    data: str | os.PathLike,
    *,
    splits: Sequence[str] = TEST_SPLITS,
    out: str | os.PathLike | None = None,
    baselines: Sequence[str] = tuple(BASELINES),
    perception: str = "camera",
    batch_size: int = 256,
    features: str | None = "auto",
    progress: bool = False,
    split_dirs: bool = True,
    compile: bool = False,
    int8: bool = False,
) -> dict:
    """RiskWorld (when ``checkpoint`` is given) and the named baselines on each split of ``splits`` with
    clips.

    Args:
        checkpoint: a checkpoint of the training recipe (:mod:`torchrl_riskworld.experiments.train`) (or None:
        baselines only).
        data: the dataset directory (clips and RiskBench metadata).
        splits: splits to report (``"all"``: every clip); those without clips are skipped.
        out: where the predictions and ``metrics.json`` go (None: nothing is written).
        baselines: keys of :data:`~torchrl_riskworld.evaluation.baselines.METHODS` (the fitted ones are
            fitted once, on train / val).
        perception: how the baselines perceive the actors (``"camera"`` or ``"oracle"``).
        batch_size: windows per forward.
        features: feature-cache tag for a model that reads world features; ``"auto"``: the checkpoint's.
        progress: tqdm bar while loading clips.
        split_dirs: write under ``out/{split}/`` and ``out/metrics.json`` as ``{"splits": ...}``; False
            (one split only): directly under ``out``, ``metrics.json`` as ``{method: metrics}``.
        compile: compile the model (:meth:`~torchrl_riskworld.modules.world_model.RiskWorldModel.compile`:
            ``torch.compile``, fullgraph, its dense path); the scores equal the eager ones to float tolerance.
        int8: run an int8 dynamically quantised copy of the model
            (:func:`~torchrl_riskworld.modules.quantization.quantize_int8`; CPU); its scores differ from the
            float model's by the quantisation error (benchmarks/RESULTS.md).

    Returns:
        ``{split: {method: {type: metrics, "all": {"f1": ...}}}}``.

    Raises:
        ValueError: none of ``splits`` has clips
        (:func:`~torchrl_riskworld.evaluation.baselines.evaluate_methods`); both ``compile`` and ``int8``.
    """
    if compile and int8:
        raise ValueError("--compile and --int8 do not go together (a quantised model is not compiled)")
    out = None if out is None else Path(out)
    first = None
    if checkpoint is not None:
        model, cfg, eta = model_from_checkpoint(checkpoint)
        features = resolve_features(checkpoint, cfg, features)
        if int8:
            model = quantize_int8(model)
        if compile:
            model.compile()

        def first(split: str, where: Path | None) -> dict:
            return {
                METHOD: _riskworld(
                    model,
                    cfg,
                    eta,
                    features,
                    data,
                    split,
                    out=where,
                    batch_size=batch_size,
                    progress=progress,
                )
            }

    return evaluate_methods(
        baselines, data, splits, perception=perception, out=out, split_dirs=split_dirs, first=first
    )


def evaluate(checkpoint, data, *, split: str | None = "test", out=None, **kwargs) -> dict:
    """:func:`evaluate_splits` on one split (None: every clip), written directly under ``out``.

    Returns:
        ``{method: {type: metrics, "all": {"f1": ...}}}``.
    """
    split = "all" if split is None else split
    return evaluate_splits(checkpoint, data, splits=[split], out=out, split_dirs=False, **kwargs)[split]


@one_writer()
def run_evaluation(args: EvaluateArgs) -> dict:
    """:func:`evaluate_splits` as ``args`` say, its tables printed; returns its results.

    Raises:
        ValueError: ``batch_size`` below 1. FileExistsError: ``out`` holds results and not ``force``.
    """
    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    refuse_existing(args.out, force=args.force)
    results = evaluate_splits(
        args.checkpoint,
        args.data,
        splits=args.split,
        out=args.out,
        baselines=default_methods() if args.baselines is None else args.baselines,
        perception=args.perception,
        batch_size=args.batch_size,
        features=args.feature_tag(),
        compile=args.compile,
        int8=args.int8,
    )
    print(riskbench_tables(results))
    if args.out is not None:
        print(f"\nmetrics: {Path(args.out) / 'metrics.json'}")
    if args.baselines is None and (note := left_out_note()):
        print(note, file=sys.stderr)
    return results


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_evaluation(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
