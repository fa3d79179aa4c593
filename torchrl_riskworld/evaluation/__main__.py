"""Evaluate a trained RiskWorld checkpoint next to RiskBench's baselines.

    python -m torchrl_riskworld.evaluation --checkpoint runs/train/best.pt --data DIR --split test --out DIR

Causal per-frame inference (:func:`~torchrl_riskworld.evaluation.predict.predict_clips`) over
every frame of every clip of the split, thresholded at the checkpoint's η (chosen on
validation). Writes ``OUT/RiskWorld/{type}.json`` and ``OUT/{baseline}/{type}.json`` in
RiskBench's format, ``OUT/RiskWorld/scores/{type}.json`` (the raw scores), ``OUT/metrics.json``
as ``{method: {type: {...}, "all": {"f1": ...}}}``, and prints a table like the paper's Table 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint, resolve_features
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip import SPLITS
from torchrl_riskworld.data.clips import ClipDataset
from torchrl_riskworld.evaluation.baselines import BASELINES, predict, score
from torchrl_riskworld.evaluation.predict import predict_clips, threshold_predictions
from torchrl_riskworld.evaluation.report import riskbench_table

METHOD = "RiskWorld"




def evaluate(
    checkpoint: str | os.PathLike | None,
    data: str | os.PathLike,
    *,
    split: str | None = "test",
    out: str | os.PathLike | None = None,
    baselines: list[str] | tuple[str, ...] = tuple(BASELINES),
    batch_size: int = 256,
    features: str | None = "auto",
    progress: bool = False,
) -> dict:
    """RiskWorld (when ``checkpoint`` is given) and the named baselines on one split, scored like RiskBench.

    Args:
        checkpoint: a checkpoint of ``examples/train_riskworld.py`` (or None: baselines only).
        data: the dataset directory (clips and RiskBench metadata).
        split: ``"train"``, ``"val"``, ``"test"`` or None (every clip).
        out: where the predictions and ``metrics.json`` go (None: nothing is written).
        baselines: keys of :data:`~torchrl_riskworld.evaluation.baselines.BASELINES`.
        batch_size: windows per forward.
        features: feature-cache tag for a model that reads world features; ``"auto"``: the
            one the checkpoint was trained with.
        progress: tqdm bar while loading clips.

    Returns:
        ``{method: {type: metrics, "all": {"f1": ...}}}``.
    """
    results: dict = {}
    out = None if out is None else Path(out)
    if checkpoint is not None:
        model, cfg, eta = model_from_checkpoint(checkpoint)
        features = resolve_features(checkpoint, cfg, features)
        dataset = ClipDataset.from_config(data, cfg, split=split, features=features, progress=progress)
        scores = predict_clips(model, dataset, batch_size)
        predictions = threshold_predictions(scores, eta)
        results[METHOD] = score(predictions, data)
        results[METHOD]["threshold"] = eta
        if out is not None:
            for scenario_type in keys.SCENARIO_TYPES:
                write_json_atomic(out / METHOD / f"{scenario_type}.json", predictions[scenario_type])
                write_json_atomic(out / METHOD / "scores" / f"{scenario_type}.json", scores[scenario_type])
    for name in baselines:
        baseline = BASELINES[name]
        predictions = predict(baseline, data, split)
        results[baseline.name] = score(predictions, data)
        if out is not None:
            for scenario_type, scenarios in predictions.items():
                write_json_atomic(out / name / f"{scenario_type}.json", scenarios)
    if out is not None:
        write_json_atomic(out / "metrics.json", results)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m torchrl_riskworld.evaluation", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--checkpoint", type=Path, required=True, help="checkpoint (best.pt) of the training script")
    parser.add_argument("--data", type=Path, required=True, help="dataset directory (clips/ and metadata)")
    parser.add_argument("--split", default="test", choices=[*SPLITS, "all"], help="default: test")
    parser.add_argument("--out", type=Path, default=None, help="write predictions and metrics.json here")
    parser.add_argument("--baselines", nargs="*", default=list(BASELINES), choices=list(BASELINES),
                        help="baselines evaluated next to RiskWorld (default: all; none: --baselines)")  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=256, help="windows per forward (default 256)")
    parser.add_argument("--features", default="auto",
                        help="feature-cache tag ('auto': the checkpoint's; 'none': no features)")  # fmt: skip
    args = parser.parse_args(argv)
    features = None if args.features == "none" else args.features
    results = evaluate(args.checkpoint, args.data, split=None if args.split == "all" else args.split, out=args.out,
                       baselines=args.baselines, batch_size=args.batch_size, features=features)  # fmt: skip
    print(riskbench_table(results))
    if args.out is not None:
        print(f"\nmetrics: {args.out / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
