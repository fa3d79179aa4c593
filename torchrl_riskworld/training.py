"""The RiskWorld training recipe (the paper's), as a library function; ``examples/train_riskworld.py`` runs it.

    python examples/train_riskworld.py --data runs/demo/data --out runs/tiny --preset tiny  # ~1 min on CPU
    torchrun --nproc_per_node=2 examples/train_riskworld.py --data runs/demo/data --out runs/ddp --preset tiny

Every field of :class:`TrainArgs` is a flag (``--batch-size 32``, ``--no-progress``, ...; see
``--help``). Recipe (DESIGN §2): AdamW (lr 1e-4, batch 64, 10 epochs for the paper preset),
auxiliary future losses warmed up linearly over ``aux_warmup_epochs`` epochs with
``loss.set_aux_scale(RiskWorldLoss.warmup_scale(step, warmup_steps))``. Windows are sampled from
split ``train``; after every epoch the model is validated on split ``val``: the threshold η that
maximises the micro-F1 pooled over the four scenario types is chosen on val, and the val loss
is logged. ``OUT/last.pt`` is written every epoch, ``OUT/best.pt`` whenever the val F1 improves;
both store the config, η, the dataset hash and the RNG states (``docs/training.md``). An ``OUT``
that already holds ``last.pt`` or ``best.pt`` is refused unless ``--resume`` (continue it) or
``--overwrite`` (delete them, start afresh), and every option is checked (:func:`check_args`)
before any data is read. Logs go to
a TorchRL logger (CSV by default) under ``OUT/logs``. Evaluate a checkpoint with
``python -m torchrl_riskworld.evaluation --checkpoint OUT/best.pt --data DIR --split test --out DIR``.

``--device cuda`` trains on a GPU, ``--amp bf16`` runs the forward and the loss under bfloat16
autocast, ``--compile`` compiles the model (``RiskWorldModel.compile``: ``torch.compile``, fullgraph).
Launched by ``torchrun`` with more than one process, training is data-parallel
(PyTorch DDP: gloo on CPU, NCCL on CUDA): every rank samples its own windows (seed + rank),
gradients are averaged, logged losses are the mean over ranks, and rank 0 validates, logs and
writes the checkpoints (``docs/training.md``, "Distributed training").

A non-finite input, loss or gradient stops training with :class:`NonFiniteTrainingError`, naming
the step and the batch's clips, before the optimiser step; nothing is saved for that epoch, and the
checkpoint writer refuses non-finite weights in any case. A non-finite validation score stops it too.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import math
import os
import random
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_riskworld import ABLATIONS, RiskWorldConfig, RiskWorldLoss, keys, make_riskworld
from torchrl_riskworld.checkpoint import dataset_hash, load_checkpoint, save_atomic, save_checkpoint
from torchrl_riskworld.cli import dataclass_parser
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.evaluation.predict import NonFiniteScoreError, choose_threshold, predict_clips
from torchrl_riskworld.modules.checks import NonFiniteInputError

# Per-step scalars logged next to the total loss (those the loss writes).
_LOGGED = ("loss_obj", "loss_curve", "loss_xy", "loss_dist", "loss_min", "loss_kl", "aux_scale")
# The checkpoints a run writes into OUT; an OUT holding one is another run's (refused without --resume/--overwrite).
CHECKPOINT_FILES = ("last.pt", "best.pt")
# Values of --logger: torchrl.record.loggers.get_logger's types, '' for none.
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "trackio", "")
# What torchrun (torch.distributed.run) sets in every worker's environment.
_TORCHRUN_ENV = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")


class NonFiniteTrainingError(RuntimeError):
    """Training met NaN/inf (input, loss, gradient or validation score) and stopped; the message says where."""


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
    action_dim: int = _arg(0, "A: width of the ego action ('ego', 'future_action') an action-conditioned "
                              "rollout reads (RiskWorldConfig.action_dim; 0: the paper's model; the windows "
                              "carry keys.EGO_ACTION_FIELDS)", choices=(0, len(keys.EGO_ACTION_FIELDS)))  # fmt: skip
    epochs: int | None = _arg(None, "epochs (default: the preset's, 10 for paper)")
    horizon: int | None = _arg(None, "rollout steps H (default: the preset's, 60 = 3 s for paper, 8 for tiny)")
    batch_size: int | None = _arg(None, "windows per step and per process (default: the preset's, 64 for paper)")
    lr: float | None = _arg(None, "AdamW learning rate (default: the preset's, 1e-4)")
    weight_decay: float | None = _arg(None, "AdamW weight decay (default: the preset's)")
    steps_per_epoch: int | None = _arg(None, "optimiser steps per epoch of one process (default: train frames / "
                                             "batch size); P torchrun processes take ceil(S / P) each")  # fmt: skip
    eval_batch_size: int = _arg(256, "windows per forward during validation")
    grad_clip: float = _arg(10.0, "max gradient norm (finite, > 0; a large value such as 1e9 leaves the "
                                  "gradients as they are)")  # fmt: skip
    seed: int = _arg(0, "seed of torch, Python and the window sampler (rank r of a torchrun job: seed + r)")
    resume: bool = _arg(False, "continue from OUT/last.pt (same epoch, step, optimiser and RNG state)")
    overwrite: bool = _arg(False, "start afresh in an OUT that holds a run's checkpoints, deleting its last.pt and "
                                  "best.pt (without it, or --resume, such an OUT is refused)")  # fmt: skip
    device: str = _arg("cpu", "torch device: cpu, cuda or cuda:I (under torchrun, cuda is cuda:LOCAL_RANK)")
    amp: str = _arg("none", "mixed precision of the training forward and loss: none or bf16 (bfloat16 autocast)",
                    choices=("none", "bf16"))  # fmt: skip
    compile: bool = _arg(False, "torch.compile the model (fullgraph, on its dense path: every candidate slot "
                                "computed; docs/training.md, 'Compile'); the first steps wait for the compiler")  # fmt: skip
    dist_timeout: int = _arg(60, "torchrun jobs: minutes a collective waits, e.g. for rank 0's validation")
    dump_rank_params: bool = _arg(False, "write OUT/rank{r}.pt: every process's weights at the start and the end "
                                         "(to check that the ranks of a torchrun job agree)")  # fmt: skip
    logger: str = _arg("csv", "TorchRL logger type: csv, tensorboard, wandb, mlflow, trackio or '' (none)",
                       choices=LOGGERS)  # fmt: skip
    exp_name: str = _arg("riskworld", "experiment name of the logger")
    progress: bool = _arg(True, "show tqdm progress bars")


def parse_args(argv: list[str] | None = None) -> TrainArgs:
    """A :class:`TrainArgs` from command-line flags built from its fields."""
    parser = dataclass_parser(TrainArgs, prog="train_riskworld.py", description=__doc__)
    return TrainArgs(**vars(parser.parse_args(argv)))


def check_args(args: TrainArgs) -> None:
    """Refuse options that cannot train, before anything is read or written.

    Raises:
        ValueError: a count below 1 (``--epochs``, ``--batch-size``, ``--steps-per-epoch``,
            ``--horizon``, ``--eval-batch-size``, ``--dist-timeout``), ``--lr`` or ``--grad-clip`` not a
            finite number > 0, ``--weight-decay`` not a finite number >= 0, an unknown ``--logger``, or
            ``--resume`` with ``--overwrite``.

    Examples:
        >>> check_args(parse_args(["--steps-per-epoch", "-3"]))
        Traceback (most recent call last):
        ValueError: --steps-per-epoch must be >= 1, got -3
    """
    for name in ("epochs", "batch_size", "steps_per_epoch", "horizon", "eval_batch_size", "dist_timeout"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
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
        FileExistsError: ``out`` holds ``last.pt`` or ``best.pt`` and neither flag is set.
        NotADirectoryError: ``out`` is a file.
    """
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} is a file, not a directory")
    found = [out / name for name in CHECKPOINT_FILES if (out / name).exists()]
    if found and not (resume or overwrite):
        raise FileExistsError(f"--out {out} holds an earlier run ({', '.join(p.name for p in found)}): pass --resume "
                              "to continue it, --overwrite to replace it, or another --out")  # fmt: skip
    return found


def make_config(args: TrainArgs) -> RiskWorldConfig:
    cfg = RiskWorldConfig.tiny() if args.preset == "tiny" else RiskWorldConfig.paper()
    cfg = cfg.ablate(args.ablation)
    overrides = {name: getattr(args, name) for name in ("epochs", "horizon", "batch_size", "lr", "weight_decay")
                 if getattr(args, name) is not None}  # fmt: skip
    if args.action_dim:
        overrides["action_dim"] = args.action_dim
    if args.features == "none":
        overrides["use_world_features"] = False
    return cfg.replace(**overrides)


@dataclass(frozen=True)
class DistributedEnv:
    """Where this process sits in a torchrun job: ``rank`` of ``world_size``, ``local_rank`` on its node."""

    rank: int
    local_rank: int
    world_size: int


def distributed_env(environ: Mapping[str, str] | None = None) -> DistributedEnv | None:
    """The torchrun job this process belongs to, read from its environment; None outside one.

    torchrun sets ``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``.
    None when none of them is set, or when ``WORLD_SIZE`` is 1 (one process trains exactly as
    without torchrun).

    Raises:
        ValueError: only some of them are set, or they are not integers / out of range.

    Examples:
        >>> distributed_env({}) is None
        True
        >>> distributed_env({"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1", "MASTER_ADDR": "localhost",
        ...                  "MASTER_PORT": "29500"})
        DistributedEnv(rank=1, local_rank=1, world_size=2)
    """
    environ = os.environ if environ is None else environ
    present = [name for name in _TORCHRUN_ENV if name in environ]
    if not present:
        return None
    missing = [name for name in _TORCHRUN_ENV if name not in environ]
    if missing:
        raise ValueError(f"{', '.join(present)} set but not {', '.join(missing)}: launch distributed training with "
                         "`torchrun --nproc_per_node=P examples/train_riskworld.py ...`")  # fmt: skip
    try:
        world, rank, local = (int(environ[name]) for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"))
    except ValueError as error:
        raise ValueError(f"WORLD_SIZE, RANK and LOCAL_RANK must be integers ({error})") from None
    if world < 1 or not 0 <= rank < world or not 0 <= local < world:
        raise ValueError(f"inconsistent torchrun environment: RANK={rank}, LOCAL_RANK={local}, WORLD_SIZE={world}")
    return None if world == 1 else DistributedEnv(rank=rank, local_rank=local, world_size=world)


def resolve_device(name: str, world: DistributedEnv | None = None) -> torch.device:
    """The torch device of ``--device``; under torchrun ``cuda`` means ``cuda:LOCAL_RANK`` (one GPU per process).

    Raises:
        ValueError: an unknown device, CUDA asked for but unavailable, an explicit GPU index in a
            multi-process job, or fewer GPUs than local ranks.
    """
    try:
        device = torch.device(name)
    except RuntimeError as error:
        raise ValueError(f"--device {name!r}: {error}") from None
    if device.type != "cuda":
        return device
    if not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available (torch {torch.__version__})")
    if world is None:
        return device
    if device.index is not None:
        raise ValueError(f"--device {name}: under torchrun pass --device cuda (rank r uses cuda:LOCAL_RANK)")
    if world.local_rank >= torch.cuda.device_count():
        raise ValueError(f"LOCAL_RANK {world.local_rank} but only {torch.cuda.device_count()} GPU(s) on this node")
    return torch.device("cuda", world.local_rank)


def _seed(seed: int) -> None:
    random.seed(seed)
    torch.manual_seed(seed)


class _OnDevice(torch.nn.Module):
    # predict_clips feeds CPU windows and reads the outputs on the CPU: move them around a model on a GPU.
    def __init__(self, module: torch.nn.Module, device: torch.device):
        super().__init__()
        self.module, self.device = module, device

    def forward(self, tensordict):
        # only what predict_clips reads comes back (not the [B, N, H, D_h] beliefs)
        return self.module(tensordict.to(self.device)).select(keys.RISK_LOGIT, keys.OBJECT_MASK, keys.OBJECT_ID).to("cpu")


class _LossTerms(torch.nn.Module):
    # The loss's outputs as a plain dict: DDP looks for the output tensors its reducer hooks on in
    # lists, tuples and dicts only; with find_unused_parameters=True it would find none in a
    # TensorDict, take every parameter for unused and silently skip the gradient all-reduce.
    def __init__(self, loss_module: RiskWorldLoss):
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch) -> dict[str, torch.Tensor]:
        return dict(self.loss_module(batch).items())


@torch.no_grad()
def validate(model, loss_module, dataset: ClipDataset, data_dir: Path, batch_size: int,
             device: torch.device | str = "cpu") -> dict[str, float]:  # fmt: skip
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
        scores = predict_clips(model if on_cpu else _OnDevice(model, device), dataset, batch_size,
                               logged_actions=keys.EGO_FUTURE_ACTION in set(model.in_keys))  # fmt: skip
    except NonFiniteScoreError as error:
        raise NonFiniteTrainingError(f"validation: {error}; training stopped") from error
    eta, f1 = choose_threshold(scores, data_dir)
    model.train(was_training)
    return {"val_loss": total / max(count, 1), "val_f1": f1, "val_threshold": eta}


def _rng_state(train: ClipDataset, device: torch.device) -> dict:
    state = {"torch_rng": torch.get_rng_state(), "python_rng": list(_flat_py_state(random.getstate())),
             "sampler_rng": train.sampler.generator.get_state()}  # fmt: skip
    if device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, train: ClipDataset, device: torch.device) -> None:
    torch.set_rng_state(state["torch_rng"])
    random.setstate(_py_state(state["python_rng"]))
    train.sampler.generator.set_state(state["sampler_rng"])
    if device.type == "cuda" and "cuda_rng" in state:  # a CPU run's checkpoint has none
        torch.cuda.set_rng_state(state["cuda_rng"], device)


def _step_scalars(loss: torch.Tensor, losses, world: DistributedEnv | None, grad_norm: torch.Tensor) -> dict[str, float]:
    # One tensor, so that a torchrun job pays one all-reduce (and a GPU one sync) per step. The mean
    # over ranks is NaN when any rank's is, so every rank sees the same non-finite values and stops.
    names = [name for name in _LOGGED if name in losses]
    values = torch.stack([loss.detach().float(), *(losses[name].detach().float() for name in names),
                          grad_norm.detach().float().to(loss.device)])  # fmt: skip
    if world is not None:
        torch.distributed.all_reduce(values)
        values /= world.world_size
    return dict(zip(["loss", *names, "grad_norm"], values.tolist(), strict=True))


def _batch_clips(batch, dataset: ClipDataset) -> list[str]:
    """The names of the clips a batch of windows was drawn from (``keys.WINDOW_CLIP``)."""
    return sorted({dataset.clip_names[int(i)] for i in batch.get(keys.WINDOW_CLIP).tolist()})


def _take_step(train_step, model, optimizer, batch, *, step: int, dataset: ClipDataset, autocast,
               grad_clip: float, world: DistributedEnv | None) -> dict[str, float]:  # fmt: skip
    """Forward, backward, gradient clipping and, when the loss and gradients are finite, the optimiser step.

    Returns the step's scalars (mean over ranks). Raises :class:`NonFiniteTrainingError` naming
    ``step`` and the batch's clips on a non-finite input, loss or gradient norm (no weight changes).
    """
    try:
        with autocast:
            losses = train_step(batch)
            loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
    except NonFiniteInputError as error:
        raise NonFiniteTrainingError(f"step {step}: non-finite input ({error}) in a batch of clips "
                                     f"{_batch_clips(batch, dataset)}; training stopped") from error  # fmt: skip
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    # max_norm=inf: no clipping, but the total norm (for the finiteness check) all the same
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip if grad_clip > 0 else math.inf)
    scalars = _step_scalars(loss, losses, world, grad_norm)
    for what in ("loss", "grad_norm"):
        if not math.isfinite(scalars[what]):
            raise NonFiniteTrainingError(
                f"step {step}: non-finite {what.replace('_', ' ')} ({scalars[what]}) on a batch of clips "
                f"{_batch_clips(batch, dataset)}; training stopped before the optimiser step, no checkpoint written"
            )
    optimizer.step()
    return scalars


def _cpu_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: value.detach().cpu().clone() for name, value in model.state_dict().items()}


def main(argv: list[str] | None = None) -> Path:
    """Train; returns the path of the best checkpoint (``OUT/best.pt``).

    Under torchrun (``WORLD_SIZE`` > 1) every process runs this function; see the module docstring.
    """
    args = parse_args(argv)
    check_args(args)
    check_out(Path(args.out), resume=args.resume, overwrite=args.overwrite)
    world = distributed_env()
    device = resolve_device(args.device, world)
    if world is None:
        return _train(args, device, None)
    import torch.distributed as dist

    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=world.rank,
                            world_size=world.world_size, timeout=datetime.timedelta(minutes=args.dist_timeout),
                            device_id=device if device.type == "cuda" else None)  # fmt: skip
    try:
        return _train(args, device, world)
    finally:
        dist.destroy_process_group()


def _train(args: TrainArgs, device: torch.device, world: DistributedEnv | None) -> Path:
    from torchrl.record.loggers import get_logger
    from tqdm import tqdm

    rank, world_size = (0, 1) if world is None else (world.rank, world.world_size)
    is_main = rank == 0
    data_dir, out = Path(args.data), Path(args.out)
    cfg = make_config(args)
    # Rank r draws from seed + r (its own windows and noise); DDP gives every rank rank 0's initial
    # weights, so rank 0 starts exactly where a single-process run with --seed starts.
    _seed(args.seed + rank)
    features = None if args.features == "none" else args.features
    progress = args.progress and is_main
    train = ClipDataset.from_config(data_dir, cfg, split="train", seed=args.seed + rank, features=features,
                                    progress=progress)  # fmt: skip
    val = None  # only rank 0 validates
    if is_main:
        val = ClipDataset.from_config(data_dir, cfg, split="val", features=features, progress=progress)
    data_hash = dataset_hash(data_dir)
    # Only now, with the data read: a run that fails on its input leaves OUT as it was.
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        if args.overwrite:  # no best.pt of the earlier run next to this run's last.pt
            for path in check_out(out, resume=False, overwrite=True):
                path.unlink()

    model = make_riskworld(cfg)
    loss_module = RiskWorldLoss.from_config(model, cfg)
    if device.type != "cpu":
        loss_module.to(device)  # the model is its submodule
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    # P processes share an epoch: the same windows per epoch as one process, P × batch per step.
    steps_per_epoch = args.steps_per_epoch or max(1, math.ceil(train.num_frames / cfg.batch_size))
    steps_per_epoch = math.ceil(steps_per_epoch / world_size)
    warmup_steps = round(cfg.aux_warmup_epochs * steps_per_epoch)

    epoch, step, best_f1, best_threshold = 0, 0, None, cfg.threshold
    last_path, best_path = out / "last.pt", out / "best.pt"
    if args.resume:
        state = load_checkpoint(last_path)
        if state["data_hash"] != data_hash:
            raise ValueError(f"{last_path} was trained on another dataset (hash {state['data_hash']} != {data_hash})")
        if RiskWorldConfig.from_dict(state["config"]) != cfg.replace(epochs=state["config"]["epochs"]):
            raise ValueError(f"{last_path} has another config than the one asked for")
        extra = state["extra"]
        if extra.get("world_size", 1) != world_size:
            raise ValueError(f"{last_path} was written by {extra.get('world_size', 1)} process(es), this run has "
                             f"{world_size}: resume with the same number (steps per epoch depend on it)")  # fmt: skip
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        epoch, step = state["epoch"], state["step"]
        best_f1 = state["best_metric"]
        best_threshold = extra.get("best_threshold", state["threshold"])
        _set_rng_state(extra if world is None else extra["rank_rng"][rank], train, device)
        if is_main:
            print(f"resuming from {last_path}: epoch {epoch}, step {step}")

    if args.compile:  # in place: the optimiser, DDP and the checkpoints see the same parameters
        model.compile()
    train_step = loss_module
    if world is not None:
        from torch.nn.parallel import DistributedDataParallel

        # static_graph: the parameters the loss reaches depend on the config only; some ablations leave
        # some out (no relation attention: the ego encoder; no future supervision: the step head),
        # which DDP then finds once, in the first step, instead of searching the graph every step.
        device_ids = [device.index] if device.type == "cuda" else None
        train_step = DistributedDataParallel(_LossTerms(loss_module), device_ids=device_ids, static_graph=True)
    initial = _cpu_state(model) if args.dump_rank_params else None
    autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if args.amp == "bf16"
                else contextlib.nullcontext())  # fmt: skip

    logger = None
    if is_main:
        logger = get_logger(args.logger or None, logger_name=str(out / "logs"), experiment_name=args.exp_name)
    if logger is not None:
        hparams = {**cfg.to_dict(), **{f"train_{k}": v for k, v in dataclasses.asdict(args).items()}}
        if world is not None:
            hparams["train_world_size"] = world_size
        logger.log_hparams(hparams)

    model.train()
    while epoch < cfg.epochs:
        started = time.perf_counter()
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress)
        running = 0.0
        for _ in bar:
            loss_module.set_aux_scale(RiskWorldLoss.warmup_scale(step, warmup_steps))
            batch = train.sample(cfg.batch_size)
            if device.type != "cpu":
                batch = batch.to(device, non_blocking=True)
            scalars = _take_step(train_step, model, optimizer, batch, step=step + 1, dataset=train,
                                 autocast=autocast, grad_clip=args.grad_clip, world=world)  # fmt: skip
            step += 1
            running += scalars["loss"]
            bar.set_postfix(loss=f"{scalars['loss']:.4f}")
            if logger is not None:
                logger.log_scalar("train/loss", scalars["loss"], step=step)
                for name in _LOGGED:
                    if name in scalars:
                        logger.log_scalar(f"train/{name}", scalars[name], step=step)
        epoch += 1
        # Only rank 0 validates (one val pass, not P) and writes; the others wait at the collective below.
        metrics = validate(model, loss_module, val, data_dir, args.eval_batch_size, device) if is_main else None
        rng = _rng_state(train, device)  # after validation, as a run that goes on continues from there
        ranks_rng = None
        if world is not None:
            ranks_rng = [None] * world_size
            torch.distributed.all_gather_object(ranks_rng, rng)
        if is_main:
            seconds = time.perf_counter() - started
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(f"val/{name[4:]}", value, step=step)
                logger.log_scalar("epoch_seconds", seconds, step=step)
            improved = best_f1 is None or metrics["val_f1"] > best_f1
            if improved:
                best_f1, best_threshold = metrics["val_f1"], metrics["val_threshold"]
            extra = {**rng, "best_threshold": best_threshold, "val": metrics, "args": dataclasses.asdict(args),
                     "world_size": world_size}  # fmt: skip
            if ranks_rng is not None:
                extra["rank_rng"] = ranks_rng
            common = dict(model=model, optimizer=optimizer, config=cfg, epoch=epoch, step=step, best_metric=best_f1,
                          data_hash=data_hash, extra=extra)  # fmt: skip
            if improved:
                save_checkpoint(best_path, threshold=metrics["val_threshold"], **common)
            save_checkpoint(last_path, threshold=metrics["val_threshold"], **common)
            print(f"epoch {epoch}/{cfg.epochs}: train loss {running / steps_per_epoch:.4f}, val loss "
                  f"{metrics['val_loss']:.4f}, val F1 {metrics['val_f1']:.3f} at η={metrics['val_threshold']:.2f}"
                  f"{' (best)' if improved else ''}, {seconds:.1f} s")  # fmt: skip
        if world is not None:
            torch.distributed.barrier()  # every rank returns / resumes only once rank 0's checkpoints exist
    if args.dump_rank_params:
        save_atomic(out / f"rank{rank}.pt", {"rank": rank, "world_size": world_size, "step": step,
                                              "initial": initial, "final": _cpu_state(model)})  # fmt: skip
    return best_path


def _flat_py_state(state):
    # random.getstate() -> (version, tuple of 625 ints, gauss_next): plain ints for weights_only loading.
    version, internal, gauss = state
    return [version, *internal, gauss if gauss is not None else "none"]


def _py_state(flat):
    version, *internal, gauss = flat
    return version, tuple(internal), None if gauss == "none" else gauss
