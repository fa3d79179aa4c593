"""A user's error on the command line is one line ``prog: error: ...`` and exit status 2; ``--debug`` shows
the traceback."""

import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_riskworld.checkpoint import CheckpointError
from torchrl_riskworld.cli import refuse_existing, run_main

ROOT = Path(__file__).resolve().parents[1]


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, cwd=cwd, timeout=300)


def _one_line(result: subprocess.CompletedProcess, prog: str, *needles: str) -> str:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith(f"{prog}: error: "), result.stderr
    assert all(needle in line for needle in needles), line
    return line


# --- run_main, in process -------------------------------------------------------------------------


def _raises(error: BaseException):
    def main(argv):
        raise error

    return main


@pytest.mark.parametrize(
    "error",
    [
        FileNotFoundError("data/x: no such dataset directory"),
        ValueError("--lr nan"),
        CheckpointError("a.pt: not a RiskWorld checkpoint"),
        ImportError("no sklearn"),
    ],
)
def test_a_user_error_is_one_line_and_exit_2(error, capsys):
    with pytest.raises(SystemExit) as exited:
        run_main(_raises(error), [], prog="cmd")
    assert exited.value.code == 2
    assert capsys.readouterr().err == f"cmd: error: {error}\n"


def test_a_system_error_names_the_path(tmp_path, capsys):
    def main(argv):
        open(tmp_path / "missing.json")

    with pytest.raises(SystemExit):
        run_main(main, [], prog="cmd")
    assert capsys.readouterr().err == f"cmd: error: {tmp_path / 'missing.json'}: No such file or directory\n"


def test_debug_lets_the_traceback_through_and_main_never_sees_the_flag():
    seen = []

    def main(argv):
        seen.append(argv)
        raise FileNotFoundError("nowhere")

    with pytest.raises(FileNotFoundError, match="nowhere"):
        run_main(main, ["--data", "x", "--debug"], prog="cmd")
    assert seen == [["--data", "x"]]


def test_a_bug_keeps_its_traceback_and_a_failure_exits_1(capsys):
    with pytest.raises(KeyError):
        run_main(_raises(KeyError("bug")), [], prog="cmd")
    with pytest.raises(SystemExit) as exited:
        run_main(_raises(RuntimeError("step 3: NaN")), [], prog="cmd", failures=(RuntimeError,))
    assert exited.value.code == 1 and capsys.readouterr().err == "cmd: error: step 3: NaN\n"
    assert run_main(lambda argv: 7, [], prog="cmd") == 7


def test_refuse_existing(tmp_path):
    refuse_existing(None, force=False)
    refuse_existing(tmp_path / "new", force=False)
    refuse_existing(tmp_path, force=False)  # empty
    (tmp_path / "metrics.json").write_text("{}")
    with pytest.raises(FileExistsError, match=r"^out='.*' is not empty: pass force=True to replace"):
        refuse_existing(tmp_path, force=False)
    with pytest.raises(FileExistsError, match=r"^predictions='.*metrics.json' exists"):
        refuse_existing(tmp_path / "metrics.json", force=False, option="predictions")
    refuse_existing(tmp_path, force=True)


def test_a_refused_output_names_the_python_argument_from_python_and_the_flag_on_the_command_line(
    tmp_path, capsys
):
    # The README's run_evaluation after the command line's run: Python names force=True, the command --force.
    from torchrl_riskworld.evaluation.__main__ import EvaluateArgs, main, run_evaluation

    (tmp_path / "metrics.json").write_text("{}")
    args = EvaluateArgs(checkpoint=str(tmp_path / "best.pt"), data=str(tmp_path), out=str(tmp_path))
    with pytest.raises(FileExistsError) as refused:
        run_evaluation(args)
    assert (
        str(refused.value) == f"out={str(tmp_path)!r} is not empty: pass force=True to replace what is there"
    )
    with pytest.raises(SystemExit):
        run_main(main, ["--checkpoint", args.checkpoint, "--data", args.data, "--out", args.out], prog="eval")
    assert capsys.readouterr().err == (
        f"eval: error: --out {tmp_path} is not empty: pass --force to replace what is there\n"
    )


# --- the commands, as a new user runs them ---------------------------------------------------------


def test_train_without_data_is_one_line_and_creates_nothing(tmp_path):
    script = ["-m", "torchrl_riskworld.experiments", "train"]
    result = _run([*script, "--data", "does/not/exist"], tmp_path)
    _one_line(
        result, "python -m torchrl_riskworld.experiments train", "does/not/exist", "no such dataset directory"
    )
    assert list(tmp_path.iterdir()) == []  # no runs/train left behind
    debug = _run([*script, "--data", "does/not/exist", "--debug"], tmp_path)
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "does/not/exist" in debug.stderr


@pytest.mark.parametrize(
    "option",
    [
        ["--steps-per-epoch", "-3"],
        ["--grad-clip", "nan"],
        ["--lr", "inf"],
        ["--epochs", "0"],
        ["--batch-size", "0"],
        ["--logger", "nope"],
    ],
)
def test_train_refuses_bad_options_before_reading_data(tmp_path, option):
    # --data does not exist: a message about the option shows it was checked first
    result = _run(
        ["-m", "torchrl_riskworld.experiments.train", "--data", "does/not/exist", *option], tmp_path
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert option[0] in result.stderr.strip().splitlines()[-1] and "does/not/exist" not in result.stderr


def test_a_corrupt_checkpoint_is_one_line_for_every_command_that_reads_one(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    commands = {
        "python -m torchrl_riskworld.evaluation": [
            "-m",
            "torchrl_riskworld.evaluation",
            "--checkpoint",
            str(bad),
            "--data",
            str(tmp_path),
        ],
        "python -m torchrl_riskworld.experiments.calibration": [
            "-m",
            "torchrl_riskworld.experiments.calibration",
            "--checkpoint",
            str(bad),
            "--data",
            str(tmp_path),
        ],
        "imagination_agent.py": [
            str(ROOT / "examples" / "imagination_agent.py"),
            "--checkpoint",
            str(bad),
            "--out",
            str(tmp_path / "out"),
            "--no-progress",
        ],
    }
    for prog, argv in commands.items():
        _one_line(_run(argv, tmp_path), prog, "bad.pt")


def test_metrics_and_baselines_without_their_inputs(tmp_path):
    _one_line(
        _run(
            ["-m", "torchrl_riskworld.evaluation.metrics", "--predictions", "nope", "--metadata", "."],
            tmp_path,
        ),
        "python -m torchrl_riskworld.evaluation.metrics",
        "nope",
    )
    _one_line(
        _run(["-m", "torchrl_riskworld.evaluation.baselines", "--data", "nope"], tmp_path),
        "python -m torchrl_riskworld.evaluation.baselines",
        "nope",
    )
