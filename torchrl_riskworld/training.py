"""The RiskWorld training recipe (the paper's), as a library function; ``examples/train_riskworld.py`` runs it.

    python examples/train_riskworld.py --data runs/demo/data --out runs/tiny --preset tiny  # ~1 min on CPU

Every field of :class:`TrainArgs` is a flag (``--batch-size 32``, ``--no-progress``, ...; see
``--help``). Recipe (DESIGN §2): AdamW (lr 1e-4, batch 64, 10 epochs for the paper preset),
auxiliary future losses warmed up linearly over ``aux_warmup_epochs`` epochs with
``loss.set_aux_scale(RiskWorldLoss.warmup_scale(step, warmup_steps))``. Windows are sampled from
split ``train``; after every epoch the model is validated on split ``val``: the threshold η that
maximises the micro-F1 pooled over the four scenario types is chosen on val, and the val loss
is logged. ``OUT/last.pt`` is written every epoch, ``OUT/best.pt`` whenever the val F1 improves;
both store the config, η, the dataset hash and the RNG states (``docs/training.md``). Logs go to
a TorchRL logger (CSV by default) under ``OUT/logs``. Evaluate a checkpoint with
``python -m torchrl_riskworld.evaluation --checkpoint OUT/best.pt --data DIR --split test --out DIR``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_riskworld import ABLATIONS, RiskWorldConfig, RiskWorldLoss, make_riskworld
from torchrl_riskworld.checkpoint import dataset_hash, load_checkpoint, save_checkpoint
from torchrl_riskworld.data.clips import ClipDataset
from torchrl_riskworld.evaluation.predict import choose_threshold, predict_clips


def _arg(default, help: str, **kwargs):
    return field(default=default, metadata={"help": help, **kwargs})


@dataclass
class TrainArgs:
    """Training options; every field is a command-line flag (``--field-name``)."""

    data: str = _arg("runs/demo/data", "dataset directory (clips/, split.json, metadata)")
    out: str = _arg("runs/train", "output directory: last.pt, best.pt, logs/")
    preset: str = _arg("paper", "config preset: 'paper' (the paper's sizes) or 'tiny' (seconds on a CPU)",
                       choices=("paper", "tiny"))  # fmt: skip
    ablation: str = _arg("full", "the paper's Table 3 variant to train (a key of torchrl_riskworld.ABLATIONS)",
                         choices=tuple(ABLATIONS))  # fmt: skip
    features: str = _arg("none", "feature-cache tag to read, or 'none' (no world features: use_world_features=False)")
    epochs: int | None = _arg(None, "epochs (default: the preset's, 10 for paper)")
    batch_size: int | None = _arg(None, "windows per step (default: the preset's, 64 for paper)")
    lr: float | None = _arg(None, "AdamW learning rate (default: the preset's, 1e-4)")
    weight_decay: float | None = _arg(None, "AdamW weight decay (default: the preset's)")
    steps_per_epoch: int | None = _arg(None, "optimiser steps per epoch (default: train frames / batch size)")
    eval_batch_size: int = _arg(256, "windows per forward during validation")
    grad_clip: float = _arg(10.0, "max gradient norm (0: no clipping)")
    seed: int = _arg(0, "seed of torch, Python and the window sampler")
    resume: bool = _arg(False, "continue from OUT/last.pt (same epoch, step, optimiser and RNG state)")
    logger: str = _arg("csv", "TorchRL logger type: csv, tensorboard, wandb, mlflow or '' (none)")
    exp_name: str = _arg("riskworld", "experiment name of the logger")
    progress: bool = _arg(True, "show tqdm progress bars")


def parse_args(argv: list[str] | None = None) -> TrainArgs:
    """A :class:`TrainArgs` from command-line flags built from its fields."""
    parser = argparse.ArgumentParser(prog="train_riskworld.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    for f in dataclasses.fields(TrainArgs):
        flag = "--" + f.name.replace("_", "-")
        meta = dict(f.metadata)
        help_text = f"{meta.pop('help')} (default: {f.default!r})"
        if f.type in ("bool",):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=help_text)
            continue
        kind = {"str": str, "int": int, "float": float, "int | None": int, "float | None": float}[f.type]
        parser.add_argument(flag, type=kind, default=f.default, help=help_text, **meta)
    return TrainArgs(**vars(parser.parse_args(argv)))


def make_config(args: TrainArgs) -> RiskWorldConfig:
    cfg = RiskWorldConfig.tiny() if args.preset == "tiny" else RiskWorldConfig.paper()
    cfg = cfg.ablate(args.ablation)
    overrides = {name: getattr(args, name) for name in ("epochs", "batch_size", "lr", "weight_decay")
                 if getattr(args, name) is not None}  # fmt: skip
    if args.features == "none":
        overrides["use_world_features"] = False
    return cfg.replace(**overrides)


def _seed(seed: int) -> None:
    random.seed(seed)
    torch.manual_seed(seed)


@torch.no_grad()
def validate(model, loss_module, dataset: ClipDataset, data_dir: Path, batch_size: int) -> dict[str, float]:
    """Val loss (mean over windows) and the pooled micro-F1 at the η chosen on the same split."""
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    for window in dataset.iterate_windows(batch_size):
        losses = loss_module(window)
        value = sum(v for k, v in losses.items() if k.startswith("loss_"))
        total += float(value) * window.batch_size[0]
        count += window.batch_size[0]
    scores = predict_clips(model, dataset, batch_size)
    eta, f1 = choose_threshold(scores, data_dir)
    model.train(was_training)
    return {"val_loss": total / max(count, 1), "val_f1": f1, "val_threshold": eta}


def main(argv: list[str] | None = None) -> Path:
    """Train; returns the path of the best checkpoint (``OUT/best.pt``)."""
    from torchrl.record.loggers import get_logger
    from tqdm import tqdm

    args = parse_args(argv)
    data_dir, out = Path(args.data), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = make_config(args)
    _seed(args.seed)
    features = None if args.features == "none" else args.features
    train = ClipDataset.from_config(data_dir, cfg, split="train", seed=args.seed, features=features,
                                    progress=args.progress)  # fmt: skip
    val = ClipDataset.from_config(data_dir, cfg, split="val", features=features, progress=args.progress)
    data_hash = dataset_hash(data_dir)

    model = make_riskworld(cfg)
    loss_module = RiskWorldLoss.from_config(model, cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = args.steps_per_epoch or max(1, math.ceil(train.num_frames / cfg.batch_size))
    warmup_steps = round(cfg.aux_warmup_epochs * steps_per_epoch)

    epoch, step, best_f1, best_threshold = 0, 0, None, cfg.threshold
    last_path, best_path = out / "last.pt", out / "best.pt"
    if args.resume:
        state = load_checkpoint(last_path)
        if state["data_hash"] != data_hash:
            raise ValueError(f"{last_path} was trained on another dataset (hash {state['data_hash']} != {data_hash})")
        if RiskWorldConfig.from_dict(state["config"]) != cfg.replace(epochs=state["config"]["epochs"]):
            raise ValueError(f"{last_path} has another config than the one asked for")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        epoch, step = state["epoch"], state["step"]
        best_f1, extra = state["best_metric"], state["extra"]
        best_threshold = extra.get("best_threshold", state["threshold"])
        torch.set_rng_state(extra["torch_rng"])
        random.setstate(_py_state(extra["python_rng"]))
        train.sampler.generator.set_state(extra["sampler_rng"])
        print(f"resuming from {last_path}: epoch {epoch}, step {step}")

    logger = get_logger(args.logger or None, logger_name=str(out / "logs"), experiment_name=args.exp_name)
    if logger is not None:
        logger.log_hparams({**cfg.to_dict(), **{f"train_{k}": v for k, v in dataclasses.asdict(args).items()}})

    model.train()
    while epoch < cfg.epochs:
        started = time.perf_counter()
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not args.progress)
        running = 0.0
        for _ in bar:
            loss_module.set_aux_scale(RiskWorldLoss.warmup_scale(step, warmup_steps))
            losses = loss_module(train.sample(cfg.batch_size))
            loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if args.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
            optimizer.step()
            step += 1
            running += float(loss.detach())
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
            if logger is not None:
                logger.log_scalar("train/loss", float(loss.detach()), step=step)
                for name in ("loss_obj", "loss_curve", "loss_xy", "loss_dist", "loss_min", "loss_kl", "aux_scale"):
                    if name in losses:
                        logger.log_scalar(f"train/{name}", float(losses[name].detach()), step=step)
        epoch += 1
        metrics = validate(model, loss_module, val, data_dir, args.eval_batch_size)
        seconds = time.perf_counter() - started
        if logger is not None:
            for name, value in metrics.items():
                logger.log_scalar(f"val/{name[4:]}", value, step=step)
            logger.log_scalar("epoch_seconds", seconds, step=step)
        improved = best_f1 is None or metrics["val_f1"] > best_f1
        if improved:
            best_f1, best_threshold = metrics["val_f1"], metrics["val_threshold"]
        extra = {
            "torch_rng": torch.get_rng_state(), "python_rng": list(_flat_py_state(random.getstate())),
            "sampler_rng": train.sampler.generator.get_state(), "best_threshold": best_threshold,
            "val": metrics, "args": dataclasses.asdict(args),
        }  # fmt: skip
        common = dict(model=model, optimizer=optimizer, config=cfg, epoch=epoch, step=step, best_metric=best_f1,
                      data_hash=data_hash, extra=extra)  # fmt: skip
        if improved:
            save_checkpoint(best_path, threshold=metrics["val_threshold"], **common)
        save_checkpoint(last_path, threshold=metrics["val_threshold"], **common)
        print(f"epoch {epoch}/{cfg.epochs}: train loss {running / steps_per_epoch:.4f}, val loss "
              f"{metrics['val_loss']:.4f}, val F1 {metrics['val_f1']:.3f} at η={metrics['val_threshold']:.2f}"
              f"{' (best)' if improved else ''}, {seconds:.1f} s")  # fmt: skip
    return best_path


def _flat_py_state(state):
    # random.getstate() -> (version, tuple of 625 ints, gauss_next): plain ints for weights_only loading.
    version, internal, gauss = state
    return [version, *internal, gauss if gauss is not None else "none"]


def _py_state(flat):
    version, *internal, gauss = flat
    return version, tuple(internal), None if gauss == "none" else gauss
