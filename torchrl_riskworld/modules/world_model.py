"""``make_riskworld(cfg)``: the one place where RiskWorld's modules are wired to TensorDict keys.

The model is a :class:`~tensordict.nn.TensorDictSequential` of four stages::

    InputCheck            reads the inputs, writes nothing (clear errors)
    ObjectTokenEncoder    -> ("objects", "token")
    rollout               -> ("rssm", ...)           ObjectRSSMRollout | its GRU variant | MultiHorizonDecoder
    RiskHeads             -> ("pred", ...)

It reads only observations up to t; no ``("target", ...)`` key is among its inputs. The one exception is
training: a model of ``prior_training="filtered"`` in training mode filters the logged future
(:class:`~torchrl_riskworld.modules.filtered_rollout.FilteredRolloutStage`); in eval mode it reads none.

Edges: N = 0 candidates or a batch of 0 give empty outputs of the documented shapes (``[*B, 0]``,
``[0, N, H]``, ...); floating inputs of another dtype than the model's (float64, float16 into a float32
model) are refused by ``InputCheck`` naming the key, not cast (:mod:`~torchrl_riskworld.modules.checks`).

``model.compile()`` compiles it with ``torch.compile(fullgraph=True)`` on its dense path
(:meth:`RiskWorldModel.set_dense`: every candidate slot computed, masked, no host sync); eager
models keep the packed path (docs/training.md, "Compile").

The model stores the config sizes it was built for (:data:`SIZE_FIELDS`) in its state dict
(buffer ``sizes``): K, H and N shape no weight, so without them weights trained for one horizon
would load silently into a model of another. Loading a state dict of other sizes raises.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from torchrl_riskworld import keys
from torchrl_riskworld.modules.checks import InputCheck
from torchrl_riskworld.modules.encoder import ObjectTokenEncoder
from torchrl_riskworld.modules.filtered_rollout import OBSERVATION_DIM, FilteredRolloutStage
from torchrl_riskworld.modules.heads import PoolHead, RiskHeads, StepHead
from torchrl_riskworld.modules.horizon_decoder import MultiHorizonDecoder
from torchrl_riskworld.modules.relation import RelationAttention
from torchrl_riskworld.modules.rssm import (
    ObjectRSSMPosterior,
    ObjectRSSMPrior,
    ObjectRSSMRollout,
    ObjectRSSMStepPosterior,
    matched_hidden_dims,
)
from torchrl_riskworld.modules.tokenizer import Fusion, StateEncoder

#: The config sizes a model is built for, stored in its state dict (buffer ``"sizes"``, in this order).
SIZE_FIELDS = (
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
    "action_dim",
)


class RiskWorldModel(TensorDictSequential):
    """The RiskWorld network as a TensorDict module; its stages are reachable by name.

    Built by :func:`make_riskworld`. Calling it on a tensordict in the schema of
    ``docs/schema.md`` writes ``("objects", "token")``, the ``("rssm", ...)`` keys and the
    ``("pred", ...)`` keys in place and returns it.

    Two compute layouts give the same outputs to float tolerance: the default packs the valid
    candidates (compute follows them, with data-dependent shapes and host syncs); the dense one
    (:meth:`set_dense`) computes every slot and zeroes the padded ones, so that the forward has fixed
    shapes and no host sync and ``torch.compile(model, fullgraph=True)`` traces it whole
    (:meth:`compile` sets it up). Padding costs compute on the dense path.

    ``sizes`` (name -> int, :data:`SIZE_FIELDS` for ``make_riskworld``) is kept as the int64
    buffer ``sizes``; ``load_state_dict`` refuses a state dict whose stored sizes differ (one
    without them, written before they were stored, loads unchecked).
    """

    def __init__(
        self,
        check: InputCheck,
        encoder: TensorDictModule,
        rollout: TensorDictModule,
        heads: TensorDictModule,
        *,
        sizes: Mapping[str, int] | None = None,
    ):
        super().__init__(check, encoder, rollout, heads)
        self.size_names = tuple(sizes or {})
        self.register_buffer(
            "sizes", torch.tensor([int(v) for v in (sizes or {}).values()], dtype=torch.int64)
        )
        self.register_load_state_dict_pre_hook(_check_stored_sizes)

    def size_mismatches(self, state_dict: Mapping[str, torch.Tensor], prefix: str = "") -> list[str]:
        """How the sizes stored in ``state_dict`` differ from this model's, one readable line each."""
        stored = state_dict.get(prefix + "sizes")
        if stored is None:
            return []
        if tuple(stored.shape) != tuple(self.sizes.shape):
            return [f"sizes: {list(stored.shape)} values stored, this model has {len(self.size_names)}"]
        pairs = zip(self.size_names, stored.tolist(), self.sizes.tolist(), strict=True)
        return [
            f"{name}={theirs} in the weights, {ours} in this model"
            for name, theirs, ours in pairs
            if theirs != ours
        ]

    def shape_mismatches(self, state_dict: Mapping[str, torch.Tensor]) -> list[str]:
        """Size mismatches, then tensors of ``state_dict`` whose shapes differ from this model's, one line
        each."""
        own = self.state_dict()
        lines = self.size_mismatches(state_dict)
        for name, value in state_dict.items():
            if name in own and name != "sizes" and tuple(value.shape) != tuple(own[name].shape):
                lines.append(
                    f"{name}: {list(value.shape)} in the weights, {list(own[name].shape)} in this model"
                )
        return lines

    def set_dense(self, dense: bool = True) -> RiskWorldModel:
        """Compute every candidate slot, masked (True), or only the valid ones, packed (False, the default);
        returns self.

        Sets ``dense`` on the encoder, the rollout and the heads (the multi-horizon decoder of the
        "w/o future rollout" ablation is dense already).

        Examples:
            >>> import torch
            >>> from torchrl_riskworld import RiskWorldConfig, make_dummy_batch, make_riskworld
            >>> cfg = RiskWorldConfig.tiny()
            >>> model = make_riskworld(cfg).eval()
            >>> td = make_dummy_batch(cfg, batch_size=[3], generator=torch.Generator().manual_seed(0))
            >>> packed = model(td.clone())["pred", "risk_logit"]
            >>> dense = model.set_dense(True)(td.clone())["pred", "risk_logit"]
            >>> model.dense, torch.allclose(dense, packed, atol=1e-6)
            (True, True)
        """
        for stage in (self.encoder, self.rollout, self.heads):
            if hasattr(stage.module, "dense"):
                stage.module.dense = dense
        return self

    @property
    def dense(self) -> bool:
        """Whether every stage computes every slot (:meth:`set_dense`)."""
        stages = (self.encoder, self.rollout, self.heads)
        return all(getattr(stage.module, "dense", True) for stage in stages)

    def compile(self, *args, **kwargs) -> None:
        """``nn.Module.compile`` in place, on the dense path, with ``fullgraph=True`` unless given otherwise.

        Sets :meth:`set_dense`; other arguments go to ``torch.compile``. The input check runs eagerly
        before every call of the compiled graph, so that a wrong input is refused with its usual
        message (traced, the check keeps only its shape tests: see :class:`InputCheck`); set
        ``model.check.check_finite = False`` to skip its one pass over the data. Parameters and
        state-dict keys are unchanged: optimisers and checkpoints see the same model. For the
        means, call it in eval mode or under ``set_exploration_type(DETERMINISTIC)``; sampled, the
        noise is drawn for every slot, so the draws are not the packed path's.
        """
        self.set_dense(True)
        kwargs.setdefault("fullgraph", True)
        graph = torch.compile(self._call_impl, *args, **kwargs)
        check = self.check

        def checked_graph(tensordict, *call_args, **call_kwargs):
            check(tensordict)  # eager: clear errors, and the finiteness test the graph cannot hold
            return graph(tensordict, *call_args, **call_kwargs)

        self._compiled_call_impl = checked_graph  # what nn.Module.compile sets; __call__ runs it

    @property
    def check(self) -> InputCheck:
        return self.module[0]

    @property
    def encoder(self) -> TensorDictModule:
        return self.module[1]

    @property
    def rollout(self) -> TensorDictModule:
        return self.module[2]

    @property
    def heads(self) -> TensorDictModule:
        return self.module[3]


def _check_stored_sizes(
    module: RiskWorldModel, state_dict, prefix, local_metadata, strict, missing, unexpected, error_msgs
) -> None:
    # load_state_dict's pre-hook: other sizes are an error; a state dict from before the sizes loads
    # unchecked.
    if prefix + "sizes" not in state_dict:
        state_dict[prefix + "sizes"] = module.sizes.clone()
        return
    mismatches = module.size_mismatches(state_dict, prefix)
    if mismatches:
        error_msgs.append("the weights were built for other sizes: " + "; ".join(mismatches))


def _feature_scale(fields: tuple[str, ...], scales: dict[str, float]) -> list[float]:
    return [scales.get(name, 1.0) for name in fields]


def _input_check(cfg, use_scene: bool, use_object_visual: bool) -> InputCheck:
    F_obj, F_ego, K = cfg.object_feature_dim, cfg.ego_feature_dim, cfg.history_len
    shapes = {
        keys.OBJECT_STATE: ("*B", "N", F_obj),
        keys.OBJECT_HISTORY: ("*B", "N", K, F_obj),
        keys.OBJECT_HISTORY_MASK: ("*B", "N", K),
        keys.OBJECT_MASK: ("*B", "N"),
        keys.EGO_STATE: ("*B", F_ego),
        keys.EGO_HISTORY: ("*B", K, F_ego),
        keys.EGO_HISTORY_MASK: ("*B", K),
    }
    finite_where = {  # padding may hold anything, NaN included
        keys.OBJECT_STATE: [keys.OBJECT_MASK],
        keys.OBJECT_HISTORY: [keys.OBJECT_HISTORY_MASK, keys.OBJECT_MASK],
        keys.EGO_STATE: [],
        keys.EGO_HISTORY: [keys.EGO_HISTORY_MASK],
    }
    if cfg.action_dim:
        shapes[keys.EGO_FUTURE_ACTION] = ("*B", cfg.horizon, cfg.action_dim)
        finite_where[keys.EGO_FUTURE_ACTION] = []
    if use_scene:
        shapes[keys.SCENE_FEATURE] = ("*B", cfg.visual_dim)
        finite_where[keys.SCENE_FEATURE] = []
    if use_object_visual:
        shapes[keys.OBJECT_FEATURE] = ("*B", "N", cfg.visual_dim)
        finite_where[keys.OBJECT_FEATURE] = [keys.OBJECT_MASK]
    return InputCheck(
        shapes=shapes,
        bool_keys=(keys.OBJECT_HISTORY_MASK, keys.OBJECT_MASK, keys.EGO_HISTORY_MASK),
        float_keys=tuple(finite_where),  # every non-mask input
        limits={"N": cfg.max_objects},
        finite_where=finite_where,
        check_finite=cfg.check_finite,
    )


def _rollout(cfg) -> tuple[nn.Module, list]:
    D, D_h = cfg.hidden_dim, cfg.belief_dim
    if cfg.rollout == "none":
        decoder = MultiHorizonDecoder(token_dim=D, belief_dim=D_h, hidden_dim=D, horizon=cfg.horizon)
        return decoder, [keys.BELIEF]
    stochastic = cfg.rollout == "rssm"
    # The deterministic GRU is parameter-matched: its Z-output prior/posterior get wider hidden layers.
    prior_width, posterior_width = (
        (D, D)
        if stochastic
        else matched_hidden_dims(
            in_dims=(D_h + cfg.action_dim, D_h + D), hidden_dim=D, state_dim=cfg.state_dim
        )
    )
    dims = dict(belief_dim=D_h, state_dim=cfg.state_dim, min_std=cfg.min_std, stochastic=stochastic)
    filtered = cfg.prior_training == "filtered"
    rollout = ObjectRSSMRollout(
        prior=ObjectRSSMPrior(action_dim=cfg.action_dim, hidden_dim=prior_width, **dims),
        posterior=ObjectRSSMPosterior(token_dim=D, hidden_dim=posterior_width, **dims),
        token_dim=D,
        hidden_dim=D,
        horizon=cfg.horizon,
        step_posterior=ObjectRSSMStepPosterior(
            belief_dim=D_h,
            observation_dim=OBSERVATION_DIM,
            state_dim=cfg.state_dim,
            hidden_dim=D,
            min_std=cfg.min_std,
        )
        if filtered
        else None,
    )
    out_keys = [keys.BELIEF, keys.STATE]
    if stochastic:
        out_keys += [keys.PRIOR_MEAN, keys.PRIOR_STD, keys.POSTERIOR_MEAN, keys.POSTERIOR_STD]
    return rollout, out_keys


def _heads_in(cfg) -> list:
    """The keys the heads read: the beliefs and the mask, and for kinematic decoding the states it starts
    from."""
    if cfg.position_decoding == "absolute":
        return [keys.BELIEF, keys.OBJECT_MASK]
    action = [keys.EGO_FUTURE_ACTION] if cfg.action_dim else []
    return [keys.BELIEF, keys.OBJECT_MASK, keys.OBJECT_STATE, keys.EGO_STATE, *action]


def _check_schema(cfg) -> None:
    """The config's feature widths must be the schema's."""
    if cfg.object_feature_dim != len(keys.OBJECT_STATE_FIELDS):
        raise ValueError(
            f"object_feature_dim={cfg.object_feature_dim} but the schema has {len(keys.OBJECT_STATE_FIELDS)} "
            f"object fields {keys.OBJECT_STATE_FIELDS}"
        )
    if cfg.ego_feature_dim != len(keys.EGO_STATE_FIELDS):
        raise ValueError(
            f"ego_feature_dim={cfg.ego_feature_dim} but the schema has {len(keys.EGO_STATE_FIELDS)} "
            f"ego fields {keys.EGO_STATE_FIELDS}"
        )


def _encoder(cfg, use_scene: bool, use_object_visual: bool) -> tuple[ObjectTokenEncoder, list]:
    """The object-token encoder and the keys it reads."""
    D = cfg.hidden_dim
    object_scale = _feature_scale(
        keys.OBJECT_STATE_FIELDS,
        dict(
            x=cfg.position_scale,
            y=cfg.position_scale,
            vx=cfg.speed_scale,
            vy=cfg.speed_scale,
            length=cfg.size_scale,
            width=cfg.size_scale,
        ),
    )
    ego_scale = _feature_scale(
        keys.EGO_STATE_FIELDS,
        dict(speed=cfg.speed_scale, acceleration=cfg.acceleration_scale, yaw_rate=cfg.yaw_rate_scale),
    )
    encoder = ObjectTokenEncoder(
        object_encoder=StateEncoder(
            feature_dim=cfg.object_feature_dim, hidden_dim=D, feature_scale=object_scale
        ),
        ego_encoder=StateEncoder(feature_dim=cfg.ego_feature_dim, hidden_dim=D, feature_scale=ego_scale),
        fusion=Fusion(
            hidden_dim=D, visual_dim=cfg.visual_dim, use_scene=use_scene, use_object_visual=use_object_visual
        ),
        relation=RelationAttention(dim=D, num_heads=cfg.num_heads) if cfg.use_relation_attention else None,
    )
    encoder_in = [
        keys.OBJECT_STATE,
        keys.OBJECT_HISTORY,
        keys.OBJECT_HISTORY_MASK,
        keys.OBJECT_MASK,
        keys.EGO_STATE,
        keys.EGO_HISTORY,
        keys.EGO_HISTORY_MASK,
    ]
    if use_scene:
        encoder_in.append(keys.SCENE_FEATURE)
    if use_object_visual:
        encoder_in.append(keys.OBJECT_FEATURE)
    return encoder, encoder_in


def make_riskworld(cfg) -> RiskWorldModel:
    """Build the RiskWorld model of a :class:`~torchrl_riskworld.RiskWorldConfig`.

    Ablation switches of the config select the variant (see ``RiskWorldConfig.ablate``); with
    ``use_world_features=False`` no ``("features", ...)`` key is read.

    Examples:
        >>> import torch
        >>> from torchrl_riskworld import RiskWorldConfig, make_dummy_batch, make_riskworld
        >>> cfg = RiskWorldConfig.tiny()
        >>> model = make_riskworld(cfg).eval()
        >>> td = model(make_dummy_batch(cfg, batch_size=[3], generator=torch.Generator().manual_seed(0)))
        >>> td["pred", "risk_logit"].shape, td["rssm", "belief"].shape
        (torch.Size([3, 8]), torch.Size([3, 8, 8, 32]))
    """
    _check_schema(cfg)
    use_scene = cfg.use_world_features
    use_object_visual = cfg.use_world_features and cfg.use_object_visual_token
    encoder, encoder_in = _encoder(cfg, use_scene, use_object_visual)
    D = cfg.hidden_dim
    rollout, rollout_out = _rollout(cfg)
    rollout_in = [keys.OBJECT_TOKEN, keys.OBJECT_MASK] + ([keys.EGO_FUTURE_ACTION] if cfg.action_dim else [])
    if cfg.prior_training == "filtered":  # the filtered path in training, the same keys as below at inference
        rollout_stage = FilteredRolloutStage(
            rollout,
            position_scale=cfg.position_scale,
            residual_scale=cfg.residual_scale,
            dt=cfg.frame_dt,
            overshooting=cfg.overshooting,
        )
    else:
        rollout_stage = TensorDictModule(rollout, in_keys=rollout_in, out_keys=rollout_out)
    step = StepHead(
        belief_dim=cfg.belief_dim,
        hidden_dim=D,
        position_scale=cfg.position_scale,
        decoding=cfg.position_decoding,
        residual_scale=cfg.residual_scale,
    )
    heads = RiskHeads(
        step=step,
        pool=PoolHead(belief_dim=cfg.belief_dim, hidden_dim=D),
        ttr_threshold=cfg.ttr_threshold,
        dt=cfg.frame_dt,
    )
    return RiskWorldModel(
        _input_check(cfg, use_scene, use_object_visual),
        TensorDictModule(encoder, in_keys=encoder_in, out_keys=[keys.OBJECT_TOKEN]),
        rollout_stage,
        TensorDictModule(
            heads,
            in_keys=_heads_in(cfg),
            out_keys=[
                keys.RISK_LOGIT,
                keys.PRED_XY,
                keys.PRED_DIST,
                keys.CURVE_LOGIT,
                keys.MIN_DIST,
                keys.TTR,
            ],
        ),
        sizes={name: getattr(cfg, name) for name in SIZE_FIELDS},
    )
