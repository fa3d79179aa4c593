"""RiskWorld's networks: plain tensor-in/tensor-out ``nn.Module``s, wired to keys in
:func:`make_riskworld`."""

from torchrl_riskworld.modules.checks import InputCheck, NonFiniteInputError
from torchrl_riskworld.modules.encoder import ObjectTokenEncoder
from torchrl_riskworld.modules.heads import PoolHead, RiskHeads, StepHead, time_to_risk
from torchrl_riskworld.modules.horizon_decoder import MultiHorizonDecoder
from torchrl_riskworld.modules.mlp import MLP
from torchrl_riskworld.modules.quantization import quantize_int8
from torchrl_riskworld.modules.relation import RelationAttention
from torchrl_riskworld.modules.rssm import (
    ObjectRSSMPosterior,
    ObjectRSSMPrior,
    ObjectRSSMRollout,
    matched_hidden_dims,
)
from torchrl_riskworld.modules.rssm_interop import (
    TorchRLPartsRollout,
    TorchRLStylePosterior,
    TorchRLStylePrior,
    torchrl_posterior_module,
    torchrl_prior_module,
)
from torchrl_riskworld.modules.tokenizer import Fusion, MaskedGRU, StateEncoder
from torchrl_riskworld.modules.visual import (
    ConvBackbone,
    VJEPA2Backbone,
    extract_features,
    make_backbone,
    pool_boxes,
    scene_and_object_features,
)
from torchrl_riskworld.modules.world_model import RiskWorldModel, make_riskworld

__all__ = [
    "MLP",
    "ConvBackbone",
    "VJEPA2Backbone",
    "extract_features",
    "make_backbone",
    "pool_boxes",
    "scene_and_object_features",
    "Fusion",
    "InputCheck",
    "MaskedGRU",
    "MultiHorizonDecoder",
    "NonFiniteInputError",
    "ObjectRSSMPosterior",
    "ObjectRSSMPrior",
    "TorchRLPartsRollout",
    "TorchRLStylePosterior",
    "TorchRLStylePrior",
    "torchrl_posterior_module",
    "torchrl_prior_module",
    "ObjectRSSMRollout",
    "ObjectTokenEncoder",
    "PoolHead",
    "RelationAttention",
    "RiskHeads",
    "RiskWorldModel",
    "StateEncoder",
    "StepHead",
    "make_riskworld",
    "matched_hidden_dims",
    "quantize_int8",
    "time_to_risk",
]
