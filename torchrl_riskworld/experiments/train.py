"""The RiskWorld training recipe, read top to bottom: config, data, model, loss, optimiser, loop, checkpoint.

From Python: ``train_riskworld(TrainArgs(data=..., out=..., preset="tiny"))``; on the command line
``python -m torchrl_riskworld.experiments train --data DIR --out OUT`` (:mod:`.train_args` holds
:class:`TrainArgs`, every field a flag, and the ``--help`` text). The recipe, its checkpoints, resuming and
distributed training: ``docs/training.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.experiments.train_args import LOGGERS, TrainArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import torch

from torchrl_riskworld import RiskWorldConfig, RiskWorldLoss, keys, make_riskworld
from torchrl_riskworld.checkpoint import (
    CheckpointError,
    dataset_hash,
    load_checkpoint,
    load_weights,
    save_atomic,
    save_checkpoint,
    stored_config,
)
from torchrl_riskworld.data import ClipDataset, prefetch_calls
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.distributed import DistributedEnv, distributed_env, process_group, resolve_device
from torchrl_riskworld.evaluation.predict import NonFiniteScoreError, choose_threshold, predict_clips
from torchrl_riskworld.modules.checks import NonFiniteInputError
from torchrl_riskworld.runtime import intra_op_threads

__all__ = [
    "CHECKPOINT_FILES",
    "LOGGERS",
    "NonFiniteTrainingError",
    "TrainArgs",
    "check_args",
    "check_out",
    "config_overrides",
    "distributed_env",
    "main",
    "make_config",
    "parse_args",
    "resolve_device",
    "learning_rate",
    "train_riskworld",
    "validate",
]

# Per-step scalars logged next to the total loss (those the loss writes).
_LOGGED = ("loss_obj", "loss_curve", "loss_xy", "loss_dist", "loss_min", "loss_kl", "aux_scale")
# The checkpoints a run writes into OUT; an OUT holding one is another run's (refused without
# --resume/--overwrite).
CHECKPOINT_FILES = ("last.pt", "best.pt")


class NonFiniteTrainingError(RuntimeError):
    """Training met NaN/inf (input, loss, gradient or validation score) and stopped; the message says
    where."""


#: What stops a run (not its input): one line and exit status 1 on the command line.
FAILURES = (NonFiniteTrainingError,)


# ---------------------------------------------------------------------------------------------- config


def check_args(args: TrainArgs) -> None:
    """Refuse options that cannot train, before anything is read or written.

    Raises:
        ValueError: a count below 1 (``--epochs``, ``--batch-size``, ``--steps-per-epoch``,
            ``--max-steps``, ``--horizon``, ``--eval-batch-size``, ``--dist-timeout``, ``--threads``),
            ``--lr`` or ``--grad-clip`` not a finite number > 0, ``--weight-decay`` not a finite number
            >= 0, an unknown ``--logger``, or ``--resume`` with ``--overwrite``.

    Examples:
        >>> check_args(parse_args(["--data", "D", "--steps-per-epoch", "-3"]))
        Traceback (most recent call last):
        ValueError: --steps-per-epoch must be >= 1, got -3
    """
    counts = (
        "epochs",
        "batch_size",
        "steps_per_epoch",
        "max_steps",
        "horizon",
        "eval_batch_size",
        "dist_timeout",
        "threads",
    )
    for name in counts:
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.prefetch < 0:
        raise ValueError(f"--prefetch must be >= 0, got {args.prefetch}")
    for name, positive in (("lr", True), ("grad_clip", True), ("weight_decay", False)):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and (value > 0 if positive else value >= 0)):
            bound = "> 0" if positive else ">= 0"
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number {bound}, got {value}")
    if args.logger not in LOGGERS:
        raise ValueError(f"--logger must be one of {', '.join(map(repr, LOGGERS))}, got {args.logger!r}")
    if args.resume and args.overwrite:
        raise ValueError("--resume continues OUT's run, --overwrite replaces it: pass one of them")


def check_out(out: Path, *, resume: bool, overwrite: bool) -> list[Path]:
    """The checkpoints of an earlier run in ``out``, refused unless ``resume`` or ``overwrite``.

    Raises:
        FileExistsError: ``out`` holds ``last.pt``, ``best.pt`` or ``epoch{E}.pt`` and neither flag is set.
        NotADirectoryError: ``out`` is a file.
    """
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} is a file, not a directory")
    found = [out / name for name in CHECKPOINT_FILES if (out / name).exists()]
    if out.is_dir():  # --keep-epochs' checkpoints, OUT/epoch{E}.pt
        found += sorted(p for p in out.glob("epoch*.pt") if p.stem[len("epoch") :].isdigit())
    if found and not (resume or overwrite):
        raise FileExistsError(
            f"--out {out} holds an earlier run ({', '.join(p.name for p in found)}): pass --resume "
            "to continue it, --overwrite to replace it, or another --out"
        )
    return found


def config_overrides(items: list[str]) -> dict[str, object]:
    """``NAME=VALUE`` strings as RiskWorldConfig fields of the right type (``--override``).

    Raises:
        ValueError: an item without ``=``, an unknown field, or a value that is not of the field's type.

    Examples:
        >>> config_overrides(["lambda_xy=0.5", "history_len=16", "use_relation_attention=false"])
        {'lambda_xy': 0.5, 'history_len': 16, 'use_relation_attention': False}
    """
    defaults = RiskWorldConfig().to_dict()
    values: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or name not in defaults:
            raise ValueError(f"--override {item!r}: expected NAME=VALUE with NAME a RiskWorldConfig field")
        kind = type(defaults[name])
        try:
            if kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                values[name] = text.lower() in ("true", "1")
            else:
                values[name] = kind(text)
        except ValueError as error:
            raise ValueError(f"--override {item!r}: {name} takes a {kind.__name__}") from error
    return values


def make_config(args: TrainArgs) -> RiskWorldConfig:
    """The model and training config the options ask for: a preset, an ablation, the flags, then
    ``--override``."""
    cfg = RiskWorldConfig.tiny() if args.preset == "tiny" else RiskWorldConfig.paper()
    cfg = cfg.ablate(args.ablation)
    overrides = {
        name: getattr(args, name)
        for name in (
            "epochs",
            "horizon",
            "batch_size",
            "lr",
            "weight_decay",
            "lr_schedule",
            "position_decoding",
            "prior_training",
            "overshooting",
        )
        if getattr(args, name) is not None
    }
    if args.action_dim:
        overrides["action_dim"] = args.action_dim
    if args.features == "none":
        overrides["use_world_features"] = False
    cfg = cfg.replace(**{**overrides, **config_overrides(args.override)})
    if args.compile and cfg.prior_training == "filtered":
        raise ValueError(
            "--compile runs the dense path, and prior_training='filtered' trains on the packed one"
        )
    return cfg


# ------------------------------------------------------------------------------------------------ data


def make_datasets(args: TrainArgs, cfg: RiskWorldConfig, rank: int, progress: bool):
    """The ``train`` windows of this rank (seed + rank) and, on rank 0 only, the ``val`` windows (else
    None)."""
    features = None if args.features == "none" else args.features
    train_set = ClipDataset.from_config(
        args.data, cfg, split="train", seed=args.seed + rank, features=features, progress=progress
    )
    val_set = None
    if rank == 0:
        val_set = ClipDataset.from_config(args.data, cfg, split="val", features=features, progress=progress)
    return train_set, val_set


# ------------------------------------------------------------------------------------- model and loss


class _OnDevice(torch.nn.Module):
    # predict_clips feeds CPU windows and reads the outputs on the CPU: move them around a model on a GPU.
    def __init__(self, module: torch.nn.Module, device: torch.device):
        super().__init__()
        self.module, self.device = module, device

    def forward(self, tensordict):
        # only what predict_clips reads comes back (not the [B, N, H, D_h] beliefs)
        return (
            self.module(tensordict.to(self.device))
            .select(keys.RISK_LOGIT, keys.OBJECT_MASK, keys.OBJECT_ID)
            .to("cpu")
        )


class _LossTerms(torch.nn.Module):
    # The loss's outputs as a plain dict: DDP looks for the output tensors its reducer hooks on in
    # lists, tuples and dicts only; with find_unused_parameters=True it would find none in a
    # TensorDict, take every parameter for unused and silently skip the gradient all-reduce.
    def __init__(self, loss_module: RiskWorldLoss):
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch) -> dict[str, torch.Tensor]:
        return dict(self.loss_module(batch).items())


def _train_step(loss_module: RiskWorldLoss, world: DistributedEnv | None, device: torch.device):
    # What one step calls on a batch: the loss, or under torchrun the loss wrapped in DDP.
    if world is None:
        return loss_module
    from torch.nn.parallel import DistributedDataParallel

    # static_graph: the parameters the loss reaches depend on the config only; some ablations leave
    # some out (no relation attention: the ego encoder; no future supervision: the step head),
    # which DDP then finds once, in the first step, instead of searching the graph every step.
    device_ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(_LossTerms(loss_module), device_ids=device_ids, static_graph=True)


# ------------------------------------------------------------------------------------ step, validation


def learning_rate(cfg: RiskWorldConfig, step: int, total_steps: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based) of a run of ``total_steps``: ``cfg.lr``, or
    under ``cfg.lr_schedule == "cosine"`` a half cosine from ``cfg.lr`` to ``cfg.lr / 10`` at the last step;
    times (step + 1) / ``cfg.lr_warmup_steps`` during the warm-up.

    A function of the step alone, so that a resumed run takes the same rates as a straight one.

    Examples:
        >>> cfg = RiskWorldConfig.tiny(lr=1e-3, lr_schedule="cosine")
        >>> [round(learning_rate(cfg, step, 5), 6) for step in range(5)]
        [0.001, 0.000868, 0.00055, 0.000232, 0.0001]
    """
    warmup = min(1.0, (step + 1) / cfg.lr_warmup_steps) if cfg.lr_warmup_steps else 1.0
    if cfg.lr_schedule == "constant" or total_steps <= 1:
        return cfg.lr * warmup
    progress = min(max(step / (total_steps - 1), 0.0), 1.0)
    floor = cfg.lr / 10
    return warmup * (floor + (cfg.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def _step_scalars(
    loss: torch.Tensor, losses, world: DistributedEnv | None, grad_norm: torch.Tensor
) -> dict[str, float]:
    # One tensor, so that a torchrun job pays one all-reduce (and a GPU one sync) per step. The mean
    # over ranks is NaN when any rank's is, so every rank sees the same non-finite values and stops.
    names = [name for name in _LOGGED if name in losses]
    values = torch.stack(
        [
            loss.detach().float(),
            *(losses[name].detach().float() for name in names),
            grad_norm.detach().float().to(loss.device),
        ]
    )
    if world is not None:
        torch.distributed.all_reduce(values)
        values /= world.world_size
    return dict(zip(["loss", *names, "grad_norm"], values.tolist(), strict=True))


def _batch_clips(batch, dataset: ClipDataset) -> list[str]:
    """The names of the clips a batch of windows was drawn from (``keys.WINDOW_CLIP``)."""
    return sorted({dataset.clip_names[int(i)] for i in batch.get(keys.WINDOW_CLIP).tolist()})


def _take_step(
    train_step,
    model,
    optimizer,
    batch,
    *,
    step: int,
    dataset: ClipDataset,
    autocast,
    grad_clip: float,
    world: DistributedEnv | None,
) -> dict[str, float]:
    """Forward, backward, gradient clipping and, when the loss and gradients are finite, the optimiser step.

    Returns the step's scalars (mean over ranks). Raises :class:`NonFiniteTrainingError` naming
    ``step`` and the batch's clips on a non-finite input, loss or gradient norm (no weight changes).
    """
    try:
        with autocast:
            losses = train_step(batch)
            loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
    except NonFiniteInputError as error:
        raise NonFiniteTrainingError(
            f"step {step}: non-finite input ({error}) in a batch of clips "
            f"{_batch_clips(batch, dataset)}; training stopped"
        ) from error
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    # max_norm=inf: no clipping, but the total norm (for the finiteness check) all the same
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip if grad_clip > 0 else math.inf)
    scalars = _step_scalars(loss, losses, world, grad_norm)
    for what in ("loss", "grad_norm"):
        if not math.isfinite(scalars[what]):
            raise NonFiniteTrainingError(
                f"step {step}: non-finite {what.replace('_', ' ')} ({scalars[what]}) on a batch of clips "
                f"{_batch_clips(batch, dataset)}; training stopped before the optimiser step, no checkpoint "
                "written"
            )
    optimizer.step()
    return scalars


@torch.no_grad()
def validate(
    model,
    loss_module,
    dataset: ClipDataset,
    data_dir: Path,
    batch_size: int,
    device: torch.device | str = "cpu",
) -> dict[str, float]:
    """Val loss (mean over windows) and the pooled micro-F1 at the η chosen on the same split.

    Runs in float32 (no autocast): η is chosen for the scores the evaluation CLI computes.
    """
    device = torch.device(device)
    on_cpu = device.type == "cpu"
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    for window in dataset.iterate_windows(batch_size):
        losses = loss_module(window if on_cpu else window.to(device))
        value = sum(v for k, v in losses.items() if k.startswith("loss_"))
        total += float(value) * window.batch_size[0]
        count += window.batch_size[0]
    if not math.isfinite(total):
        raise NonFiniteTrainingError(f"validation: the loss is not finite ({total}); training stopped")
    # An action-conditioned model is scored given the logged actions (as its loss is): that picks its
    # checkpoint and η for that conditional use, not as a causal detector.
    try:
        scores = predict_clips(
            model if on_cpu else _OnDevice(model, device),
            dataset,
            batch_size,
            logged_actions=keys.EGO_FUTURE_ACTION in set(model.in_keys),
        )
    except NonFiniteScoreError as error:
        raise NonFiniteTrainingError(f"validation: {error}; training stopped") from error
    eta, f1 = choose_threshold(scores, data_dir)
    model.train(was_training)
    return {"val_loss": total / max(count, 1), "val_f1": f1, "val_threshold": eta}


# ------------------------------------------------------------------------------------------ checkpoint


@dataclass
class _Progress:
    # Where a run is: what the checkpoints store and resuming restores.
    epoch: int = 0
    step: int = 0
    best_f1: float | None = None
    best_threshold: float = 0.5


def _rng_state(train_set: ClipDataset, device: torch.device) -> dict:
    state = {
        "torch_rng": torch.get_rng_state(),
        "python_rng": list(_flat_py_state(random.getstate())),
        "sampler_rng": train_set.sampler.generator.get_state(),
    }
    if device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, train_set: ClipDataset, device: torch.device) -> None:
    torch.set_rng_state(state["torch_rng"])
    random.setstate(_py_state(state["python_rng"]))
    train_set.sampler.generator.set_state(state["sampler_rng"])
    if device.type == "cuda" and "cuda_rng" in state:  # a CPU run's checkpoint has none
        torch.cuda.set_rng_state(state["cuda_rng"], device)


def _flat_py_state(state):
    # random.getstate() -> (version, tuple of 625 ints, gauss_next): plain ints for weights_only loading.
    version, internal, gauss = state
    return [version, *internal, gauss if gauss is not None else "none"]


def _py_state(flat):
    version, *internal, gauss = flat
    return version, tuple(internal), None if gauss == "none" else gauss


def _resume(
    path: Path,
    model,
    optimizer,
    train_set: ClipDataset,
    *,
    cfg: RiskWorldConfig,
    data_hash: str,
    world: DistributedEnv | None,
    device: torch.device,
) -> _Progress:
    """Load ``path`` (``OUT/last.pt``) into the model, the optimiser and the RNGs; refuse another run's.

    ``load_checkpoint`` refuses a damaged file and non-finite weights or optimiser state (naming the tensor);
    a missing or unreadable optimiser or RNG state is a ``CheckpointError`` naming the file too.
    """
    state = load_checkpoint(path)
    if state["data_hash"] != data_hash:
        raise ValueError(f"{path} was trained on another dataset (hash {state['data_hash']} != {data_hash})")
    stored = stored_config(state, path)
    if stored != cfg.replace(epochs=stored.epochs):
        raise ValueError(f"{path} has another config than the one asked for")
    extra = state["extra"]
    world_size = 1 if world is None else world.world_size
    if extra.get("world_size", 1) != world_size:
        raise ValueError(
            f"{path} was written by {extra.get('world_size', 1)} process(es), this run has "
            f"{world_size}: resume with the same number (steps per epoch depend on it)"
        )
    load_weights(model, state, path)
    if state["optimizer"] is None:
        raise CheckpointError(f"{path}: holds no optimiser state, so the run cannot be resumed from it")
    try:
        optimizer.load_state_dict(state["optimizer"])
        _set_rng_state(extra if world is None else extra["rank_rng"][world.rank], train_set, device)
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(
            f"{path}: its optimiser or RNG state cannot be restored ({type(error).__name__}: {error})"
        ) from error
    return _Progress(
        epoch=state["epoch"],
        step=state["step"],
        best_f1=state["best_metric"],
        best_threshold=extra.get("best_threshold", state["threshold"]),
    )


def _save(
    out: Path,
    progress: _Progress,
    metrics: dict,
    *,
    model,
    optimizer,
    cfg,
    args: TrainArgs,
    data_hash: str,
    rng: dict,
    ranks_rng: list | None,
    world_size: int,
) -> bool:
    """Write ``OUT/last.pt`` and, when the val F1 improved, ``OUT/best.pt``; returns whether it improved."""
    improved = progress.best_f1 is None or metrics["val_f1"] > progress.best_f1
    if improved:
        progress.best_f1, progress.best_threshold = metrics["val_f1"], metrics["val_threshold"]
    extra = {
        **rng,
        "best_threshold": progress.best_threshold,
        "val": metrics,
        "args": dataclasses.asdict(args),
        "world_size": world_size,
    }
    if ranks_rng is not None:
        extra["rank_rng"] = ranks_rng
    common = dict(
        model=model,
        optimizer=optimizer,
        config=cfg,
        epoch=progress.epoch,
        step=progress.step,
        best_metric=progress.best_f1,
        data_hash=data_hash,
        extra=extra,
        threshold=metrics["val_threshold"],
    )
    if improved:
        save_checkpoint(out / "best.pt", **common)
    if args.keep_epochs:
        save_checkpoint(out / f"epoch{progress.epoch}.pt", **common)
    save_checkpoint(out / "last.pt", **common)
    return improved


def _cpu_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: value.detach().cpu().clone() for name, value in model.state_dict().items()}


# ------------------------------------------------------------------------------------------ the recipe


def _written_by_this_process(args: TrainArgs) -> str | None:
    # Rank 0 writes OUT and holds its writer lock (data.lock); torchrun's other ranks take none.
    world = distributed_env()
    return args.out if world is None or world.rank == 0 else None


@one_writer(_written_by_this_process)
def train_riskworld(args: TrainArgs) -> Path:
    """Train as ``args`` say; returns the path of the best checkpoint (``OUT/best.pt``).

    Under torchrun (``WORLD_SIZE`` > 1) every process calls it: rank r samples with seed + r, DDP
    averages the gradients, rank 0 validates, logs and writes the checkpoints (``docs/training.md``).

    Raises:
        ValueError, OSError: a bad option, an ``OUT`` holding another run, unreadable data (before
            anything is written).
        NonFiniteTrainingError: NaN/inf in an input, the loss, a gradient or a validation score.
    """
    check_args(args)
    check_out(Path(args.out), resume=args.resume, overwrite=args.overwrite)
    world = distributed_env()
    device = resolve_device(args.device, world)
    with process_group(world, device, timeout_minutes=args.dist_timeout), intra_op_threads(args.threads):
        return _run(args, device, world)


@dataclass
class _Run:
    # What one training run holds, built by _start in the recipe's order.
    args: TrainArgs
    cfg: RiskWorldConfig
    device: torch.device
    world: DistributedEnv | None
    train_set: ClipDataset
    val_set: ClipDataset | None  # rank 0 only
    data_hash: str
    model: torch.nn.Module
    loss_module: RiskWorldLoss
    optimizer: torch.optim.Optimizer
    steps_per_epoch: int
    warmup_steps: int
    progress: _Progress
    train_step: torch.nn.Module | None = None
    logger: object | None = None

    @property
    def rank(self) -> int:
        return 0 if self.world is None else self.world.rank

    @property
    def world_size(self) -> int:
        return 1 if self.world is None else self.world.world_size

    @property
    def out(self) -> Path:
        return Path(self.args.out)

    @property
    def total_steps(self) -> int:
        """The run's optimiser steps in all: epochs x steps per epoch, capped by ``--max-steps``.

        A function of the options alone (not of where a resumed run starts), so that the learning-rate
        schedule, which spans it, gives a resumed run the rates of a straight one.
        """
        planned = self.cfg.epochs * self.steps_per_epoch
        return planned if self.args.max_steps is None else min(planned, self.args.max_steps)


def _start(args: TrainArgs, device: torch.device, world: DistributedEnv | None) -> _Run:
    """Config, data, model, loss and optimiser (and, with ``--resume``, their state): a run ready to loop."""
    rank, world_size = (0, 1) if world is None else (world.rank, world.world_size)
    # config; rank r draws from seed + r (its own windows and noise); DDP gives every rank rank 0's
    # initial weights, so rank 0 starts exactly where a single-process run with --seed starts.
    cfg = make_config(args)
    random.seed(args.seed + rank)
    torch.manual_seed(args.seed + rank)
    # data
    train_set, val_set = make_datasets(args, cfg, rank, progress=args.progress and rank == 0)
    data_hash = dataset_hash(Path(args.data))
    if rank == 0:  # only now, with the data read: a run that fails on its input leaves OUT as it was
        _prepare_out(Path(args.out), overwrite=args.overwrite)
    # model and loss
    model = make_riskworld(cfg)
    loss_module = RiskWorldLoss.from_config(model, cfg)
    if device.type != "cpu":
        loss_module.to(device)  # the model is its submodule
    # optimiser; P processes share an epoch: the same windows per epoch as one process, P × batch per step
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = args.steps_per_epoch or max(1, math.ceil(train_set.num_frames / cfg.batch_size))
    steps = math.ceil(steps / world_size)
    run = _Run(
        args,
        cfg,
        device,
        world,
        train_set,
        val_set,
        data_hash,
        model,
        loss_module,
        optimizer,
        steps,
        warmup_steps=round(cfg.aux_warmup_epochs * steps),
        progress=_Progress(best_threshold=cfg.threshold),
    )
    if args.resume:
        run.progress = _resume(
            run.out / "last.pt",
            model,
            optimizer,
            train_set,
            cfg=cfg,
            data_hash=data_hash,
            world=world,
            device=device,
        )
        if rank == 0:
            print(
                f"resuming from {run.out / 'last.pt'}: epoch {run.progress.epoch}, step {run.progress.step}"
            )
    if args.compile:  # in place: the optimiser, DDP and the checkpoints see the same parameters
        model.compile()
    run.train_step = _train_step(loss_module, world, device)
    run.logger = _make_logger(args, cfg, run.out, world_size) if rank == 0 else None
    return run


def _run(args: TrainArgs, device: torch.device, world: DistributedEnv | None) -> Path:
    run = _start(args, device, world)
    initial = _cpu_state(run.model) if args.dump_rank_params else None
    # the loop: an epoch of steps, validation on rank 0, the checkpoints
    run.model.train()
    if run.rank == 0:
        print(_budget_line(run))
    eta = _StepTimer(run.total_steps - run.progress.step, show=run.rank == 0)
    # The budget counts steps, not epochs: an epoch that would pass it is cut to the steps left. The cut
    # epoch counts as done (epoch and step in the checkpoints say where it ended): a resumed run never
    # repeats or completes it, and goes on with the next epoch if the options leave steps to take.
    while run.progress.epoch < run.cfg.epochs and run.progress.step < run.total_steps:
        steps = min(run.steps_per_epoch, run.total_steps - run.progress.step)
        started = time.perf_counter()
        running = _train_epoch(run, steps, eta)
        run.progress.epoch += 1
        _end_epoch(run, train_loss=running / steps, seconds=time.perf_counter() - started, steps=steps)
    if args.dump_rank_params:
        save_atomic(
            run.out / f"rank{run.rank}.pt",
            {
                "rank": run.rank,
                "world_size": run.world_size,
                "step": run.progress.step,
                "initial": initial,
                "final": _cpu_state(run.model),
            },
        )
    return run.out / "best.pt"


def _end_epoch(run: _Run, *, train_loss: float, seconds: float, steps: int) -> None:
    """Validate on rank 0, write the checkpoints and report; every rank waits for rank 0's checkpoints."""
    metrics = None
    if run.rank == 0:
        metrics = validate(
            run.model, run.loss_module, run.val_set, Path(run.args.data), run.args.eval_batch_size, run.device
        )
    rng = _rng_state(
        run.train_set, run.device
    )  # after validation, as a run that goes on continues from there
    ranks_rng = _gather(rng, run.world)
    if run.rank == 0:
        improved = _save(
            run.out,
            run.progress,
            metrics,
            model=run.model,
            optimizer=run.optimizer,
            cfg=run.cfg,
            args=run.args,
            data_hash=run.data_hash,
            rng=rng,
            ranks_rng=ranks_rng,
            world_size=run.world_size,
        )
        cut = (
            f" (cut at the step budget: {steps} of {run.steps_per_epoch} steps)"
            if steps < run.steps_per_epoch
            else ""
        )
        _report_epoch(run.progress, run.cfg, metrics, train_loss, seconds, improved, run.logger, cut)
    if run.world is not None:
        torch.distributed.barrier()  # every rank returns / resumes only once rank 0's checkpoints exist


def _train_epoch(run: _Run, steps: int, eta: _StepTimer) -> float:
    """One epoch of ``steps`` optimiser steps (``run.steps_per_epoch``, fewer where the step budget ends
    it); returns the sum of their losses."""
    from tqdm import tqdm

    args, cfg, device, progress = run.args, run.cfg, run.device, run.progress
    autocast = (
        torch.autocast(device.type, dtype=torch.bfloat16) if args.amp == "bf16" else contextlib.nullcontext()
    )

    # Exactly one epoch's batches, drawn in order: the sampler's state at the epoch's end (the
    # checkpoint's) is the same with or without prefetching.
    def draw():
        return run.train_set.sample(cfg.batch_size)

    batches = prefetch_calls(draw, depth=args.prefetch, count=steps) if args.prefetch else _calls(draw, steps)
    running = 0.0
    eta.start_epoch()
    with contextlib.closing(batches):
        desc, show = f"epoch {progress.epoch + 1}/{cfg.epochs}", args.progress and run.rank == 0
        bar = tqdm(batches, total=steps, desc=desc, disable=not show)
        for batch in bar:
            run.loss_module.set_aux_scale(RiskWorldLoss.warmup_scale(progress.step, run.warmup_steps))
            for group in run.optimizer.param_groups:
                group["lr"] = learning_rate(cfg, progress.step, run.total_steps)
            if device.type != "cpu":
                batch = batch.to(device, non_blocking=True)
            scalars = _take_step(
                run.train_step,
                run.model,
                run.optimizer,
                batch,
                step=progress.step + 1,
                dataset=run.train_set,
                autocast=autocast,
                grad_clip=args.grad_clip,
                world=run.world,
            )
            progress.step += 1
            eta.tick()
            running += scalars["loss"]
            bar.set_postfix(loss=f"{scalars['loss']:.4f}")
            if run.logger is not None:
                for name in ("loss", *_LOGGED):
                    if name in scalars:
                        run.logger.log_scalar(f"train/{name}", scalars[name], step=progress.step)
    return running


def _budget_line(run: _Run) -> str:
    """What the run will train, printed before its first step: epochs, steps and the budget's cap."""
    planned = run.cfg.epochs * run.steps_per_epoch
    epochs = f"{run.cfg.epochs} epoch{'s' if run.cfg.epochs != 1 else ''}"
    line = f"training budget: {epochs} x {run.steps_per_epoch} steps = {planned} optimiser steps"
    if run.total_steps < planned:
        line += f", capped at {run.total_steps} by --max-steps"
    if run.progress.step:
        left = max(run.total_steps - run.progress.step, 0)
        line += f"; {run.progress.step} taken, {left} to go"
    return line


class _StepTimer:
    """Prints, once, the time per optimiser step measured over a run's first steps and what the steps
    left will take at that pace (validation not included).

    A step's time runs from the previous step's end (or its epoch's start) to its own end, so the
    batch's sampling counts and validation does not. The run's first step is left out: it pays for lazy
    initialisation (and a ``torch.compile``), which the later steps do not.
    """

    MEASURED = 10  # steps timed after the first one

    def __init__(self, steps_left: int, *, show: bool):
        self.steps_left, self.show = steps_left, show
        self.taken, self.timed, self.last = 0, 0.0, None

    def start_epoch(self) -> None:
        """Call before an epoch draws its first batch."""
        self.last = time.perf_counter()

    def tick(self) -> None:
        """Call after each optimiser step."""
        now, self.taken = time.perf_counter(), self.taken + 1
        if self.taken > 1:
            self.timed += now - self.last
        self.last = now
        if self.show and self.taken == self.MEASURED + 1:
            per_step = self.timed / self.MEASURED
            left = self.steps_left - self.taken
            from tqdm import tqdm

            eta = _duration(per_step * left)
            tqdm.write(
                f"{per_step:.2f} s per step over steps 2-{self.taken}: about {eta} for the {left} "
                f"step{'s' if left != 1 else ''} left (validation not included)"
            )


def _duration(seconds: float) -> str:
    """``seconds`` as ``'42 s'``, ``'3.5 min'`` or ``'1.2 h'``."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _calls(draw, count: int):
    # ``count`` calls of ``draw``, one per step, in series.
    for _ in range(count):
        yield draw()


def _prepare_out(out: Path, *, overwrite: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:  # no best.pt of the earlier run next to this run's last.pt
        for path in check_out(out, resume=False, overwrite=True):
            path.unlink()


def _make_logger(args: TrainArgs, cfg: RiskWorldConfig, out: Path, world_size: int):
    # A TorchRL logger under OUT/logs (None for --logger ''), with the config and the options as hparams.
    from torchrl.record.loggers import get_logger

    logger = get_logger(args.logger or None, logger_name=str(out / "logs"), experiment_name=args.exp_name)
    if logger is not None:
        hparams = {**cfg.to_dict(), **{f"train_{k}": v for k, v in dataclasses.asdict(args).items()}}
        if world_size > 1:
            hparams["train_world_size"] = world_size
        logger.log_hparams(hparams)
    return logger


def _gather(rng: dict, world: DistributedEnv | None) -> list | None:
    # Every rank's RNG state, on every rank (rank 0 stores them all in the checkpoint); None in one process.
    if world is None:
        return None
    ranks_rng = [None] * world.world_size
    torch.distributed.all_gather_object(ranks_rng, rng)
    return ranks_rng


def _report_epoch(
    progress: _Progress,
    cfg,
    metrics: dict,
    train_loss: float,
    seconds: float,
    improved: bool,
    logger,
    cut: str = "",
) -> None:
    if logger is not None:
        for name, value in metrics.items():
            logger.log_scalar(f"val/{name[4:]}", value, step=progress.step)
        logger.log_scalar("epoch_seconds", seconds, step=progress.step)
    print(
        f"epoch {progress.epoch}/{cfg.epochs}{cut}: train loss {train_loss:.4f}, val loss "
        f"{metrics['val_loss']:.4f}, val F1 {metrics['val_f1']:.3f} at η={metrics['val_threshold']:.2f}"
        f"{' (best)' if improved else ''}, {seconds:.1f} s"
    )


def main(argv: list[str] | None = None) -> Path:
    """``train_riskworld(parse_args(argv))``: the command line of the recipe; ends by printing where the
    checkpoints are (one process of a torchrun job prints it)."""
    best = train_riskworld(parse_args(argv))
    world = distributed_env()
    if world is None or world.rank == 0:
        print(f"best checkpoint: {best} (last: {best.with_name('last.pt')})")
    return best


if __name__ == "__main__":
    # A user error (no such --data, a bad option, a checkpoint in --out): one line, exit status 2;
    # NaN/inf stopping training: one line naming the step and clips, exit status 1; --debug: tracebacks.
    run_main(main, failures=FAILURES)
