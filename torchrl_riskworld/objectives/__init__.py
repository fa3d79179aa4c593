"""Losses. They import only :mod:`torchrl_riskworld.keys`: any model writing those keys can be trained."""

from torchrl_riskworld.objectives.riskworld import RiskWorldLoss, balanced_bce_with_logits

__all__ = ["RiskWorldLoss", "balanced_bce_with_logits"]
