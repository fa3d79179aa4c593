"""Learning curves of the world model: val forecasting error (FDE) and val All-F1 against optimiser steps.

    python examples/learning_curve.py --data DATA --out runs/curve --epochs 12 --steps-per-epoch 200
    python examples/learning_curve.py --data DATA --out runs/paper_curve --preset paper --lr 1e-4

1. Train: the recipe (``experiments.train``) with every epoch's checkpoint kept (``--keep-epochs``); an
   "epoch" is ``--steps-per-epoch`` optimiser steps, so the curve has one point per that many steps.
2. Score every ``epoch{E}.pt`` on the ``--split`` windows (validation: the curve chooses a recipe, so it
   never reads a test split): ADE/FDE of the decoded relative position at the first step and at 1, 2 and
   3 s (``evaluation.forecasting``, the same rows and rules as ``python -m torchrl_riskworld.evaluation.
   forecast``), constant velocity's on the same rows beside it, and the val All-F1 the recipe measured
   for that epoch (pooled micro-F1 at the η chosen on val, stored in the checkpoint).
3. Write ``OUT/curve.json`` and ``OUT/curve.md`` (one row per epoch) and, with matplotlib, ``OUT/curve.png``.

Where the curve flattens is where more steps stop paying; where FDE goes below constant velocity is how many
steps the rollout needs to carry the future (docs/world_model.md, "The training recipe").
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.checkpoint import load_checkpoint, model_from_checkpoint
from torchrl_riskworld.cli import option, parse_dataclass, refuse_existing, run_main
from torchrl_riskworld.data import ClipDataset, one_writer, write_json_atomic, write_text_atomic
from torchrl_riskworld.evaluation import fit_train_statistics, forecast_split, report_steps
from torchrl_riskworld.experiments import TrainArgs, train_riskworld


@dataclass(kw_only=True)
class Args:
    """Learning-curve options; the training ones are the recipe's (``experiments.train``)."""

    data: str = option(help="dataset directory (train, val splits)")
    out: str = option(help="output directory: train/ (checkpoints), curve.json, curve.md, curve.png")
    preset: str = option("tiny", "config preset", choices=("tiny", "paper"))
    position_decoding: str | None = option(
        None, "'absolute' or 'kinematic' (default: the preset's)", choices=("absolute", "kinematic")
    )
    horizon: int = option(60, "rollout steps H (60 = 3 s)")
    epochs: int = option(12, "points of the curve (epochs of --steps-per-epoch steps)")
    steps_per_epoch: int = option(200, "optimiser steps between two points")
    batch_size: int = option(64, "windows per step")
    lr: float | None = option(None, "learning rate (default: the preset's)")
    lr_schedule: str | None = option(
        None, "'constant' or 'cosine' (default: the preset's)", choices=("constant", "cosine")
    )
    seed: int = option(0, "training seed")
    split: str = option("val", "split the curve is scored on (never a test split)", choices=("val", "train"))
    threads: int | None = option(None, "torch intra-op threads while training")
    force: bool = option(False, "write into an OUT that holds results (its train/ run is replaced)")
    progress: bool = option(True, "progress bars")


def train(args: Args) -> Path:
    """The recipe's run, every epoch kept; returns its directory."""
    run = Path(args.out) / "train"
    train_riskworld(
        TrainArgs(
            data=args.data,
            out=str(run),
            preset=args.preset,
            position_decoding=args.position_decoding,
            horizon=args.horizon,
            epochs=args.epochs,
            steps_per_epoch=args.steps_per_epoch,
            batch_size=args.batch_size,
            lr=args.lr,
            lr_schedule=args.lr_schedule,
            seed=args.seed,
            threads=args.threads,
            keep_epochs=True,
            overwrite=args.force,
            logger="",
            progress=args.progress,
        )
    )
    return run


def score_epochs(args: Args, run: Path) -> list[dict]:
    """One point per kept epoch: steps, val All-F1, and the model's and constant velocity's ADE/FDE."""
    epochs = sorted(run.glob("epoch*.pt"), key=lambda p: int(p.stem[len("epoch") :]))
    _, cfg, _ = model_from_checkpoint(epochs[0])
    dt, steps = cfg.frame_dt, report_steps(cfg.horizon, cfg.frame_dt)
    # the baselines' train statistics do not depend on the model: fitted once
    show = args.progress
    train_set = ClipDataset.from_config(args.data, cfg, split="train", progress=show)
    train = fit_train_statistics(train_set, dt=dt, split="train", progress=show)
    dataset = ClipDataset.from_config(args.data, cfg, split=args.split, progress=show)
    points = []
    for path in epochs:
        model, _, _ = model_from_checkpoint(path)
        stored = load_checkpoint(path)
        subsets = forecast_split(
            model, dataset, train, dt=dt, ttr_threshold=cfg.ttr_threshold, steps=steps, progress=show
        )
        methods = subsets["subsets"]["all"]["methods"]
        point = {"epoch": stored["epoch"], "step": stored["step"], "val_f1": stored["extra"]["val"]["val_f1"]}
        for name in ("riskworld", "cv"):
            point[name] = {metric: cell["value"] for metric, cell in methods[name].items()}
        points.append(point)
    return points


def curve_table(points: list[dict]) -> str:
    """The curve as a markdown table: one row per epoch."""
    metrics = [m for m in points[0]["riskworld"] if m.startswith("fde@") or m == "min_dist"]
    head = ["epoch", "steps", "val All-F1", *(f"{m} (CV)" for m in metrics)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in points:
        cells = [f"{p['riskworld'][m]:.2f} ({p['cv'][m]:.2f})" for m in metrics]
        lines.append(f"| {p['epoch']} | {p['step']} | {100 * p['val_f1']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(points: list[dict], path: Path) -> bool:
    """FDE (model solid, constant velocity dashed) and All-F1 against steps; False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    steps = [p["step"] for p in points]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for metric in (m for m in points[0]["riskworld"] if m.startswith("fde@") and m != "fde@1"):
        line = left.plot(steps, [p["riskworld"][metric] for p in points], label=f"RiskWorld {metric}")[0]
        left.plot(
            steps, [p["cv"][metric] for p in points], "--", color=line.get_color(), label=f"CV {metric}"
        )
    left.set(xlabel="optimiser steps", ylabel="FDE [m]", title="val forecasting error")
    left.legend(fontsize=7)
    right.plot(steps, [100 * p["val_f1"] for p in points])
    right.set(xlabel="optimiser steps", ylabel="All-F1 [%]", title="val All-F1")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


@one_writer()
def run_learning_curve(args: Args) -> list[dict]:
    """Train, score every epoch, write the curve; returns its points."""
    if args.split not in ("val", "train"):
        raise ValueError(f"--split must be val or train (a curve chooses a recipe), got {args.split!r}")
    refuse_existing(args.out, force=args.force)
    points = score_epochs(args, train(args))
    out = Path(args.out)
    table = curve_table(points)
    recipe = {k: v for k, v in dataclasses.asdict(args).items() if k not in ("out", "force", "progress")}
    write_json_atomic(out / "curve.json", {"args": recipe, "points": points})
    write_text_atomic(out / "curve.md", f"# Learning curve ({args.split})\n\n`{recipe}`\n\n{table}\n")
    plot(points, out / "curve.png")
    print(table)
    return points


def main(argv: list[str] | None = None) -> int:
    run_learning_curve(
        parse_dataclass(Args, argv, prog="python examples/learning_curve.py", description=__doc__)
    )
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
