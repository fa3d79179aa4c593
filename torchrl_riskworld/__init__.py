"""torchrl_riskworld: RiskWorld, object-centric latent world modelling for driving risk identification.

The public API::

    from torchrl_riskworld import RiskWorldConfig, make_riskworld, make_dummy_batch, RiskWorldLoss

    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg)
    loss = RiskWorldLoss.from_config(model, cfg)
    losses = loss(make_dummy_batch(cfg, batch_size=4))
"""

from torchrl_riskworld import keys
from torchrl_riskworld.config import ABLATIONS, RiskWorldConfig
from torchrl_riskworld.data.clip_dataset import ClipDataset, iterate_windows
from torchrl_riskworld.data.labels import object_risk_target, temporal_risk_curve
from torchrl_riskworld.modules import (
    ObjectRSSMPosterior,
    ObjectRSSMPrior,
    ObjectRSSMRollout,
    RiskWorldModel,
    make_riskworld,
    time_to_risk,
)
from torchrl_riskworld.objectives import RiskWorldLoss
from torchrl_riskworld.testing import make_dummy_batch

__version__ = "0.1.0.dev0"

__all__ = [
    "ABLATIONS",
    "ClipDataset",
    "ObjectRSSMPosterior",
    "ObjectRSSMPrior",
    "ObjectRSSMRollout",
    "RiskWorldConfig",
    "RiskWorldLoss",
    "RiskWorldModel",
    "iterate_windows",
    "keys",
    "make_dummy_batch",
    "make_riskworld",
    "object_risk_target",
    "temporal_risk_curve",
    "time_to_risk",
]
