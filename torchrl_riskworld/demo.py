"""The main job end to end on a small default: generate a RiskBench-like set, train, evaluate, print the table.

    python -m torchrl_riskworld.demo --out runs/demo [--seed 0] [--clips-per-type 12] [--epochs 5]

Generates the set (resumable: rerun to complete an interrupted run), trains RiskWorld's tiny
preset without world features with :func:`torchrl_riskworld.training.main` (the recipe of
``examples/train_riskworld.py``) into ``OUT/train``, then evaluates RiskWorld (the
checkpoint best on validation, at its validation threshold η) and the rule-based baselines on
the map-held-out test split. Writes the predictions under ``OUT/eval`` and ``OUT/metrics.json``
as ``{method: {type: {...}, "all": {"f1": ...}}}`` ("RiskWorld" is one of the methods). A rerun into an
OUT whose ``train`` holds a checkpoint is refused before anything runs, unless ``--overwrite`` (train
afresh and replace the evaluation).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from torchrl_riskworld import training
from torchrl_riskworld.cli import add_verbose_flag, run_main
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.generate import generate, stats
from torchrl_riskworld.evaluation.__main__ import evaluate
from torchrl_riskworld.evaluation.report import riskbench_table


def train(data: Path, out: Path, *, epochs: int, steps_per_epoch: int | None, seed: int, progress: bool,
          overwrite: bool = False) -> Path:  # fmt: skip
    """Train the tiny preset (``overwrite``: replacing a run in ``out``); returns the best checkpoint's path."""
    argv = ["--data", str(data), "--out", str(out), "--preset", "tiny", "--epochs", str(epochs), "--seed", str(seed),
            "--progress" if progress else "--no-progress", *(["--overwrite"] if overwrite else [])]  # fmt: skip
    if steps_per_epoch is not None:
        argv += ["--steps-per-epoch", str(steps_per_epoch)]
    return training.main(argv)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m torchrl_riskworld.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory (default runs/demo)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--clips-per-type", type=int, default=12, help="clips per scenario type (default 12)")
    parser.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1), help="generation workers")
    parser.add_argument("--render", action=argparse.BooleanOptionalAction, default=False,
                        help="also store RGB frames (default: off; the baselines do not read them)")  # fmt: skip
    parser.add_argument("--epochs", type=int, default=5, help="training epochs of the tiny preset (default 5)")
    parser.add_argument("--steps-per-epoch", type=int, default=None,
                        help="optimiser steps per epoch (default: train frames / batch size)")  # fmt: skip
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="progress bars")
    add_verbose_flag(parser)
    parser.add_argument("--overwrite", action="store_true",
                        help="train afresh over an earlier demo's OUT/train (refused without it)")  # fmt: skip
    args = parser.parse_args(argv)
    for name in ("clips_per_type", "workers", "epochs", "steps_per_epoch"):  # before generating anything
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    data = args.out / "data"
    training.check_out(args.out / "train", resume=False, overwrite=args.overwrite)
    print(f"1/3 generating {args.clips_per_type} clips per type in {data} ...")
    generate(data, args.clips_per_type, args.seed, workers=args.workers, render=args.render)
    print(stats(data))
    print(f"\n2/3 training RiskWorld (tiny preset, {args.epochs} epochs) in {args.out / 'train'} ...")
    checkpoint = train(data, args.out / "train", epochs=args.epochs, steps_per_epoch=args.steps_per_epoch,
                       seed=args.seed, progress=args.progress, overwrite=args.overwrite)  # fmt: skip
    print("\n3/3 evaluating RiskWorld and the baselines on the map-held-out test split ...")
    results = evaluate(checkpoint, data, split="test", out=args.out / "eval")
    write_json_atomic(args.out / "metrics.json", results)
    print(riskbench_table(results))
    print(f"\nmetrics: {args.out / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
