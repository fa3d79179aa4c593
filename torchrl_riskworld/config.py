"""RiskWorld's configuration: one frozen dataclass with the paper's defaults and named presets.

Modules never read a config: :func:`torchrl_riskworld.make_riskworld` and
:func:`torchrl_riskworld.make_riskworld_loss` read it and pass explicit keyword arguments.

Examples:
    >>> from torchrl_riskworld import RiskWorldConfig
    >>> cfg = RiskWorldConfig.paper()
    >>> cfg.history_len, cfg.horizon, cfg.max_objects, cfg.belief_dim, cfg.state_dim
    (16, 60, 64, 256, 64)
    >>> RiskWorldConfig.tiny().ablate("no_relation_attention").use_relation_attention
    False
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

#: The paper's Table 3 ablations, by name, as overrides of a config.
ABLATIONS: dict[str, dict[str, object]] = {
    "full": {},
    "no_world_features": {"use_world_features": False},
    "no_object_visual_token": {"use_object_visual_token": False},
    "no_relation_attention": {"use_relation_attention": False},
    "deterministic_gru": {"rollout": "gru"},
    "no_future_rollout": {"rollout": "none"},
    "no_future_supervision": {"use_future_supervision": False},
}

RolloutKind = Literal["rssm", "gru", "none"]
PositionDecoding = Literal["absolute", "kinematic"]
PriorTraining = Literal["z0", "filtered"]


@dataclass(frozen=True)
class RiskWorldConfig:
    """Every size, weight and switch of RiskWorld. Defaults are the paper's.

    Sizes:
        history_len: K, observed frames including the current one.
        horizon: H, rollout steps (60 = 3 s at 20 FPS).
        max_objects: N, the most candidates a frame may carry.
        object_feature_dim: F_obj, length of ``keys.OBJECT_STATE_FIELDS``.
        ego_feature_dim: F_ego, length of ``keys.EGO_STATE_FIELDS``.
        visual_dim: D_v, width of the cached backbone features (1024 for V-JEPA2 ViT-L).
        hidden_dim: D, width of the object/ego encodings, tokens and MLPs.
        belief_dim: deterministic RSSM state h.
        state_dim: stochastic RSSM state z.
        num_heads: heads of the relation attention.
        min_std: floor of the prior/posterior standard deviations.
        action_dim: A, width of the ego action the object prior reads (0, the paper's model: no
            action; > 0: an action-conditioned rollout for model-based agents, reading
            ``keys.EGO_FUTURE_ACTION``).

    Decoding:
        position_decoding: how the step head decodes the future relative position:
            ``"absolute"`` (from h_k alone, the paper's equation) or ``"kinematic"`` (a correction of
            the constant-velocity track of the object's current state, zero at initialisation;
            with ``action_dim > 0`` the prior lets the ego drive its future actions). The paper
            leaves the parameterisation open; docs/world_model.md gives the measurements behind
            the presets' choice.
        residual_scale: the unit of the kinematic decoding's corrections [m/s] (a mean-velocity
            correction: at step k it moves the decoded position by k·Δt times the correction).

    Physical constants:
        frame_dt: Δt, duration of one frame and of one rollout step [s].
        ttr_threshold: γ_ttr, the risk-curve probability that defines time-to-risk.
        curve_decay: T, decay of the temporal risk target before the event [frames].
        position_scale: typical ego-relative distance [m]; inputs and decoded positions use it.
        speed_scale: typical relative speed [m/s].
        size_scale: typical object size [m].
        acceleration_scale: typical ego acceleration [m/s²].
        yaw_rate_scale: typical ego yaw rate [rad/s].

    Loss weights (paper values):
        lambda_obj, lambda_curve, lambda_xy, lambda_dist, lambda_min, beta_kl.

    Training recipe:
        lr, weight_decay, batch_size, epochs, aux_warmup_epochs: AdamW, batch 64, 10 epochs,
            auxiliary future losses warmed up linearly over the first 2 epochs.
        lr_schedule: ``"constant"`` (the paper's) or ``"cosine"`` (from lr down to lr / 10 at the
            last step of the run).
        lr_warmup_steps: optimiser steps over which the learning rate rises linearly from lr / steps
            to lr before the schedule (0: none, the paper's).
        threshold: η, the default decision threshold on σ(r); a trained model stores the one
            chosen on validation.
        prior_training: how the rollout's prior is trained. ``"z0"`` (the paper's): a posterior at
            k = 0 only and the KL on z_0; the rollout runs the prior from k = 1 in training as at
            inference. ``"filtered"`` (Dreamer / PlaNet style): in training mode the rollout runs a
            filtering posterior q(z_k | h_{k-1}, o_{t+k}) at every step that reads the logged future
            relative position (``keys.TARGET_XY`` where ``keys.FUTURE_MASK``), the decoders read
            that path, and the loss adds β · KL[q_k ‖ p_k] (mean over observed steps and valid
            candidates); evaluation and imagination run the prior only and read no target
            (``modules.filtered_rollout``, docs/world_model.md).
        overshooting: D, PlaNet's latent overshooting (``"filtered"`` only): the prior also rolls
            open-loop d = 2..D steps from every filtered belief and the loss adds
            β · KL[sg(q_k) ‖ p(z_k | h_{k-d})] (mean over observed steps and distances); 0: off.

    Ablation switches (the paper's Table 3; see :data:`ABLATIONS`):
        use_world_features: read the scene and object visual features.
        use_object_visual_token: read the per-object visual feature (needs world features).
        use_relation_attention: relation attention over [ego, objects]; off = identity.
        rollout: ``"rssm"`` (the model), ``"gru"`` (deterministic GRU: no z noise, no KL;
            parameter-matched, its prior/posterior hidden layers widened by
            ``modules.rssm.matched_hidden_dims``) or
            ``"none"`` (a multi-horizon decoder from x̃, no recurrence).
        use_future_supervision: off trains with L_obj only (the rollout still runs).

    Checks:
        check_finite: raise on NaN/inf in the model's inputs (costs one pass over them).
    """

    history_len: int = 16
    horizon: int = 60
    max_objects: int = 64
    object_feature_dim: int = 14
    ego_feature_dim: int = 3
    visual_dim: int = 1024
    hidden_dim: int = 256
    belief_dim: int = 256
    state_dim: int = 64
    num_heads: int = 4
    min_std: float = 0.1
    action_dim: int = 0

    position_decoding: PositionDecoding = "absolute"
    residual_scale: float = 5.0

    frame_dt: float = 0.05
    ttr_threshold: float = 0.5
    curve_decay: float = 20.0
    position_scale: float = 50.0
    speed_scale: float = 20.0
    size_scale: float = 5.0
    acceleration_scale: float = 5.0
    yaw_rate_scale: float = 0.5

    lambda_obj: float = 1.0
    lambda_curve: float = 0.2
    lambda_xy: float = 0.05
    lambda_dist: float = 0.05
    lambda_min: float = 0.02
    beta_kl: float = 1e-3

    lr: float = 1e-4
    weight_decay: float = 1e-2
    batch_size: int = 64
    epochs: int = 10
    aux_warmup_epochs: float = 2.0
    lr_schedule: Literal["constant", "cosine"] = "constant"
    lr_warmup_steps: int = 0
    threshold: float = 0.7
    prior_training: PriorTraining = "z0"
    overshooting: int = 0

    use_world_features: bool = True
    use_object_visual_token: bool = True
    use_relation_attention: bool = True
    rollout: RolloutKind = "rssm"
    use_future_supervision: bool = True

    check_finite: bool = True

    def __post_init__(self) -> None:
        positive = (
            "history_len",
            "horizon",
            "max_objects",
            "object_feature_dim",
            "ego_feature_dim",
            "visual_dim",
            "hidden_dim",
            "belief_dim",
            "state_dim",
            "num_heads",
            "batch_size",
            "epochs",
        )
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"RiskWorldConfig.{name} must be a positive int, got {value!r}")
        if self.hidden_dim % self.num_heads:
            raise ValueError(
                f"hidden_dim ({self.hidden_dim}) must be divisible by num_heads ({self.num_heads})"
            )
        if not isinstance(self.action_dim, int) or isinstance(self.action_dim, bool) or self.action_dim < 0:
            raise ValueError(f"RiskWorldConfig.action_dim must be an int >= 0, got {self.action_dim!r}")
        if self.action_dim and self.rollout == "none":
            raise ValueError("action_dim > 0 needs a recurrent rollout ('rssm' or 'gru'), not rollout='none'")
        if self.position_decoding not in ("absolute", "kinematic"):
            raise ValueError(
                f"position_decoding must be 'absolute' or 'kinematic', got {self.position_decoding!r}"
            )
        if not isinstance(self.lr_warmup_steps, int) or self.lr_warmup_steps < 0:
            raise ValueError(f"lr_warmup_steps must be an int >= 0, got {self.lr_warmup_steps!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if self.rollout not in ("rssm", "gru", "none"):
            raise ValueError(f"rollout must be 'rssm', 'gru' or 'none', got {self.rollout!r}")
        self._check_prior_training()
        if not 0.0 < self.ttr_threshold < 1.0:
            raise ValueError(f"ttr_threshold must lie in (0, 1), got {self.ttr_threshold}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"threshold must lie in (0, 1), got {self.threshold}")
        for name in (
            "frame_dt",
            "curve_decay",
            "position_scale",
            "speed_scale",
            "size_scale",
            "acceleration_scale",
            "yaw_rate_scale",
            "residual_scale",
            "lr",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"RiskWorldConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "lambda_obj",
            "lambda_curve",
            "lambda_xy",
            "lambda_dist",
            "lambda_min",
            "beta_kl",
            "min_std",
            "weight_decay",
            "aux_warmup_epochs",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"RiskWorldConfig.{name} must be >= 0, got {getattr(self, name)}")

    def _check_prior_training(self) -> None:
        if self.prior_training not in ("z0", "filtered"):
            raise ValueError(f"prior_training must be 'z0' or 'filtered', got {self.prior_training!r}")
        if self.prior_training == "filtered" and self.rollout != "rssm":
            raise ValueError(
                f"prior_training='filtered' trains a stochastic prior: it needs rollout='rssm', not "
                f"{self.rollout!r}"
            )
        D = self.overshooting
        if not isinstance(D, int) or isinstance(D, bool) or D < 0:
            raise ValueError(f"RiskWorldConfig.overshooting must be an int >= 0, got {D!r}")
        if D and self.prior_training != "filtered":
            raise ValueError(
                "overshooting > 0 rolls the prior from filtered beliefs: set prior_training='filtered'"
            )
        if D == 1 or D > self.horizon:
            raise ValueError(
                f"overshooting must be 0 (off) or a distance in 2..horizon ({self.horizon}), got {D} "
                "(distance 1 is the filtered KL itself)"
            )

    @classmethod
    def paper(cls, **overrides: object) -> RiskWorldConfig:
        """The paper's settings (K=16, H=60, N=64, h 256, z 64, 4 heads, ViT-L features)."""
        return cls(**overrides)

    @classmethod
    def tiny(cls, **overrides: object) -> RiskWorldConfig:
        """Every width small, so that tests, doctests and examples run in seconds on a CPU, with the
        library's grounded recipe: kinematic position decoding and AdamW at lr 3e-4 (docs/world_model.md).

        ``RiskWorldConfig.tiny(position_decoding="absolute", lr=1e-4)`` is the paper's decoding and rate at
        these widths.
        """
        values: dict[str, object] = dict(
            position_decoding="kinematic",
            lr=3e-4,
            history_len=4,
            horizon=8,
            max_objects=8,
            visual_dim=16,
            hidden_dim=32,
            belief_dim=32,
            state_dim=8,
            num_heads=2,
            batch_size=8,
            epochs=2,
            aux_warmup_epochs=1.0,
        )
        values.update(overrides)
        return cls(**values)

    def replace(self, **overrides: object) -> RiskWorldConfig:
        """A copy with some fields changed (the config is frozen)."""
        return dataclasses.replace(self, **overrides)

    def ablate(self, name: str) -> RiskWorldConfig:
        """The config of one of the paper's ablations (a key of :data:`ABLATIONS`)."""
        if name not in ABLATIONS:
            raise ValueError(f"unknown ablation {name!r}; choose from {sorted(ABLATIONS)}")
        return self.replace(**ABLATIONS[name])

    def to_dict(self) -> dict[str, object]:
        """Plain values, for checkpoints and loggers."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, object]) -> RiskWorldConfig:
        """Inverse of :meth:`to_dict`; unknown fields are an error (a config from another version)."""
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown RiskWorldConfig fields: {sorted(unknown)}")
        return cls(**values)
