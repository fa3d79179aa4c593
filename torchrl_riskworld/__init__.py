"""torchrl_riskworld: RiskWorld, object-centric latent world modelling for driving risk identification.

The public API::

    from torchrl_riskworld import RiskWorldConfig, make_riskworld, make_dummy_batch, RiskWorldLoss

    cfg = RiskWorldConfig.tiny()
    model = make_riskworld(cfg)
    loss = RiskWorldLoss.from_config(model, cfg)
    losses = loss(make_dummy_batch(cfg, batch_size=4))

The names below are imported on first use (:func:`~torchrl_riskworld.lazy.lazy_exports`): ``import
torchrl_riskworld`` imports neither torch nor torchrl, so a command answers ``--help`` at once and
``python -m torchrl_riskworld.X`` finds no module of the package imported before it runs.
"""

from torchrl_riskworld import keys  # noqa: F401 (public: in __all__)
from torchrl_riskworld.lazy import lazy_exports

__version__ = "0.1.0.dev0"

# The public names, by the module that defines them.
_EXPORTS = {
    "config": ("ABLATIONS", "RiskWorldConfig"),
    "data.clip_dataset": ("ClipDataset", "iterate_windows"),
    "data.labels": ("object_risk_target", "temporal_risk_curve"),
    "modules": (
        "ObjectRSSMPosterior",
        "ObjectRSSMPrior",
        "ObjectRSSMRollout",
        "RiskWorldModel",
        "make_riskworld",
        "time_to_risk",
    ),
    "objectives": ("RiskWorldLoss",),
    "testing": ("make_dummy_batch",),
}
_names, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = sorted([*_names, "keys"])
