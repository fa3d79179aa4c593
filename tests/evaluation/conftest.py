"""A tiny trained checkpoint on a dummy dataset with synthetic rendered frames, shared by the analysis tests."""

import pytest
import torch

from tests.evaluation.rendered_clips import rendered_dummy_dataset
from torchrl_riskworld import training


@pytest.fixture(scope="session")
def rendered_dataset(tmp_path_factory):
    """A dummy dataset (every type in every split) whose clips have frames.npz."""
    return rendered_dummy_dataset(tmp_path_factory.mktemp("rendered") / "data")


@pytest.fixture(scope="session")
def trained_checkpoint(rendered_dataset, tmp_path_factory):
    """best.pt of the tiny preset trained for one epoch of 3 steps on ``rendered_dataset``."""
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("run")
    return training.main(["--data", str(rendered_dataset), "--out", str(out), "--preset", "tiny", "--steps-per-epoch",
                          "3", "--batch-size", "4", "--epochs", "1", "--no-progress", "--logger", ""])  # fmt: skip
