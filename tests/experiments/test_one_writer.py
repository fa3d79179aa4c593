"""One writer per run directory: every command that writes into an ``--out`` takes its writer lock first.

A second writer on the same ``--out`` is refused before it reads or writes anything: one line naming the
holder (pid and command), exit status 2, and nothing of its own left in the directory. The holder here is a
second lock object in this process (to the kernel the same as another process: ``flock`` locks belong to
open files); tests/data/test_lock.py has a holder in another process, killed.
"""

import importlib
import os

import pytest

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.lock import DirectoryLock, LockHeld, is_lock_file, writing_into
from torchrl_riskworld.experiments.train import TrainArgs, train_riskworld
from torchrl_riskworld.testing import make_dummy_dataset

# command module -> its arguments besides --out (paths that need not exist: the lock refuses first)
COMMANDS = {
    "torchrl_riskworld.experiments.train": ["--data", "DATA", "--preset", "tiny"],
    "torchrl_riskworld.evaluation.__main__": ["--checkpoint", "CKPT", "--data", "DATA"],
    "torchrl_riskworld.evaluation.baselines": ["--data", "DATA"],
    "torchrl_riskworld.evaluation.forecast": ["--checkpoint", "CKPT", "--data", "DATA"],
    "torchrl_riskworld.experiments.analysis": ["--checkpoint", "CKPT", "--data", "DATA"],
    "torchrl_riskworld.experiments.calibration": [
        "--checkpoint",
        "CKPT",
        "--data",
        "DATA",
        "--num-samples",
        "2",
    ],
    "torchrl_riskworld.experiments.decision_space": ["--checkpoint", "CKPT", "--data", "DATA"],
    "torchrl_riskworld.experiments.planning": ["--scenarios", "1"],
    "torchrl_riskworld.data.export_riskbench": ["--data", "DATA"],
    "torchrl_riskworld.data.generate": ["--clips-per-type", "1", "--no-progress"],
}


def _exit_status(module, argv):
    # A command as its __main__ runs it: run_main turns a user error into one line and SystemExit(2);
    # generate and export_riskbench report theirs themselves and return the status.
    try:
        return run_main(importlib.import_module(module).main, argv, prog="cmd")
    except SystemExit as exit:
        return exit.code


@pytest.mark.parametrize("module", sorted(COMMANDS))
def test_a_second_writer_on_one_out_is_refused_naming_the_holder(module, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "earlier").mkdir(parents=True)  # the holder's work so far
    with DirectoryLock(out):
        assert _exit_status(module, [*COMMANDS[module], "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert f"another run is writing here (pid {os.getpid()}, command '" in err, err
    assert sorted(path.name for path in out.iterdir() if not is_lock_file(path)) == ["earlier"]


def test_two_training_runs_on_one_out_do_not_mix(tmp_path, capsys):
    # The second seed into the same --out is refused instead of writing last.pt over the first's.
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    out = tmp_path / "run"

    def args(seed):
        return TrainArgs(
            data=str(data),
            out=str(out),
            preset="tiny",
            epochs=1,
            steps_per_epoch=1,
            batch_size=4,
            seed=seed,
            progress=False,
            logger="",
            threads=1,
        )

    with DirectoryLock(out), pytest.raises(LockHeld, match=rf"pid {os.getpid()}"):
        train_riskworld(args(1))  # as if seed 0 were training there
    assert not (out / "last.pt").exists()
    # A command that writes into the same folder through the library (one writer calling another) holds
    # the lock once: no refusal of itself.
    with writing_into(out):
        best = train_riskworld(args(0))
    assert best == out / "best.pt" and best.is_file()
