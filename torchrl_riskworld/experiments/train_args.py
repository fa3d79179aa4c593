"""The training command line, importable without torch: :class:`TrainArgs` and :func:`parse_args`.

``python -m torchrl_riskworld.experiments train --help`` (and a wrong flag) is answered from here before
the recipe, and torch with it, is imported; :mod:`torchrl_riskworld.experiments.train` runs what it parses
and re-exports both names.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from torchrl_riskworld import keys
from torchrl_riskworld.cli import dataclass_parser
from torchrl_riskworld.config import ABLATIONS

__all__ = ["LOGGERS", "TrainArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.experiments train"
#: The command's --help text: the recipe in a few lines and how it is run.
DESCRIPTION = """The RiskWorld training recipe: config, data, model, loss, optimiser, loop, checkpoint.

    # ~1 min
    python -m torchrl_riskworld.experiments train --data runs/demo/data --out runs/tiny --preset tiny
    torchrun --nproc_per_node=2 -m torchrl_riskworld.experiments.train --data runs/demo/data --out runs/ddp

From Python: ``train_riskworld(TrainArgs(data=..., out=..., preset="tiny"))``. Every field of TrainArgs is a
flag; the recipe, its checkpoints, resuming and distributed training: ``docs/training.md``.
"""

# Values of --logger: torchrl.record.loggers.get_logger's types, '' for none.
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "trackio", "")


def _arg(default, help: str, **kwargs):
    return field(default=default, metadata={"help": help, **kwargs})


@dataclass
class TrainArgs:
    """Training options; every field is a command-line flag (``--field-name``)."""

    data: str = _arg(dataclasses.MISSING, "dataset directory (clips/, split.json, metadata)")
    out: str = _arg("runs/train", "output directory: last.pt, best.pt, logs/")
    preset: str = _arg(
        "paper",
        "config preset: 'paper' (the paper's sizes) or 'tiny' (seconds on a CPU)",
        choices=("paper", "tiny"),
    )
    ablation: str = _arg(
        "full",
        "the paper's Table 3 variant to train (a key of torchrl_riskworld.ABLATIONS)",
        choices=tuple(ABLATIONS),
    )
    features: str = _arg(
        "none", "feature-cache tag to read, or 'none' (no world features: use_world_features=False)"
    )
    action_dim: int = _arg(
        0,
        "A: width of the ego action ('ego', 'future_action') an action-conditioned "
        "rollout reads (RiskWorldConfig.action_dim; 0: the paper's model; the windows "
        "carry keys.EGO_ACTION_FIELDS)",
        choices=(0, len(keys.EGO_ACTION_FIELDS)),
    )
    position_decoding: str | None = _arg(
        None,
        "how the step head decodes positions: 'absolute' (from h_k alone, the paper's equation) or "
        "'kinematic' (a residual on the object's constant-velocity track) (default: the preset's)",
        choices=("absolute", "kinematic"),
    )
    prior_training: str | None = _arg(
        None,
        "how the rollout's prior is trained: 'z0' (the paper's: posterior and KL at k = 0 only) or "
        "'filtered' (Dreamer / PlaNet style: in training, a posterior filters the logged future at every "
        "step, with a KL at each; inference runs the prior alone) (default: the preset's, z0)",
        choices=("z0", "filtered"),
    )
    overshooting: int | None = _arg(
        None,
        "D: PlaNet's latent overshooting over distances 2..D, with --prior-training filtered (0: off) "
        "(default: the preset's, 0)",
    )
    override: list[str] = field(
        default_factory=list,
        metadata={
            "help": "RiskWorldConfig fields to set after the preset and the flags above, as NAME=VALUE "
            "(e.g. --override lambda_xy=0.5 history_len=16)",
            "nargs": "*",
            "metavar": "NAME=VALUE",
        },
    )
    epochs: int | None = _arg(None, "epochs (default: the preset's, 10 for paper)")
    horizon: int | None = _arg(
        None, "rollout steps H (default: the preset's, 60 = 3 s for paper, 8 for tiny)"
    )
    batch_size: int | None = _arg(
        None, "windows per step and per process (default: the preset's, 64 for paper)"
    )
    lr: float | None = _arg(None, "AdamW learning rate (default: the preset's, 1e-4)")
    weight_decay: float | None = _arg(None, "AdamW weight decay (default: the preset's)")
    lr_schedule: str | None = _arg(
        None,
        "learning-rate schedule over the whole run: 'constant' or 'cosine' (decays to lr / 10 at the last "
        "step) (default: the preset's)",
        choices=("constant", "cosine"),
    )
    steps_per_epoch: int | None = _arg(
        None,
        "optimiser steps per epoch of one process (default: train frames / "
        "batch size); P torchrun processes take ceil(S / P) each",
    )
    max_steps: int | None = _arg(
        None,
        "the run's budget of optimiser steps in all, whatever epoch they fall in: the epoch that reaches "
        "it is cut short and validated and checkpointed like a full one (default: epochs x steps per epoch)",
    )
    eval_batch_size: int = _arg(256, "windows per forward during validation")
    prefetch: int = _arg(
        0,
        "batches of windows built ahead in a background thread while the model computes "
        "(data.prefetch_calls; 0: built in series, between steps)",
    )
    threads: int | None = _arg(
        None,
        "torch intra-op threads while training (default: torch's, one per core; fewer leave cores to "
        "other work on a shared machine)",
    )
    grad_clip: float = _arg(
        10.0, "max gradient norm (finite, > 0; a large value such as 1e9 leaves the gradients as they are)"
    )
    seed: int = _arg(0, "seed of torch, Python and the window sampler (rank r of a torchrun job: seed + r)")
    resume: bool = _arg(False, "continue from OUT/last.pt (same epoch, step, optimiser and RNG state)")
    overwrite: bool = _arg(
        False,
        "start afresh in an OUT that holds a run's checkpoints, deleting its last.pt and "
        "best.pt (without it, or --resume, such an OUT is refused)",
    )
    device: str = _arg("cpu", "torch device: cpu, cuda or cuda:I (under torchrun, cuda is cuda:LOCAL_RANK)")
    amp: str = _arg(
        "none",
        "mixed precision of the training forward and loss: none or bf16 (bfloat16 autocast)",
        choices=("none", "bf16"),
    )
    compile: bool = _arg(
        False,
        "torch.compile the model (fullgraph, on its dense path: every candidate slot "
        "computed; docs/training.md, 'Compile'); the first steps wait for the compiler",
    )
    dist_timeout: int = _arg(60, "torchrun jobs: minutes a collective waits, e.g. for rank 0's validation")
    dump_rank_params: bool = _arg(
        False,
        "write OUT/rank{r}.pt: every process's weights at the start and the end "
        "(to check that the ranks of a torchrun job agree)",
    )
    logger: str = _arg(
        "csv", "TorchRL logger type: csv, tensorboard, wandb, mlflow, trackio or '' (none)", choices=LOGGERS
    )
    exp_name: str = _arg("riskworld", "experiment name of the logger")
    keep_epochs: bool = _arg(
        False,
        "also keep every epoch's checkpoint as OUT/epoch{E}.pt (for learning curves: "
        "examples/learning_curve.py)",
    )
    progress: bool = _arg(True, "show tqdm progress bars")


def parse_args(argv: list[str] | None = None) -> TrainArgs:
    """A :class:`TrainArgs` from command-line flags built from its fields."""
    parser = dataclass_parser(
        TrainArgs, prog="python -m torchrl_riskworld.experiments train", description=DESCRIPTION
    )
    return TrainArgs(**vars(parser.parse_args(argv)))
