import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, make_dummy_batch


@pytest.fixture
def cfg() -> RiskWorldConfig:
    return RiskWorldConfig.tiny()


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(0)


@pytest.fixture
def batch(cfg, generator):
    return make_dummy_batch(cfg, [3], generator=generator)
