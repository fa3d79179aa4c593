"""The train command's --prior-training / --overshooting flags: parsed, trained, stored in the checkpoint; and
checkpoints written before the option existed still load."""

import subprocess
import sys

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig
from torchrl_riskworld.checkpoint import load_checkpoint, model_from_checkpoint
from torchrl_riskworld.experiments import train as training
from torchrl_riskworld.testing import make_dummy_dataset


def test_flags_set_the_config():
    def config(*flags):
        return training.make_config(training.parse_args(["--data", "D", "--preset", "tiny", *flags]))

    assert (config().prior_training, config().overshooting) == ("z0", 0)
    assert config("--prior-training", "filtered") == RiskWorldConfig.tiny(
        prior_training="filtered", use_world_features=False
    )
    filtered = config("--prior-training", "filtered", "--overshooting", "4")
    assert (filtered.prior_training, filtered.overshooting) == ("filtered", 4)
    with pytest.raises(ValueError, match="prior_training='filtered'"):
        config("--overshooting", "4")
    with pytest.raises(ValueError, match="--compile"):  # the filtered path is the packed one
        config("--override", "prior_training=filtered", "--compile")


def test_a_wrong_value_is_one_line_and_status_2():
    command = [sys.executable, "-m", "torchrl_riskworld.experiments", "train", "--data", "D"]
    choice = subprocess.run([*command, "--prior-training", "dreamer"], capture_output=True, text=True)
    assert choice.returncode == 2 and "invalid choice" in choice.stderr
    refused = subprocess.run([*command, "--overshooting", "3"], capture_output=True, text=True)
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines()[-1].endswith("set prior_training='filtered'")
    assert "Traceback" not in refused.stderr


@pytest.fixture(scope="module")
def filtered_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("filtered")
    data = make_dummy_dataset(root / "data", num_frames=24)
    torch.manual_seed(0)
    best = training.main(
        [
            "--data",
            str(data),
            "--out",
            str(root / "run"),
            "--preset",
            "tiny",
            "--steps-per-epoch",
            "3",
            "--batch-size",
            "4",
            "--epochs",
            "1",
            "--no-progress",
            "--logger",
            "",
            "--prior-training",
            "filtered",
            "--overshooting",
            "2",
        ]
    )
    return best


def test_training_writes_the_option_into_the_checkpoint(filtered_run):
    payload = load_checkpoint(filtered_run)
    assert (payload["config"]["prior_training"], payload["config"]["overshooting"]) == ("filtered", 2)
    assert any(".step_posterior." in name for name in payload["model"])
    model, cfg, _ = model_from_checkpoint(filtered_run)
    assert cfg.prior_training == "filtered" and not model.training


def test_a_checkpoint_from_before_the_option_loads_as_z0(tmp_path, trained_checkpoint):
    payload = load_checkpoint(trained_checkpoint)
    for name in ("prior_training", "overshooting"):
        del payload["config"][name]  # what a checkpoint written before the option holds
    old = tmp_path / "old.pt"
    torch.save(payload, old)
    model, cfg, _ = model_from_checkpoint(old)
    assert (cfg.prior_training, cfg.overshooting) == ("z0", 0)
    assert model.rollout.module.step_posterior is None
