"""Deprecated alias of :mod:`torchrl_riskworld.experiments.uncertainty` (moved there in 0.1; removed in
0.2)."""

from torchrl_riskworld.lazy import alias_module

alias_module("torchrl_riskworld.evaluation.uncertainty", "torchrl_riskworld.experiments.uncertainty")
