"""The object RSSM as an imagination model for model-based agents, in TorchRL's model-based env API.

:class:`ObjectImaginationEnv` (a ``ModelBasedEnvBase``) is reset from a real window and advances every valid
candidate's belief under the ego's action (acceleration [m/s²], yaw rate [rad/s]), decoding the imagined
relations, risk and contact (world model: :class:`ImaginationStep` + :class:`ImaginationReward`).
Observations, reward, exploration types, the MPC scorer :func:`score_action_sequences`: docs/model_based.md.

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
from torchrl_riskworld.geometry import distance
from torchrl_riskworld.keys import (  # the imagination env's observation keys
    IMAGINED_ACTOR_MOTION,
    IMAGINED_BELIEF,
    IMAGINED_BELIEF_SUM,
    IMAGINED_CONTACT,
    IMAGINED_CURVE,
    IMAGINED_DIST,
    IMAGINED_EGO_HEADING,
    IMAGINED_EGO_SPEED,
    IMAGINED_EGO_XY,
    IMAGINED_FOOTPRINT,
    IMAGINED_PROGRESS,
    IMAGINED_RISK,
    IMAGINED_STEP,
    IMAGINED_XY,
)
from torchrl_riskworld.modules.checks import InputCheck
from torchrl_riskworld.modules.rssm import ObjectRSSMRollout
from torchrl_riskworld.rl.imagination_step import (
    ACTION_HIGH,
    ACTION_LOW,
    EGO_LENGTH,
    EGO_WIDTH,
    ImaginationReward,
    ImaginationStep,
    imagined_contact,
    imagined_progress,
    object_footprint,
)

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "EGO_LENGTH",
    "EGO_WIDTH",
    "ImaginationReward",
    "ImaginationStep",
    "ObjectImaginationEnv",
    "imagined_contact",
    "imagined_progress",
    "imagined_return",
    "score_action_sequences",
]

_SPEED = keys.EGO_STATE_FIELDS.index("speed")
_FIELD = {name: i for i, name in enumerate(keys.OBJECT_STATE_FIELDS)}


_STEP_IN = [
    IMAGINED_BELIEF,
    IMAGINED_BELIEF_SUM,
    IMAGINED_STEP,
    keys.OBJECT_MASK,
    IMAGINED_EGO_SPEED,
    IMAGINED_EGO_HEADING,
    IMAGINED_EGO_XY,
    IMAGINED_FOOTPRINT,
    IMAGINED_ACTOR_MOTION,
    "action",
]
_STEP_OUT = [
    IMAGINED_BELIEF,
    IMAGINED_BELIEF_SUM,
    IMAGINED_STEP,
    IMAGINED_EGO_SPEED,
    IMAGINED_EGO_HEADING,
    IMAGINED_PROGRESS,
    IMAGINED_EGO_XY,
    IMAGINED_XY,
    IMAGINED_DIST,
    IMAGINED_CURVE,
    IMAGINED_RISK,
    IMAGINED_CONTACT,
]
_REWARD_IN = [IMAGINED_PROGRESS, IMAGINED_CURVE, IMAGINED_CONTACT, keys.OBJECT_MASK, IMAGINED_STEP]
_REWARD_OUT = ["reward", "terminated", "truncated", "done"]


def _action_rollout(
    model: nn.Module, action_low: Sequence[float], action_high: Sequence[float]
) -> ObjectRSSMRollout:
    """The model's action-conditioned recurrent rollout, checked against the action bounds."""
    rollout = getattr(getattr(model, "rollout", None), "module", None)
    if not isinstance(rollout, ObjectRSSMRollout):
        raise ValueError(
            "ObjectImaginationEnv needs a RiskWorld model with a recurrent rollout ('rssm' or 'gru')"
        )
    if not rollout.action_dim:
        raise ValueError(
            "ObjectImaginationEnv needs an action-conditioned model: build it with "
            "RiskWorldConfig(action_dim=2) (the paper's model reads no action)"
        )
    A = rollout.action_dim
    if len(action_low) != A or len(action_high) != A:
        raise ValueError(
            f"action_low/action_high need {A} values (the model's action_dim), "
            f"got {len(action_low)} and {len(action_high)}"
        )
    return rollout


def _without_future_actions(check: InputCheck) -> InputCheck:
    """The model's input check without the future actions: the agent supplies those."""
    return InputCheck(
        shapes={k: v for k, v in check.shapes.items() if k != keys.EGO_FUTURE_ACTION},
        bool_keys=check.bool_keys,
        limits=check.limits,
        finite_where={k: v for k, v in check.finite_where.items() if k != keys.EGO_FUTURE_ACTION},
        check_finite=check.check_finite,
    )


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
        rollout = _action_rollout(model, action_low, action_high)
        if num_objects is None:
            if scene is None:
                raise ValueError("pass a scene or num_objects")
            num_objects = scene.get(keys.OBJECT_MASK).shape[-1]
        if batch_size is None:
            batch_size = scene.batch_size if scene is not None else torch.Size([])
        heads = model.heads.module
        max_steps = rollout.horizon if max_steps is None else max_steps
        if reward_module is None:
            reward_module = TensorDictModule(
                ImaginationReward(
                    progress_weight=progress_weight,
                    risk_weight=risk_weight,
                    collision_penalty=collision_penalty,
                    max_steps=max_steps,
                ),
                in_keys=_REWARD_IN,
                out_keys=_REWARD_OUT,
            )
        step = ImaginationStep(
            rollout=rollout,
            step_head=heads.step,
            pool_head=heads.pool,
            dt=heads.dt,
            ego_length=ego_length,
            ego_width=ego_width,
        )
        step_module = TensorDictModule(step, in_keys=_STEP_IN, out_keys=_STEP_OUT)
        world_model = WorldModelWrapper(step_module, reward_module)
        super().__init__(world_model, device=device, batch_size=torch.Size(batch_size))
        # not `self.rollout`: that is EnvBase.rollout
        self.encoder, self.object_rollout, self.heads = model.encoder, rollout, heads
        self.input_check = _without_future_actions(model.check)
        self.num_objects, self.max_steps = num_objects, max_steps
        self.ego_length, self.ego_width = ego_length, ego_width
        self._scene: TensorDictBase | None = None
        if scene is not None:
            self.set_scene(scene)
        self._make_specs(num_objects, rollout.belief_dim, rollout.action_dim, action_low, action_high)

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
                IMAGINED_EGO_XY: Unbounded((*B, 2)),
                IMAGINED_ACTOR_MOTION: Unbounded((*B, N, 4)),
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
            raise ValueError(
                f"the scene has {scene.get(keys.OBJECT_MASK).shape[-1]} candidates, the env "
                f"{self.num_objects}"
            )
        self._scene = scene.select(*self.encoder.in_keys).detach().to(self.device).clone()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None and keys.OBJECT_STATE in tensordict.keys(include_nested=True):
            self.set_scene(tensordict)
        if self._scene is None:
            raise ValueError(
                "ObjectImaginationEnv has no scene: pass scene=... or reset(window) with model inputs"
            )
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        scene = self._scene
        if scene.batch_size.numel() == 1:  # one window: encoded once, its k = 0 state copied to the batch
            return self.initial_state(scene.reshape(-1)[0]).expand(batch).clone()
        try:
            scene = scene.expand(batch)
        except RuntimeError as error:
            raise ValueError(
                f"a scene of batch {list(self._scene.batch_size)} does not broadcast to {list(batch)}"
            ) from error
        return self.initial_state(scene.clone())

    def initial_state(self, window: TensorDictBase) -> TensorDict:
        """The k = 0 observation of a window (h_0 of every candidate, observed positions); see the module
        docstring.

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
        state = window.get(keys.OBJECT_STATE)  # [*B, N, F_obj]
        keep = mask.unsqueeze(-1)
        xy = state[..., [_FIELD["x"], _FIELD["y"]]].masked_fill(~keep, 0.0)  # [*B, N, 2], observed at t
        ego_speed = window.get(keys.EGO_STATE)[..., _SPEED : _SPEED + 1]  # [*B, 1]
        own_velocity = state[..., [_FIELD["vx"], _FIELD["vy"]]] + torch.cat(
            (ego_speed, torch.zeros_like(ego_speed)), dim=-1
        ).unsqueeze(-2)  # [*B, N, 2]: the actor's velocity, not relative to the ego
        actor_motion = torch.cat((xy, own_velocity), dim=-1).masked_fill(~keep, 0.0)  # [*B, N, 4]
        kinematic = self.heads.kinematic  # k = 0: where the actor is, no time elapsed
        prior, elapsed = (xy, torch.zeros_like(xy[..., 0])) if kinematic else (None, None)
        _, _, curve_logit = self.heads.step(belief, prior, elapsed)  # [*B, N]
        risk_logit = self.heads.pool(belief.unsqueeze(-2))  # [*B, N]
        footprint = object_footprint(state, mask)  # [*B, N, 3]
        ego_heading = xy.new_zeros(*B, 1)
        false = torch.zeros(*B, 1, dtype=torch.bool, device=mask.device)
        return TensorDict(
            {
                IMAGINED_BELIEF: belief,
                IMAGINED_BELIEF_SUM: torch.zeros_like(belief),
                IMAGINED_STEP: torch.zeros(*B, 1, dtype=torch.int64, device=mask.device),
                IMAGINED_EGO_SPEED: ego_speed.clamp_min(0.0),
                IMAGINED_EGO_HEADING: ego_heading,
                IMAGINED_EGO_XY: xy.new_zeros(*B, 2),
                IMAGINED_ACTOR_MOTION: actor_motion,
                IMAGINED_PROGRESS: xy.new_zeros(*B, 1),
                IMAGINED_XY: xy,
                IMAGINED_DIST: distance(xy).masked_fill(~mask, 0.0),
                IMAGINED_CURVE: torch.sigmoid(curve_logit).masked_fill(~mask, 0.0),
                IMAGINED_RISK: torch.sigmoid(risk_logit).masked_fill(~mask, 0.0),
                IMAGINED_CONTACT: imagined_contact(
                    xy, footprint, mask, ego_heading, ego_length=self.ego_length, ego_width=self.ego_width
                ),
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
        raise ValueError(
            f"score_action_sequences takes one window (batch [] or [1]), got {list(window.batch_size)}"
        )
    start = env.reset(window.reshape(1).expand(S).clone())
    rows = torch.arange(S, device=actions.device)

    def policy(td: TensorDictBase) -> TensorDictBase:
        k = td.get(IMAGINED_STEP).squeeze(-1).clamp(max=L - 1)  # [S]
        return td.set("action", actions[rows, k])

    rollout = env.rollout(
        env.max_steps, policy, tensordict=start, auto_reset=False, break_when_any_done=False
    )
    return imagined_return(rollout)
