"""Where a process sits in a ``torchrun`` job, the device it trains on, and its process group.

Examples:
    >>> distributed_env({}) is None  # not launched by torchrun: one process
    True
    >>> resolve_device("cpu")
    device(type='cpu')
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass

import torch

# What torchrun (torch.distributed.run) sets in every worker's environment.
_TORCHRUN_ENV = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")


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
        raise ValueError(
            f"{', '.join(present)} set but not {', '.join(missing)}: launch distributed training with "
            "`torchrun --nproc_per_node=P -m torchrl_riskworld.experiments.train ...`"
        )
    try:
        world, rank, local = (int(environ[name]) for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"))
    except ValueError as error:
        raise ValueError(f"WORLD_SIZE, RANK and LOCAL_RANK must be integers ({error})") from None
    if world < 1 or not 0 <= rank < world or not 0 <= local < world:
        raise ValueError(
            f"inconsistent torchrun environment: RANK={rank}, LOCAL_RANK={local}, WORLD_SIZE={world}"
        )
    return None if world == 1 else DistributedEnv(rank=rank, local_rank=local, world_size=world)


def resolve_device(name: str, world: DistributedEnv | None = None) -> torch.device:
    """The torch device of ``--device``; under torchrun ``cuda`` means ``cuda:LOCAL_RANK`` (one GPU per
    process).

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
        raise ValueError(
            f"LOCAL_RANK {world.local_rank} but only {torch.cuda.device_count()} GPU(s) on this node"
        )
    return torch.device("cuda", world.local_rank)


@contextmanager
def process_group(
    world: DistributedEnv | None, device: torch.device, *, timeout_minutes: int = 60
) -> Iterator[None]:
    """The job's process group for a block (NCCL on CUDA, gloo on CPU); nothing when ``world`` is None."""
    if world is None:
        yield
        return
    import torch.distributed as dist

    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(
        "nccl" if device.type == "cuda" else "gloo",
        rank=world.rank,
        world_size=world.world_size,
        timeout=datetime.timedelta(minutes=timeout_minutes),
        device_id=device if device.type == "cuda" else None,
    )
    try:
        yield
    finally:
        dist.destroy_process_group()
