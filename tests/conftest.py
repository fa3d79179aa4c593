"""Fixtures shared by the whole suite: the tiny config and a dummy batch; a tiny trained checkpoint on
synthetic rendered clips (session-scoped, built only for the tests that ask for it)."""

import pytest
import torch

from tests.evaluation.rendered_clips import rendered_dummy_dataset
from torchrl_riskworld import RiskWorldConfig, make_dummy_batch
from torchrl_riskworld.experiments import train as training


@pytest.fixture
def cfg() -> RiskWorldConfig:
    return RiskWorldConfig.tiny()


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(0)


@pytest.fixture
def batch(cfg, generator):
    return make_dummy_batch(cfg, [3], generator=generator)


@pytest.fixture(scope="session")
def rendered_dataset(tmp_path_factory):
    """A dummy dataset (every type in every split) whose clips have frames.npz."""
    return rendered_dummy_dataset(tmp_path_factory.mktemp("rendered") / "data")


@pytest.fixture(scope="session")
def trained_checkpoint(rendered_dataset, tmp_path_factory):
    """best.pt of the tiny preset trained for one epoch of 3 steps on ``rendered_dataset``."""
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("run")
    return training.main(
        [
            "--data",
            str(rendered_dataset),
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
            "--logger",
            "",
        ]
    )
