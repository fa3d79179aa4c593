"""NaN stops training: the step and the batch's clips are named, no weight moves, no checkpoint is written."""

import contextlib
import math
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import load_checkpoint
from torchrl_riskworld.data import ClipDataset
from torchrl_riskworld.data.clip_format import CorruptClipError
from torchrl_riskworld.experiments import train as training
from torchrl_riskworld.experiments.__main__ import main as experiments_main
from torchrl_riskworld.testing import make_dummy_dataset

DATASET = SimpleNamespace(clip_names=["clip-a", "clip-b", "clip-c"])


def _batch(clips):
    return TensorDict({keys.WINDOW_CLIP: torch.tensor(clips)}, batch_size=[len(clips)])


def _step(loss_of, step=7):
    weight = torch.nn.Parameter(torch.ones(3))
    model = torch.nn.ParameterList([weight])
    optimizer = torch.optim.SGD(model.parameters(), lr=1.0)
    with pytest.raises(training.NonFiniteTrainingError) as error:
        training._take_step(
            lambda batch: {"loss_obj": loss_of(weight)},
            model,
            optimizer,
            _batch([2, 0, 2]),
            step=step,
            dataset=DATASET,
            autocast=contextlib.nullcontext(),
            grad_clip=0.0,
            world=None,
        )
    assert torch.equal(weight.detach(), torch.ones(3))  # no optimiser step
    return str(error.value)


def test_non_finite_loss_stops_before_the_optimiser_step():
    message = _step(lambda w: (w * math.nan).sum())
    assert message.startswith("step 7: non-finite loss (nan)") and "['clip-a', 'clip-c']" in message


def test_non_finite_gradient_of_a_finite_loss_stops_too():
    # forward 0, backward NaN: the sqrt branch is not taken, but its gradient is NaN * 0
    message = _step(lambda w: torch.where(w > 100, torch.sqrt(w - 200), torch.zeros_like(w)).sum(), step=3)
    assert message.startswith("step 3: non-finite grad norm (nan)") and "['clip-a', 'clip-c']" in message


def _nan_speed(name, clip):
    clip.get(keys.CLIP_EGO_SPEED).fill_(math.nan)


def test_nan_in_the_data_is_refused_before_it_is_written(tmp_path):
    # The clip validator refuses non-finite values (tests/data/test_faults.py covers the loading side).
    with pytest.raises(CorruptClipError, match=r"'ego_track/speed' holds nan"):
        make_dummy_dataset(tmp_path / "poisoned", num_frames=24, corrupt=_nan_speed)


@pytest.mark.slow
def test_nan_in_a_batch_stops_training_with_the_step_and_no_new_checkpoint(tmp_path, monkeypatch, capsys):
    # A NaN that reaches a batch all the same (a transform, a bad feature cache read without digests ...).
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    out = tmp_path / "run"
    common = [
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
        "--no-progress",
        "--logger",
        "",
    ]
    training.main([*common, "--epochs", "1"])
    before = {name: (out / name).read_bytes() for name in ("best.pt", "last.pt")}
    clean_sample = ClipDataset.sample

    def poisoned_sample(self, batch_size=None):
        batch = clean_sample(self, batch_size)
        batch.get(keys.EGO_STATE)[..., 0] = math.nan
        return batch

    monkeypatch.setattr(ClipDataset, "sample", poisoned_sample)
    argv = [*common, "--epochs", "2", "--resume"]
    with pytest.raises(
        training.NonFiniteTrainingError,
        match=r"^step 4: non-finite input .*NaN.* in a batch of "
        r"clips \['dummy-",
    ):
        training.main(argv)
    assert {name: (out / name).read_bytes() for name in before} == before  # no new best.pt (nor last.pt)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exited:  # the command exits with status 1 and the message (one line)
        experiments_main(["train", *argv])
    assert exited.value.code == 1
    assert capsys.readouterr().err.startswith(
        "python -m torchrl_riskworld.experiments train: error: step 4: non-finite"
    )


# --- never overwrite, options checked first -----------------------------------------------------------


def test_an_out_holding_a_run_is_refused_before_the_data_is_read(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "best.pt").write_bytes(b"an earlier run's 300-step checkpoint")
    argv = ["--data", str(tmp_path / "missing"), "--out", str(out), "--preset", "tiny", "--logger", ""]
    with pytest.raises(
        FileExistsError, match=r"holds an earlier run \(best.pt\): pass --resume .* --overwrite"
    ):
        training.main(argv)
    with pytest.raises(ValueError, match="pass one of them"):
        training.main([*argv, "--resume", "--overwrite"])
    with pytest.raises(ValueError, match="no such dataset directory"):  # --overwrite goes on, to the data ...
        training.main([*argv, "--overwrite"])
    assert (
        out / "best.pt"
    ).read_bytes() == b"an earlier run's 300-step checkpoint"  # ... having deleted nothing
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="is a file"):
        training.main(["--data", str(tmp_path), "--out", str(tmp_path / "file")])


@pytest.mark.parametrize(
    "option, match",
    [
        (["--steps-per-epoch", "-3"], "--steps-per-epoch must be >= 1, got -3"),
        (["--steps-per-epoch", "0"], "--steps-per-epoch must be >= 1"),
        (["--grad-clip", "nan"], "--grad-clip must be a finite number > 0, got nan"),
        (["--grad-clip", "0"], "--grad-clip must be a finite number > 0"),
        (["--grad-clip", "inf"], "--grad-clip must be a finite number > 0"),
        (["--epochs", "0"], "--epochs must be >= 1"),
        (["--batch-size", "-1"], "--batch-size must be >= 1"),
        (["--lr", "nan"], "--lr must be a finite number > 0"),
        (["--lr", "0"], "--lr must be a finite number > 0"),
        (["--weight-decay", "-0.1"], "--weight-decay must be a finite number >= 0"),
        (["--eval-batch-size", "0"], "--eval-batch-size must be >= 1"),
        (["--dist-timeout", "0"], "--dist-timeout must be >= 1"),
    ],
)
def test_every_numeric_option_is_checked_before_the_data_is_read(tmp_path, option, match):
    with pytest.raises(ValueError, match=match):
        training.main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "run"), *option])
    assert not (tmp_path / "run").exists()


def test_an_unknown_logger_is_refused(capsys):
    with pytest.raises(SystemExit):
        training.parse_args(["--data", "D", "--logger", "tensorbord"])
    assert "invalid choice: 'tensorbord'" in capsys.readouterr().err


@pytest.mark.slow
def test_a_second_run_never_replaces_the_first_without_overwrite(tmp_path):
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    out = tmp_path / "run"
    common = [
        "--data",
        str(data),
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--batch-size",
        "4",
        "--epochs",
        "1",
        "--no-progress",
        "--logger",
        "",
    ]
    training.main([*common, "--steps-per-epoch", "3"])
    first = (out / "best.pt").read_bytes()
    with pytest.raises(FileExistsError, match="holds an earlier run"):
        training.main([*common, "--steps-per-epoch", "1"])
    assert (out / "best.pt").read_bytes() == first
    training.main([*common, "--steps-per-epoch", "1", "--overwrite"])
    assert load_checkpoint(out / "best.pt")["step"] == 1 and load_checkpoint(out / "last.pt")["step"] == 1


@pytest.mark.slow
def test_compile_trains_and_writes_checkpoints_an_eager_model_loads(tmp_path, monkeypatch):
    from torchrl_riskworld import make_riskworld
    from torchrl_riskworld.config import RiskWorldConfig

    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    compiled, real = [], torch.compile

    def tracing_only(fn, *args, **kwargs):  # the tracing-only backend: seconds, not minutes of codegen
        compiled.append(kwargs)
        return real(fn, *args, **{**kwargs, "backend": "eager"})

    monkeypatch.setattr(torch, "compile", tracing_only)
    torch._dynamo.reset()
    training.main(
        [
            "--data",
            str(data),
            "--out",
            str(tmp_path / "run"),
            "--preset",
            "tiny",
            "--epochs",
            "1",
            "--steps-per-epoch",
            "2",
            "--batch-size",
            "4",
            "--no-progress",
            "--logger",
            "",
            "--compile",
        ]
    )
    torch._dynamo.reset()
    assert compiled == [{"fullgraph": True}]
    state = load_checkpoint(tmp_path / "run" / "best.pt")
    assert state["extra"]["args"]["compile"] is True
    model = make_riskworld(RiskWorldConfig.from_dict(state["config"]))
    model.load_state_dict(state["model"])  # the same keys as an eager model's
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())
