"""Train and evaluate the paper's Table 3 ablations, every variant with the same settings.

    python examples/ablations.py --data runs/demo/data --out runs/ablations --preset tiny --epochs 3
    # a subset
    python examples/ablations.py --data DIR --out runs/ablations --variants full deterministic_gru
    python examples/ablations.py ...                                  # rerun: finished variants are skipped

Each variant (a key of ``torchrl_riskworld.ABLATIONS``) is trained by
:func:`torchrl_riskworld.experiments.train_riskworld` with ``ablation=NAME`` and the same data, preset,
epochs,
batch size, steps per epoch, features and seed, into ``OUT/NAME/train``; its best checkpoint (by
validation F1, with the η chosen on validation) is evaluated on the test split by
:func:`torchrl_riskworld.evaluation.__main__.evaluate` (no baselines) into ``OUT/NAME/eval``.
Writes ``OUT/ablations.json`` (``{"settings", "variants": {name: metrics}, "skipped": {name: reason}}``)
and ``OUT/table3.md`` (the paper's Table 3 layout: I, C, O F1, N FA, All F1). ``--split test_novel``
into the same OUT evaluates the same trained variants on the held-out behaviours, into
``OUT/NAME/eval_test_novel``, ``OUT/ablations_test_novel.json`` and ``OUT/table3_test_novel.md``.

Resumable: a variant whose evaluation exists for a finished training is skipped; an interrupted
training continues from its ``last.pt``. Rerunning into the same OUT with other settings is refused.
Without world features (``--features none``, the default; generated sets have no rendered frames) the
variants *w/o world features* and *w/o object visual token* have exactly the full model's config:
they build the same model and are not trained again, but listed as such (:func:`effective_config`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_riskworld import ABLATIONS
from torchrl_riskworld.checkpoint import load_checkpoint
from torchrl_riskworld.cli import dataclass_parser, run_main
from torchrl_riskworld.data import TEST_SPLITS, one_writer, write_json_atomic, write_text_atomic
from torchrl_riskworld.evaluation.__main__ import METHOD, evaluate
from torchrl_riskworld.experiments import (
    ABLATION_LABELS,
    TrainArgs,
    ablation_table,
    make_config,
    train_riskworld,
)


@dataclass
class Args:
    data: str = field(metadata={"help": "dataset directory (clips/, split.json, metadata); required"})
    out: str = field(
        default="runs/ablations",
        metadata={"help": "output: OUT/NAME/{train,eval}, ablations.json, table3.md"},
    )
    preset: str = field(
        default="tiny", metadata={"help": "config preset of every variant", "choices": ("paper", "tiny")}
    )
    epochs: int | None = field(
        default=None, metadata={"help": "epochs of every variant (default: the preset's)"}
    )
    horizon: int | None = field(
        default=None, metadata={"help": "rollout length H of every variant (default: the preset's)"}
    )
    batch_size: int | None = field(
        default=None, metadata={"help": "windows per step (default: the preset's)"}
    )
    steps_per_epoch: int | None = field(
        default=None, metadata={"help": "steps per epoch (default: train frames / batch)"}
    )
    features: str = field(
        default="none", metadata={"help": "feature-cache tag, or 'none' (no world features)"}
    )
    variants: list[str] = field(
        default_factory=lambda: list(ABLATIONS),
        metadata={
            "help": "variants to run (keys of torchrl_riskworld.ABLATIONS)",
            "choices": tuple(ABLATIONS),
            "nargs": "+",
        },
    )
    seed: int = field(default=0, metadata={"help": "seed of every variant"})
    split: str = field(
        default="test",
        metadata={
            "help": "split evaluated (another split into the same OUT reuses the trained variants)",
            "choices": ("val", *TEST_SPLITS),
        },
    )
    eval_batch_size: int = field(default=256, metadata={"help": "windows per forward in evaluation"})
    progress: bool = field(default=True, metadata={"help": "tqdm progress bars"})


def parse_args(argv: list[str] | None = None) -> Args:
    parser = dataclass_parser(Args, prog="ablations.py", description=__doc__)
    return Args(**vars(parser.parse_args(argv)))


def train_args(args: Args, name: str) -> TrainArgs:
    """The training options of one variant: the shared settings plus ``ablation=NAME``."""
    return TrainArgs(
        data=args.data,
        out=str(Path(args.out) / name / "train"),
        preset=args.preset,
        ablation=name,
        features=args.features,
        seed=args.seed,
        progress=args.progress,
        epochs=args.epochs,
        horizon=args.horizon,
        batch_size=args.batch_size,
        steps_per_epoch=args.steps_per_epoch,
    )


def settings(args: Args) -> dict:
    """What every variant shares; a rerun into the same OUT must have the same."""
    shared = dataclasses.asdict(args)
    for name in ("variants", "out", "progress", "eval_batch_size", "split"):
        shared.pop(name)
    if shared["horizon"] is None:  # as before the option existed
        shared.pop("horizon")
    return shared


def split_suffix(split: str) -> str:
    """Where a split's evaluations go: ``eval``, ``ablations.json``, ``table3.md`` for test, ``..._{split}``
    else."""
    return "" if split == "test" else f"_{split}"


def effective_config(cfg):
    """The config with switches that change nothing made equal: without world features there is no
    object visual token to drop (``make_riskworld`` reads it only with world features)."""
    return cfg if cfg.use_world_features else cfg.replace(use_object_visual_token=False)


def run_variant(args: Args, name: str) -> dict:
    """Train (or resume, or skip when finished) and evaluate one variant; returns its test metrics."""
    options = train_args(args, name)
    epochs = make_config(options).epochs
    run = Path(args.out) / name
    eval_dir = run / f"eval{split_suffix(args.split)}"
    last, best, metrics_path = run / "train" / "last.pt", run / "train" / "best.pt", eval_dir / "metrics.json"
    trained = last.is_file() and best.is_file() and load_checkpoint(last)["epoch"] >= epochs
    if trained and metrics_path.is_file():
        print(f"{name}: finished before, skipped")
        return json.loads(metrics_path.read_text())[METHOD]
    if not trained:
        train_riskworld(dataclasses.replace(options, resume=last.is_file()))
    results = evaluate(
        best,
        args.data,
        split=args.split,
        out=eval_dir,
        baselines=(),
        batch_size=args.eval_batch_size,
        progress=args.progress,
    )
    return results[METHOD]


def main(argv: list[str] | None = None) -> Path:
    """:func:`run_ablations` on the command line's options."""
    return run_ablations(parse_args(argv))


@one_writer()
def run_ablations(args: Args) -> Path:
    """Run the variants; returns the path of ``ablations.json``."""
    out = Path(args.out)
    summary_path = out / f"ablations{split_suffix(args.split)}.json"
    summary = {"settings": settings(args), "variants": {}, "skipped": {}}
    if summary_path.is_file():
        previous = json.loads(summary_path.read_text())
        if previous["settings"] != summary["settings"]:
            raise ValueError(
                f"{summary_path} was written with other settings {previous['settings']}; use another --out"
            )
        summary["variants"] = previous["variants"]
    # Variants whose model equals an earlier one's (visual switches without world features) run once.
    configs: dict[str, object] = {}
    # The full model first, so that a variant equal to it is the one skipped, whatever the order given.
    for name in sorted(args.variants, key=lambda variant: variant != "full"):
        cfg = effective_config(make_config(train_args(args, name)))
        same = next((other for other, c in configs.items() if c == cfg), None)
        if same is not None:
            summary["skipped"][name] = (
                f"same config as {ABLATION_LABELS[same]} with --features {args.features}"
            )
            summary["variants"].pop(name, None)
            continue
        configs[name] = cfg
        summary["variants"][name] = run_variant(args, name)
        write_json_atomic(summary_path, summary)  # after every variant: an interruption loses nothing
    write_json_atomic(summary_path, summary)
    table = ablation_table(summary["variants"], summary["skipped"])
    write_text_atomic(out / f"table3{split_suffix(args.split)}.md", table + "\n")
    print(table)
    return summary_path


if __name__ == "__main__":
    print(run_main(main))
