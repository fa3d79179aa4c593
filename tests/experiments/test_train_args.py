import dataclasses
import subprocess
import sys

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig
from torchrl_riskworld.checkpoint import dataset_hash, load_checkpoint, model_from_checkpoint
from torchrl_riskworld.experiments import train as training
from torchrl_riskworld.testing import make_dummy_dataset


def test_args_have_help_and_defaults():
    args = training.parse_args(
        ["--data", "D", "--preset", "tiny", "--epochs", "3", "--no-progress", "--lr", "3e-4"]
    )
    assert (args.preset, args.epochs, args.progress, args.lr, args.batch_size) == (
        "tiny",
        3,
        False,
        3e-4,
        None,
    )
    paper = training.make_config(training.parse_args(["--data", "D"]))
    assert (paper.lr, paper.batch_size, paper.epochs, paper.aux_warmup_epochs) == (1e-4, 64, 10, 2.0)
    assert not paper.use_world_features  # --features none
    assert all(f.metadata.get("help") for f in dataclasses.fields(training.TrainArgs))


@pytest.mark.parametrize("name", ["deterministic_gru", "no_future_rollout", "no_relation_attention"])
def test_ablation_flag_selects_the_variant(name):
    cfg = training.make_config(training.parse_args(["--data", "D", "--preset", "tiny", "--ablation", name]))
    assert cfg == RiskWorldConfig.tiny().ablate(name).replace(use_world_features=False)


def test_horizon_flag_overrides_the_preset():
    cfg = training.make_config(training.parse_args(["--data", "D", "--preset", "tiny", "--horizon", "60"]))
    assert cfg == RiskWorldConfig.tiny(horizon=60, use_world_features=False)


def test_unknown_ablation_is_refused(capsys):
    with pytest.raises(SystemExit):
        training.parse_args(["--data", "D", "--ablation", "no_such_variant"])
    assert "invalid choice" in capsys.readouterr().err


def test_command_help_runs():
    command = [sys.executable, "-m", "torchrl_riskworld.experiments", "train", "--help"]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "--steps-per-epoch" in result.stdout and "--resume" in result.stdout


@pytest.mark.slow
def test_train_resume_and_checkpoints(tmp_path):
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
    ]
    best = training.main([*common, "--epochs", "2"])
    assert best == out / "best.pt" and best.is_file() and (out / "last.pt").is_file()
    last = load_checkpoint(out / "last.pt")
    assert (last["epoch"], last["step"]) == (2, 6)
    assert 0.0 < last["threshold"] < 1.0 and last["data_hash"] == dataset_hash(data)
    assert last["optimizer"] is not None and "val" in last["extra"]
    model, cfg, eta = model_from_checkpoint(best)
    assert 0.0 < eta < 1.0 and not cfg.use_world_features and not model.training
    csvs = list((out / "logs").rglob("*.csv"))
    assert any("loss" in p.name for p in csvs)
    # Resume: asking for 3 epochs runs one more (epoch 3), from step 6.
    training.main([*common, "--epochs", "3", "--resume"])
    resumed = load_checkpoint(out / "last.pt")
    assert (resumed["epoch"], resumed["step"]) == (3, 9)
    # ... and lands exactly where an uninterrupted 3-epoch run does (same optimiser and RNG state).
    straight = training.main(
        ["--data", str(data), "--out", str(tmp_path / "straight"), *common[4:], "--epochs", "3"]
    )
    reference = load_checkpoint(straight.parent / "last.pt")
    assert reference["step"] == 9
    for name, value in reference["model"].items():
        assert (resumed["model"][name] == value).all(), name


def test_device_amp_and_action_dim_flags(capsys):
    args = training.parse_args(["--data", "D"])
    assert (args.device, args.amp, args.action_dim) == ("cpu", "none", 0)
    assert training.parse_args(["--data", "D", "--amp", "bf16", "--device", "cuda"]).amp == "bf16"
    with pytest.raises(SystemExit):
        training.parse_args(["--data", "D", "--amp", "fp16"])
    assert "invalid choice" in capsys.readouterr().err
    cfg = training.make_config(training.parse_args(["--data", "D", "--preset", "tiny", "--action-dim", "2"]))
    assert cfg == RiskWorldConfig.tiny(action_dim=2, use_world_features=False)
    with pytest.raises(SystemExit):  # the windows carry 2 action fields (keys.EGO_ACTION_FIELDS)
        training.parse_args(["--data", "D", "--action-dim", "3"])
    assert training.make_config(training.parse_args(["--data", "D", "--preset", "tiny"])).action_dim == 0
    with pytest.raises(ValueError, match="recurrent rollout"):  # an action needs a rollout to condition
        training.make_config(
            training.parse_args(
                ["--data", "D", "--preset", "tiny", "--action-dim", "2", "--ablation", "no_future_rollout"]
            )
        )


def test_resolve_device():
    assert training.resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="--device"):
        training.resolve_device("no-such-device")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            training.resolve_device("cuda")


@pytest.mark.slow
def test_bf16_autocast_trains_on_cpu(tmp_path):
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    common = [
        "--data",
        str(data),
        "--preset",
        "tiny",
        "--steps-per-epoch",
        "2",
        "--batch-size",
        "4",
        "--no-progress",
        "--epochs",
        "1",
        "--logger",
        "",
    ]
    runs = {
        amp: load_checkpoint(training.main([*common, "--out", str(tmp_path / amp), "--amp", amp]))
        for amp in ("none", "bf16")
    }
    fp32, bf16 = runs["none"]["model"], runs["bf16"]["model"]
    assert all(value.dtype == fp32[name].dtype and value.isfinite().all() for name, value in bf16.items())
    # Same seed, same windows: only the forward's precision differs, and it shows in the weights.
    assert any(not (value == fp32[name]).all() for name, value in bf16.items())
    assert runs["bf16"]["extra"]["args"]["amp"] == "bf16"


def test_prefetching_batches_changes_no_weight_and_no_rng_state(tmp_path):
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    runs = {}
    for depth in (0, 2):
        options = training.TrainArgs(
            data=str(data),
            out=str(tmp_path / f"prefetch{depth}"),
            preset="tiny",
            epochs=2,
            steps_per_epoch=3,
            batch_size=4,
            progress=False,
            logger="",
            prefetch=depth,
            threads=1,
        )
        threads = torch.get_num_threads()
        training.train_riskworld(options)
        assert torch.get_num_threads() == threads  # restored after the run
        runs[depth] = load_checkpoint(tmp_path / f"prefetch{depth}" / "last.pt")
    series, ahead = runs[0], runs[2]
    assert all(torch.equal(value, ahead["model"][name]) for name, value in series["model"].items())
    assert torch.equal(
        series["extra"]["sampler_rng"], ahead["extra"]["sampler_rng"]
    )  # one epoch's draws, exactly
    with pytest.raises(ValueError, match="--prefetch must be >= 0"):
        training.check_args(training.TrainArgs(data="D", prefetch=-1))
    with pytest.raises(ValueError, match="--threads must be >= 1"):
        training.check_args(training.TrainArgs(data="D", threads=0))


def test_recipe_flags_reach_the_config():
    args = training.parse_args(
        [
            "--data",
            "D",
            "--preset",
            "tiny",
            "--position-decoding",
            "kinematic",
            "--lr-schedule",
            "cosine",
            "--lr",
            "2e-3",
        ]
    )
    cfg = training.make_config(args)
    assert (cfg.position_decoding, cfg.lr_schedule, cfg.lr) == ("kinematic", "cosine", 2e-3)
    assert (
        training.make_config(training.parse_args(["--data", "D", "--preset", "paper"])).position_decoding
        == "absolute"
    )


def test_learning_rate_schedules():
    constant = RiskWorldConfig.tiny(lr=1e-3, lr_schedule="constant")
    assert {training.learning_rate(constant, step, 10) for step in range(10)} == {1e-3}
    cosine = RiskWorldConfig.tiny(lr=1e-3, lr_schedule="cosine")
    rates = [training.learning_rate(cosine, step, 11) for step in range(11)]
    assert (
        rates[0] == pytest.approx(1e-3)
        and rates[5] == pytest.approx(5.5e-4)
        and rates[-1] == pytest.approx(1e-4)
    )
    assert all(a > b for a, b in zip(rates, rates[1:], strict=False))  # decreasing, ending at lr / 10
    warm = RiskWorldConfig.tiny(lr=1e-3, lr_warmup_steps=4)
    assert [training.learning_rate(warm, step, 10) for step in range(6)] == pytest.approx(
        [2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3]
    )
    with pytest.raises(ValueError, match="lr_warmup_steps"):
        RiskWorldConfig.tiny(lr_warmup_steps=-1)


def test_keep_epochs_writes_every_epoch_and_counts_as_an_earlier_run(tmp_path):
    data = make_dummy_dataset(tmp_path / "data", num_frames=20)
    out = tmp_path / "run"
    argv = ["--data", str(data), "--out", str(out), "--preset", "tiny", "--steps-per-epoch", "2"]
    argv += ["--batch-size", "4", "--epochs", "2", "--no-progress", "--logger", "", "--keep-epochs"]
    training.main(argv)
    assert sorted(p.name for p in out.glob("*.pt")) == ["best.pt", "epoch1.pt", "epoch2.pt", "last.pt"]
    assert load_checkpoint(out / "epoch1.pt")["step"] == 2 and load_checkpoint(out / "epoch2.pt")["step"] == 4
    (out / "best.pt").unlink()
    (out / "last.pt").unlink()
    with pytest.raises(FileExistsError, match="epoch1.pt"):  # the kept epochs alone are an earlier run
        training.check_out(out, resume=False, overwrite=False)
    training.main([*argv[:-1], "--overwrite"])  # without --keep-epochs: the old epochs are removed
    assert sorted(p.name for p in out.glob("*.pt")) == ["best.pt", "last.pt"]


def test_override_sets_config_fields_last():
    args = training.parse_args(
        ["--data", "D", "--preset", "tiny", "--lr", "1e-3", "--override", "lr=2e-3", "lambda_xy=0.5"]
    )
    cfg = training.make_config(args)
    assert (cfg.lr, cfg.lambda_xy) == (2e-3, 0.5)
    for bad, match in (("lambda_xy", "NAME=VALUE"), ("no_such=1", "NAME=VALUE"), ("history_len=1.5", "int")):
        with pytest.raises(ValueError, match=match):
            training.make_config(training.parse_args(["--data", "D", "--override", bad]))
    with pytest.raises(ValueError, match="must be >= 0"):  # the config's own checks
        training.make_config(training.parse_args(["--data", "D", "--override", "lambda_xy=-1"]))
