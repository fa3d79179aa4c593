"""The object RSSM as an imagination model for model-based agents, in TorchRL's model-based env API.

:class:`ObjectImaginationEnv` (a ``ModelBasedEnvBase``) is reset from a real window and advances every valid
candidate's belief under the ego's action (acceleration [m/s²], yaw rate [rad/s]), decoding the imagined
relations, risk and contact (world model: :class:`ImaginationStep` + :class:`ImaginationReward`). Observations,
reward, exploration types and the MPC scorer :func:`score_action_sequences` are in docs/model_based.md.

Examples:
    >>> import torch
    >>> from torchrl_riskworld import RiskWorldConfig, make_dummy_batch, make_riskworld
    >>> cfg = RiskWorldConfig.tiny(action_dim=2, use_world_features=False)
    >>> _ = torch.manual_seed(0)  # an untrained model: whether it imagines a collision depends on its weights
    >>> model = make_riskworld(cfg).eval()
    >>> scene = make_dummy_batch(cfg, [1], generator=torch.Generator().manual_seed(0))
    >>> td = ObjectImaginationEnv(model, scene=scene, batch_size=[3]).rollout(4)
    >>> td.batch_size, td["next", "imagination", "xy"].shape
    (torch.Size([3, 4]), torch.Size([3, 4, 8, 2]))
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules import WorldModelWrapper

from torchrl_riskworld import keys
from torchrl_riskworld.geometry import box_corners, boxes_overlap, distance
from torchrl_riskworld.keys import (  # the imagination env's observation keys
    IMAGINED_BELIEF,
    IMAGINED_BELIEF_SUM,
    IMAGINED_CONTACT,
    IMAGINED_CURVE,
    IMAGINED_DIST,
    IMAGINED_EGO_HEADING,
    IMAGINED_EGO_SPEED,
    IMAGINED_FOOTPRINT,
    IMAGINED_PROGRESS,
    IMAGINED_RISK,
    IMAGINED_STEP,
    IMAGINED_XY,
)
from torchrl_riskworld.modules.checks import InputCheck
from torchrl_riskworld.modules.heads import PoolHead, StepHead
from torchrl_riskworld.modules.rssm import ObjectRSSMRollout

#: Default bounds of the ego action, per ``keys.EGO_ACTION_FIELDS``: acceleration [m/s²], yaw rate [rad/s].
#: ±6 m/s² spans highway-env's IDM (ACC_MAX 6) and the env's brake; ±1 rad/s an intersection turn
#: (about 8 m/s on a 10 m radius).
ACTION_LOW = (-6.0, -1.0)
ACTION_HIGH = (6.0, 1.0)
#: Default ego footprint [m]: highway-env's vehicle (the windows carry no ego size).
EGO_LENGTH, EGO_WIDTH = 5.0, 2.0

_SPEED = keys.EGO_STATE_FIELDS.index("speed")
_ACCELERATION = keys.EGO_ACTION_FIELDS.index("acceleration")
_YAW_RATE = keys.EGO_ACTION_FIELDS.index("yaw_rate")
_FIELD = {name: i for i, name in enumerate(keys.OBJECT_STATE_FIELDS)}


def imagined_progress(speed: Tensor, acceleration: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Distance driven in one step at constant acceleration, stopping at zero speed (no reversing).

    Args:
        speed: speed at the start of the step [m/s], >= 0.
        acceleration: longitudinal acceleration during the step [m/s²].
        dt: step duration [s].

    Shapes:
        speed, acceleration: [*] (broadcast). Returns ``(distance [m], speed at the end [m/s])``.

    Examples:
        >>> import torch
        >>> imagined_progress(torch.tensor([20.0, 20.0, 0.2]), torch.tensor([0.0, 2.0, -5.0]), 0.05)
        (tensor([1.0000, 1.0025, 0.0040]), tensor([20.0000, 20.1000,  0.0000]))
    """
    speed, acceleration = torch.broadcast_tensors(speed, acceleration)
    braking = acceleration < 0
    stop = torch.where(braking, speed / (-acceleration).clamp_min(1e-9), torch.full_like(speed, dt))  # [s]
    tau = stop.clamp(max=dt)  # time spent moving during the step [s]
    return speed * tau + 0.5 * acceleration * tau**2, (speed + acceleration * dt).clamp_min(0.0)


def imagined_contact(
    xy: Tensor, footprint: Tensor, mask: Tensor, ego_heading: Tensor, *, ego_length: float, ego_width: float
) -> Tensor:
    """Whether each candidate's decoded box overlaps the ego's (separating-axis test).

    Decoded positions are actor minus ego at t+k in the ego frame at t, so the ego sits at the
    origin with its imagined heading; the actor keeps its size and its heading at t (the model
    decodes no heading). Padding never touches.

    Args:
        xy: decoded relative positions [m].
        footprint: length, width [m] and heading at t [rad] of each candidate (ego frame at t).
        mask: valid candidates.
        ego_heading: the ego's heading at t+k relative to t [rad].
        ego_length, ego_width: the ego's size [m].

    Shapes:
        xy: [*B, N, 2]; footprint: [*B, N, 3]; mask: [*B, N]; ego_heading: [*B, 1]. Returns [*B, N] bool.

    Examples:
        >>> import torch
        >>> xy = torch.tensor([[[4.0, 0.0], [6.0, 0.0], [0.0, 3.0]]])  # [1, 3, 2]
        >>> footprint = torch.tensor([[4.5, 1.9, 0.0]]).expand(1, 3, 3)
        >>> imagined_contact(xy, footprint, torch.ones(1, 3, dtype=torch.bool), torch.zeros(1, 1),
        ...                  ego_length=5.0, ego_width=2.0)
        tensor([[ True, False, False]])
    """
    *B, N, _ = xy.shape
    assert footprint.shape == (*B, N, 3), (footprint.shape, (*B, N, 3))
    assert mask.shape == (*B, N) and ego_heading.shape == (*B, 1), (mask.shape, ego_heading.shape, (*B, N))
    actor = box_corners(xy, footprint[..., 2], footprint[..., 0], footprint[..., 1])  # [*B, N, 4, 2]
    ego = box_corners(
        torch.zeros_like(xy), ego_heading.expand(*B, N), xy.new_full((*B, N), ego_length),
        xy.new_full((*B, N), ego_width),
    )  # fmt: skip  # [*B, N, 4, 2]
    return boxes_overlap(actor, ego) & mask


class ImaginationStep(nn.Module):
    """One imagined frame: every valid candidate's h advances under the ego action, then is decoded.

    h_k = ``rollout.step``(h_{k-1}, a) on the valid candidates (packed, as the rollout does), the
    step head decodes (p̂, d̂, R̂) at t+k, the pool head scores the mean of h_1..h_k; the ego's
    speed and heading are integrated from the action (:func:`imagined_progress`, yaw rate · Δt).
    The modules are shared with the model, not copied.

    Args:
        rollout: the model's action-conditioned :class:`~torchrl_riskworld.modules.rssm.ObjectRSSMRollout`.
        step_head: its :class:`~torchrl_riskworld.modules.heads.StepHead`.
        pool_head: its :class:`~torchrl_riskworld.modules.heads.PoolHead`.
        dt: Δt, duration of one step [s].
        ego_length, ego_width: the ego's size [m], for :func:`imagined_contact`.

    Shapes:
        belief, belief_sum: [*B, N, D_h]; step: [*B, 1] int64; mask: [*B, N] bool; ego_speed,
        ego_heading: [*B, 1]; footprint: [*B, N, 3]; action: [*B, A]. Returns belief, belief_sum
        [*B, N, D_h], step, ego_speed, ego_heading, progress [*B, 1], xy [*B, N, 2], dist, curve,
        risk [*B, N] and contact [*B, N] bool; padding holds zeros (False).
    """

    def __init__(
        self, *, rollout: ObjectRSSMRollout, step_head: StepHead, pool_head: PoolHead, dt: float,
        ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH,
    ):  # fmt: skip
        super().__init__()
        if not rollout.action_dim:
            raise ValueError("imagination needs an action-conditioned rollout (RiskWorldConfig.action_dim > 0)")
        self.rollout, self.step_head, self.pool_head = rollout, step_head, pool_head
        self.dt, self.ego_length, self.ego_width = dt, ego_length, ego_width

    def forward(
        self, belief: Tensor, belief_sum: Tensor, step: Tensor, mask: Tensor, ego_speed: Tensor, ego_heading: Tensor,
        footprint: Tensor, action: Tensor,
    ) -> tuple[Tensor, ...]:  # fmt: skip
        *B, N, D = belief.shape
        A = self.rollout.action_dim
        assert D == self.rollout.belief_dim and belief_sum.shape == belief.shape, (belief.shape, belief_sum.shape, D)
        assert mask.shape == (*B, N) and step.shape == (*B, 1), (mask.shape, step.shape, (*B, N))
        assert footprint.shape == (*B, N, 3), (footprint.shape, (*B, N, 3))
        assert ego_speed.shape == (*B, 1) and ego_heading.shape == (*B, 1), (ego_speed.shape, ego_heading.shape)
        assert action.shape == (*B, A), (action.shape, (*B, A))
        rows_action = action.unsqueeze(-2).expand(*B, N, A)[mask]  # [R, A]: the ego's action, for every candidate
        rows, _ = self.rollout.step(belief[mask], rows_action)  # [R, D_h]
        belief = belief.new_zeros(belief.shape)
        belief[mask] = rows  # [*B, N, D_h]
        belief_sum = belief_sum + belief
        step = step + 1
        xy, dist, curve_logit = self.step_head(belief)  # [*B, N, 2], [*B, N], [*B, N]
        mean = belief_sum / step.unsqueeze(-1).to(belief.dtype)  # [*B, N, D_h], mean of h_1..h_k
        risk_logit = self.pool_head(mean.unsqueeze(-2))  # [*B, N] (a one-step "sequence": its mean is itself)
        keep = mask.unsqueeze(-1)
        xy = xy.masked_fill(~keep, 0.0)
        dist = dist.masked_fill(~mask, 0.0)
        curve = torch.sigmoid(curve_logit).masked_fill(~mask, 0.0)
        risk = torch.sigmoid(risk_logit).masked_fill(~mask, 0.0)
        progress, ego_speed = imagined_progress(ego_speed, action[..., _ACCELERATION : _ACCELERATION + 1], self.dt)
        ego_heading = ego_heading + action[..., _YAW_RATE : _YAW_RATE + 1] * self.dt
        contact = imagined_contact(xy, footprint, mask, ego_heading, ego_length=self.ego_length,
                                   ego_width=self.ego_width)  # fmt: skip
        return belief, belief_sum, step, ego_speed, ego_heading, progress, xy, dist, curve, risk, contact


class ImaginationReward(nn.Module):
    """The reward and termination of an imagined step: progress, minus risk, minus contact.

    r_k = ``progress_weight`` · progress_k − ``risk_weight`` · max_i σ(R̂^i_{t+k}) −
    ``collision_penalty`` · [any contact]; terminated on a contact, truncated once k ≥ ``max_steps``.

    Args:
        progress_weight: reward per metre driven [1/m].
        risk_weight: λ, penalty per unit of the step's highest temporal risk.
        collision_penalty: penalty of an imagined contact (the episode then ends).
        max_steps: steps after which an imagination is truncated.

    Shapes:
        progress: [*B, 1] [m]; curve: [*B, N]; contact, mask: [*B, N] bool; step: [*B, 1] int64.
        Returns reward [*B, 1] and terminated, truncated, done [*B, 1] bool.

    Examples:
        >>> import torch
        >>> reward = ImaginationReward(progress_weight=1.0, risk_weight=2.0, collision_penalty=10.0,
        ...     max_steps=3)
        >>> mask = torch.tensor([[True, True, False]])
        >>> r, terminated, truncated, done = reward(torch.tensor([[1.0]]), torch.tensor([[0.1, 0.3, 0.9]]),
        ...                                         torch.zeros(1, 3,
        ...     dtype=torch.bool), mask, torch.tensor([[3]]))
        >>> r, terminated, truncated, done  # 1 - 2 * 0.3 (the padded 0.9 does not count); k = 3 truncates
        (tensor([[0.4000]]), tensor([[False]]), tensor([[True]]), tensor([[True]]))
    """

    def __init__(self, *, progress_weight: float, risk_weight: float, collision_penalty: float, max_steps: int):
        super().__init__()
        for name, value in (("progress_weight", progress_weight), ("risk_weight", risk_weight),
                            ("collision_penalty", collision_penalty)):  # fmt: skip
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.progress_weight, self.risk_weight = progress_weight, risk_weight
        self.collision_penalty, self.max_steps = collision_penalty, max_steps

    def forward(
        self, progress: Tensor, curve: Tensor, contact: Tensor, mask: Tensor, step: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        *B, N = curve.shape
        assert progress.shape == (*B, 1) and step.shape == (*B, 1), (progress.shape, step.shape, B)
        assert contact.shape == (*B, N) and mask.shape == (*B, N), (contact.shape, mask.shape, (*B, N))
        risk = curve.masked_fill(~mask, 0.0).amax(dim=-1, keepdim=True) if N else curve.new_zeros(*B, 1)  # [*B, 1]
        terminated = (contact & mask).any(dim=-1, keepdim=True)  # [*B, 1]
        truncated = step >= self.max_steps
        reward = (self.progress_weight * progress - self.risk_weight * risk
                  - self.collision_penalty * terminated.to(progress.dtype))  # fmt: skip
        return reward, terminated, truncated, terminated | truncated


_STEP_IN = [IMAGINED_BELIEF, IMAGINED_BELIEF_SUM, IMAGINED_STEP, keys.OBJECT_MASK, IMAGINED_EGO_SPEED,
            IMAGINED_EGO_HEADING, IMAGINED_FOOTPRINT, "action"]  # fmt: skip
_STEP_OUT = [IMAGINED_BELIEF, IMAGINED_BELIEF_SUM, IMAGINED_STEP, IMAGINED_EGO_SPEED, IMAGINED_EGO_HEADING,
             IMAGINED_PROGRESS, IMAGINED_XY, IMAGINED_DIST, IMAGINED_CURVE, IMAGINED_RISK, IMAGINED_CONTACT]  # fmt: skip
_REWARD_IN = [IMAGINED_PROGRESS, IMAGINED_CURVE, IMAGINED_CONTACT, keys.OBJECT_MASK, IMAGINED_STEP]
_REWARD_OUT = ["reward", "terminated", "truncated", "done"]


class ObjectImaginationEnv(ModelBasedEnvBase):
    """TorchRL env that imagines every candidate's future under the ego's actions (module docstring).

    Args:
        model: a RiskWorld model (:func:`~torchrl_riskworld.make_riskworld`) with an action-conditioned
            recurrent rollout (``action_dim > 0``, rollout ``"rssm"`` or ``"gru"``). Its modules are
            shared with the env, not copied.

    Keyword Args:
        scene: a window of model inputs (``("objects", ...)``, ``("ego", ...)``, features if the
            model reads them) of batch size [] or [1] (copied into every row) or broadcastable to
            the env's; resets without model inputs start from it. ``reset(window)`` replaces it.
        num_objects: N (default: the scene's).
        batch_size: the env's batch size (default: the scene's, else []).
        max_steps: imagined steps before truncation (default: the model's horizon H).
        action_low, action_high: bounds of the ego action, one per ``keys.EGO_ACTION_FIELDS``.
        progress_weight, risk_weight, collision_penalty: the reward (:class:`ImaginationReward`).
        ego_length, ego_width: the ego's footprint [m] for the contact check.
        reward_module: a TensorDict module reading the imagined step and writing ``reward``,
            ``terminated``, ``truncated`` and ``done`` [*B, 1], used instead of :class:`ImaginationReward`
            (the weights above are then ignored; it decides truncation, e.g.
            :class:`~torchrl_riskworld.rl.policy.PolicyReward`).
        device: torch device of the env (default: the model's).

    Shapes:
        action: [*B, A]; observations as listed in the module docstring; reward [*B, 1].
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        scene: TensorDictBase | None = None,
        num_objects: int | None = None,
        batch_size: Sequence[int] | torch.Size | None = None,
        max_steps: int | None = None,
        action_low: Sequence[float] = ACTION_LOW,
        action_high: Sequence[float] = ACTION_HIGH,
        progress_weight: float = 1.0,
        risk_weight: float = 1.0,
        collision_penalty: float = 100.0,
        ego_length: float = EGO_LENGTH,
        ego_width: float = EGO_WIDTH,
        reward_module: TensorDictModuleBase | None = None,
        device: torch.device | str | None = None,
    ):
        if device is None:
            parameter = next(model.parameters(), None)
            device = parameter.device if parameter is not None else torch.device("cpu")
        rollout = getattr(getattr(model, "rollout", None), "module", None)
        if not isinstance(rollout, ObjectRSSMRollout):
            raise ValueError("ObjectImaginationEnv needs a RiskWorld model with a recurrent rollout ('rssm' or 'gru')")
        if not rollout.action_dim:
            raise ValueError("ObjectImaginationEnv needs an action-conditioned model: build it with "
                             "RiskWorldConfig(action_dim=2) (the paper's model reads no action)")  # fmt: skip
        A = rollout.action_dim
        if len(action_low) != A or len(action_high) != A:
            raise ValueError(f"action_low/action_high need {A} values (the model's action_dim), "
                             f"got {len(action_low)} and {len(action_high)}")  # fmt: skip
        if num_objects is None:
            if scene is None:
                raise ValueError("pass a scene or num_objects")
            num_objects = scene.get(keys.OBJECT_MASK).shape[-1]
        if batch_size is None:
            batch_size = scene.batch_size if scene is not None else torch.Size([])
        heads = model.heads.module
        max_steps = rollout.horizon if max_steps is None else max_steps
        world_model = WorldModelWrapper(
            TensorDictModule(
                ImaginationStep(rollout=rollout, step_head=heads.step, pool_head=heads.pool, dt=heads.dt,
                                ego_length=ego_length, ego_width=ego_width),  # fmt: skip
                in_keys=_STEP_IN,
                out_keys=_STEP_OUT,
            ),
            reward_module
            if reward_module is not None
            else TensorDictModule(
                ImaginationReward(progress_weight=progress_weight, risk_weight=risk_weight,
                                  collision_penalty=collision_penalty, max_steps=max_steps),  # fmt: skip
                in_keys=_REWARD_IN,
                out_keys=_REWARD_OUT,
            ),
        )
        super().__init__(world_model, device=device, batch_size=torch.Size(batch_size))
        # not `self.rollout`: that is EnvBase.rollout
        self.encoder, self.object_rollout, self.heads = model.encoder, rollout, heads
        check = model.check  # the model's input check without the future actions: the agent supplies those
        self.input_check = InputCheck(
            shapes={k: v for k, v in check.shapes.items() if k != keys.EGO_FUTURE_ACTION},
            bool_keys=check.bool_keys,
            limits=check.limits,
            finite_where={k: v for k, v in check.finite_where.items() if k != keys.EGO_FUTURE_ACTION},
            check_finite=check.check_finite,
        )
        self.num_objects, self.max_steps = num_objects, max_steps
        self.ego_length, self.ego_width = ego_length, ego_width
        self._scene: TensorDictBase | None = None
        if scene is not None:
            self.set_scene(scene)
        self._make_specs(num_objects, rollout.belief_dim, A, action_low, action_high)

    def _make_specs(self, N: int, D: int, A: int, low: Sequence[float], high: Sequence[float]) -> None:
        B = tuple(self.batch_size)
        self.observation_spec = Composite(
            {
                IMAGINED_BELIEF: Unbounded((*B, N, D)),
                IMAGINED_BELIEF_SUM: Unbounded((*B, N, D)),
                IMAGINED_STEP: Unbounded((*B, 1), dtype=torch.int64),
                IMAGINED_EGO_SPEED: Unbounded((*B, 1)),
                IMAGINED_EGO_HEADING: Unbounded((*B, 1)),
                IMAGINED_PROGRESS: Unbounded((*B, 1)),
                IMAGINED_XY: Unbounded((*B, N, 2)),
                IMAGINED_DIST: Unbounded((*B, N)),
                IMAGINED_CURVE: Bounded(0.0, 1.0, (*B, N)),
                IMAGINED_RISK: Bounded(0.0, 1.0, (*B, N)),
                IMAGINED_CONTACT: Binary(n=N, shape=(*B, N), dtype=torch.bool),
                IMAGINED_FOOTPRINT: Unbounded((*B, N, 3)),
                keys.OBJECT_MASK: Binary(n=N, shape=(*B, N), dtype=torch.bool),
            },
            shape=B,
        )
        self.action_spec = Bounded(
            low=torch.tensor(low, dtype=torch.float32).expand(*B, A),
            high=torch.tensor(high, dtype=torch.float32).expand(*B, A),
            shape=(*B, A),
        )
        self.reward_spec = Unbounded((*B, 1))
        self.full_done_spec = Composite(
            {name: Categorical(2, (*B, 1), dtype=torch.bool) for name in ("done", "terminated", "truncated")},
            shape=B,
        )

    @property
    def scene(self) -> TensorDictBase | None:
        """The window resets start from (model inputs), or None."""
        return self._scene

    def set_scene(self, scene: TensorDictBase) -> None:
        """Make ``scene`` (a window of model inputs) the start of later resets; it is validated and copied."""
        self.input_check(scene)
        if scene.get(keys.OBJECT_MASK).shape[-1] != self.num_objects:
            raise ValueError(f"the scene has {scene.get(keys.OBJECT_MASK).shape[-1]} candidates, the env "
                             f"{self.num_objects}")  # fmt: skip
        self._scene = scene.select(*self.encoder.in_keys).detach().to(self.device).clone()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and keys.OBJECT_STATE in tensordict.keys(include_nested=True):
            self.set_scene(tensordict)
        if self._scene is None:
            raise ValueError("ObjectImaginationEnv has no scene: pass scene=... or reset(window) with model inputs")
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        scene = self._scene
        if scene.batch_size.numel() == 1:  # one window: encoded once, its k = 0 state copied to the batch
            return self.initial_state(scene.reshape(-1)[0]).expand(batch).clone()
        try:
            scene = scene.expand(batch)
        except RuntimeError as error:
            raise ValueError(f"a scene of batch {list(self._scene.batch_size)} does not broadcast to {list(batch)}") from error
        return self.initial_state(scene.clone())

    def initial_state(self, window: TensorDictBase) -> TensorDict:
        """The k = 0 observation of a window (h_0 of every candidate, observed positions); see the module docstring.

        Shapes:
            window: model inputs of batch size [*B]. Returns a TensorDict of batch size [*B] with
            every observation and done key.
        """
        mask = window.get(keys.OBJECT_MASK)  # [*B, N]
        *B, N = mask.shape
        token = self.encoder(window.select(*self.encoder.in_keys)).get(keys.OBJECT_TOKEN)  # [*B, N, D]
        rows, *_ = self.object_rollout.initial(token[mask])  # h_0 [R, D_h]
        belief = rows.new_zeros(*B, N, self.object_rollout.belief_dim)
        belief[mask] = rows  # [*B, N, D_h]
        _, _, curve_logit = self.heads.step(belief)  # [*B, N]
        risk_logit = self.heads.pool(belief.unsqueeze(-2))  # [*B, N]
        state = window.get(keys.OBJECT_STATE)  # [*B, N, F_obj]
        keep = mask.unsqueeze(-1)
        xy = state[..., [_FIELD["x"], _FIELD["y"]]].masked_fill(~keep, 0.0)  # [*B, N, 2], observed at t
        heading = torch.atan2(state[..., _FIELD["sin_heading"]], state[..., _FIELD["cos_heading"]])
        footprint = torch.stack((state[..., _FIELD["length"]], state[..., _FIELD["width"]], heading), dim=-1)
        footprint = footprint.masked_fill(~keep, 0.0)  # [*B, N, 3]
        ego_heading = xy.new_zeros(*B, 1)
        false = torch.zeros(*B, 1, dtype=torch.bool, device=mask.device)
        return TensorDict(
            {
                IMAGINED_BELIEF: belief,
                IMAGINED_BELIEF_SUM: torch.zeros_like(belief),
                IMAGINED_STEP: torch.zeros(*B, 1, dtype=torch.int64, device=mask.device),
                IMAGINED_EGO_SPEED: window.get(keys.EGO_STATE)[..., _SPEED : _SPEED + 1].clamp_min(0.0),
                IMAGINED_EGO_HEADING: ego_heading,
                IMAGINED_PROGRESS: xy.new_zeros(*B, 1),
                IMAGINED_XY: xy,
                IMAGINED_DIST: distance(xy).masked_fill(~mask, 0.0),
                IMAGINED_CURVE: torch.sigmoid(curve_logit).masked_fill(~mask, 0.0),
                IMAGINED_RISK: torch.sigmoid(risk_logit).masked_fill(~mask, 0.0),
                IMAGINED_CONTACT: imagined_contact(xy, footprint, mask, ego_heading, ego_length=self.ego_length,
                                                   ego_width=self.ego_width),  # fmt: skip
                IMAGINED_FOOTPRINT: footprint,
                keys.OBJECT_MASK: mask.clone(),
                "done": false.clone(),
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=B,
            device=self.device,
        )


def imagined_return(rollout: TensorDictBase) -> Tensor:
    """Sum of the rewards of each imagination up to and including its first done step.

    ``env.rollout(..., break_when_any_done=False)`` resets a finished row and goes on; what
    follows its first ``done`` belongs to another imagination and is not counted.

    Shapes:
        rollout: [*B, T] (time last), with ``("next", "reward")`` and ``("next", "done")`` [*B, T, 1].
        Returns [*B].
    """
    reward = rollout.get(("next", "reward")).squeeze(-1)  # [*B, T]
    done = rollout.get(("next", "done")).squeeze(-1)  # [*B, T]
    before = torch.cumsum(done.to(torch.int64), dim=-1) - done.to(torch.int64)  # dones strictly before step k
    return (reward * (before == 0)).sum(dim=-1)


def score_action_sequences(env: ObjectImaginationEnv, window: TensorDictBase, actions: Tensor) -> Tensor:
    """Imagined return of each of S open-loop action sequences from one window (an MPC scorer).

    Each sequence is played in its own row of the env for ``env.max_steps`` steps; a sequence
    shorter than that repeats its last action. Returns are :func:`imagined_return`.

    Args:
        env: the imagination env.
        window: model inputs at frame t, batch size [] or [1].
        actions: the candidate sequences [S, L, A] (or [S, A]: constant actions).

    Shapes:
        Returns [S].
    """
    if actions.dim() == 2:
        actions = actions.unsqueeze(1)  # [S, 1, A]
    S, L, A = actions.shape
    if window.batch_size not in (torch.Size([]), torch.Size([1])):
        raise ValueError(f"score_action_sequences takes one window (batch [] or [1]), got {list(window.batch_size)}")
    start = env.reset(window.reshape(1).expand(S).clone())
    rows = torch.arange(S, device=actions.device)

    def policy(td: TensorDictBase) -> TensorDictBase:
        k = td.get(IMAGINED_STEP).squeeze(-1).clamp(max=L - 1)  # [S]
        return td.set("action", actions[rows, k])

    rollout = env.rollout(env.max_steps, policy, tensordict=start, auto_reset=False, break_when_any_done=False)
    return imagined_return(rollout)
