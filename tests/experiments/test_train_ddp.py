"""Distributed (DDP) training: the torchrun environment, and two CPU processes that end with the same
weights."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from torchrl_riskworld import make_riskworld
from torchrl_riskworld.checkpoint import load_checkpoint
from torchrl_riskworld.distributed import DistributedEnv, distributed_env
from torchrl_riskworld.experiments import train as training
from torchrl_riskworld.testing import make_dummy_dataset

ROOT = Path(__file__).resolve().parents[2]
TORCHRUN = {
    "WORLD_SIZE": "2",
    "RANK": "1",
    "LOCAL_RANK": "1",
    "MASTER_ADDR": "127.0.0.1",
    "MASTER_PORT": "29500",
}


def test_no_torchrun_environment_is_a_single_process():
    assert distributed_env({}) is None
    assert distributed_env({**TORCHRUN, "WORLD_SIZE": "1", "RANK": "0", "LOCAL_RANK": "0"}) is None
    assert distributed_env(TORCHRUN) == DistributedEnv(rank=1, local_rank=1, world_size=2)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"MASTER_PORT": None}, "set but not MASTER_PORT: launch distributed training with `torchrun"),
        ({"WORLD_SIZE": None, "MASTER_ADDR": None}, "set but not WORLD_SIZE, MASTER_ADDR"),
        ({"RANK": "2"}, "RANK=2, LOCAL_RANK=1, WORLD_SIZE=2"),
        ({"LOCAL_RANK": "-1"}, "LOCAL_RANK=-1"),
        ({"RANK": "one"}, "must be integers"),
    ],
)
def test_inconsistent_torchrun_environment_is_refused(changes, message):
    environ = {k: v for k, v in {**TORCHRUN, **changes}.items() if v is not None}
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        distributed_env(environ)


@pytest.mark.slow
@pytest.mark.skipif(
    not (dist.is_available() and dist.is_gloo_available()), reason="torch.distributed with gloo"
)
def test_two_cpu_processes_end_with_the_same_weights(tmp_path):
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    out = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        "-m",
        "torchrl_riskworld.experiments.train",
        "--data",
        str(data),
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--steps-per-epoch",
        "3",
        "--batch-size",
        "4",
        "--epochs",
        "1",
        "--no-progress",
        "--dump-rank-params",
    ]
    environ = {k: v for k, v in os.environ.items() if k not in TORCHRUN}  # even if pytest runs under torchrun
    result = subprocess.run(
        command,
        cwd=ROOT,
        env={**environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    assert result.stdout.count("epoch 1/1:") == 1  # only rank 0 reports (and logs, and saves)

    dumps = [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(2)]
    assert [(d["rank"], d["world_size"], d["step"]) for d in dumps] == [
        (0, 2, 2),
        (1, 2, 2),
    ]  # ceil(3 / 2) steps
    first, second = dumps
    for name, value in first["final"].items():
        assert torch.equal(second["final"][name], value), name  # averaged gradients, identical steps
        assert torch.equal(second["initial"][name], first["initial"][name]), name
    cfg = training.make_config(training.parse_args(["--data", "D", "--preset", "tiny", "--batch-size", "4"]))
    model = make_riskworld(cfg)  # the state dict's entries that are no parameters (persistent buffers)
    buffers = set(model.state_dict()) - {name for name, _ in model.named_parameters()}
    unchanged = {name for name, value in first["final"].items() if torch.equal(value, first["initial"][name])}
    assert unchanged == buffers  # every parameter moved
    # Rank 1 was seeded with seed + 1 but starts from rank 0's weights: those of a --seed 0 single process.
    torch.manual_seed(0)
    reference = make_riskworld(cfg).state_dict()
    assert all(torch.equal(second["initial"][name], value) for name, value in reference.items())

    last = load_checkpoint(out / "last.pt")  # written by rank 0
    assert (last["epoch"], last["step"], last["extra"]["world_size"]) == (1, 2, 2)
    assert all(torch.equal(last["model"][name], value) for name, value in first["final"].items())
    samplers = [state["sampler_rng"] for state in last["extra"]["rank_rng"]]
    assert len(samplers) == 2 and not torch.equal(*samplers)  # each rank its own window stream
    assert torch.equal(samplers[0], last["extra"]["sampler_rng"])
