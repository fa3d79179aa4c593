"""The main job end to end on a small default: generate a RiskBench-like set, train briefly, evaluate,
print the table.

    python -m torchrl_riskworld.experiments demo --out runs/demo [--clips-per-type 12] [--max-steps 600]

Generates the set (resumable: rerun to complete an interrupted run), trains RiskWorld's tiny preset
without world features with :func:`~torchrl_riskworld.experiments.train.train_riskworld` into
``OUT/train`` for a fixed budget of optimiser steps (``--max-steps``, split over ``--epochs``: the time it
takes does not grow with the dataset, and training prints its pace after its first steps), then evaluates
RiskWorld (the checkpoint best on validation, at its validation threshold η) and the rule-based baselines
on the map-held-out test split. Writes the predictions under ``OUT/eval`` and ``OUT/metrics.json`` as
``{method: {type: {...}, "all": {"f1": ...}}}`` ("RiskWorld" is one of the methods). A rerun into an OUT
whose ``train`` holds a checkpoint is refused before anything runs, unless ``--overwrite`` (train afresh
and replace the evaluation).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.experiments.demo_args import DemoArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.generate import generate, stats
from torchrl_riskworld.evaluation.__main__ import evaluate
from torchrl_riskworld.evaluation.tables import riskbench_table
from torchrl_riskworld.experiments.train import TrainArgs, check_out, train_riskworld


def run_demo(args: DemoArgs) -> dict:
    """Generate, train, evaluate as ``args`` say; returns the metrics written to ``OUT/metrics.json``.

    Raises:
        ValueError: a count below 1. FileExistsError: ``OUT/train`` holds a run and not ``overwrite``.
    """
    counts = ("clips_per_type", "workers", "max_steps", "epochs", "steps_per_epoch", "threads")
    for name in counts:  # before generating anything
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    out = Path(args.out)
    data = out / "data"
    check_out(out / "train", resume=False, overwrite=args.overwrite)
    print(f"1/3 generating {args.clips_per_type} clips per type in {data} ...")
    generate(
        data, args.clips_per_type, args.seed, workers=args.workers, render=args.render, progress=args.progress
    )
    print(stats(data))
    steps_per_epoch = args.steps_per_epoch or math.ceil(args.max_steps / args.epochs)
    steps = min(args.max_steps, args.epochs * steps_per_epoch)
    print(f"\n2/3 training RiskWorld (tiny preset, {steps} optimiser steps) in {out / 'train'} ...")
    checkpoint = train_riskworld(
        TrainArgs(
            data=str(data),
            out=str(out / "train"),
            preset="tiny",
            epochs=args.epochs,
            steps_per_epoch=steps_per_epoch,
            max_steps=args.max_steps,
            threads=args.threads,
            seed=args.seed,
            progress=args.progress,
            overwrite=args.overwrite,
        )
    )
    print("\n3/3 evaluating RiskWorld and the baselines on the map-held-out test split ...")
    results = evaluate(checkpoint, data, split="test", out=out / "eval")
    write_json_atomic(out / "metrics.json", results)
    print(
        f"\nRiskWorld here is the tiny preset briefly trained ({steps} optimiser steps of batch 8 on "
        f"{args.clips_per_type} clips per type): its row shows the pipeline end to end, not what the recipe "
        "reaches (docs/results/world_model.md)."
    )
    print(riskbench_table(results))
    print(f"\nmetrics: {out / 'metrics.json'}")
    return results


def main(argv: list[str] | None = None) -> int:
    """``run_demo`` on the command line's options."""
    run_demo(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
