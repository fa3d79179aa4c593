"""``RiskMonitor``: a TorchRL transform that runs RiskWorld causally on a live env's observations.

At every reset and step it appends the env's world-frame frame to a per-env history of the last K frames,
builds the model's inputs at the newest frame as training did (frames up to t only) and writes every
candidate's risk, time-to-risk, minimum distance, flag and the top actor under ``("monitor", ...)``.
Reset handling, outputs, NaN policy and the transform contract are in ``docs/rl.md``.

Examples:
    >>> import torch
    >>> from torchrl.envs import SerialEnv, TransformedEnv, check_env_specs
    >>> from torchrl_riskworld import RiskWorldConfig, make_riskworld
    >>> from torchrl_riskworld.rl import RiskMonitor, make_highway_env
    >>> cfg = RiskWorldConfig.tiny(use_world_features=False)
    >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
    <torch._C.Generator object at ...>
    >>> env = TransformedEnv(
    ...     SerialEnv(2, lambda: make_highway_env(scenario="interactive", family="intersection",
    ...     max_objects=4)),
    ...     RiskMonitor(make_riskworld(cfg), history_len=cfg.history_len, threshold=cfg.threshold),
    ... )
    >>> check_env_specs(env, seed=0)
    >>> rollout = env.rollout(3)
    >>> rollout["next", "monitor", "risk"].shape, rollout["next", "monitor", "top_actor"].shape
    (torch.Size([2, 3, 4]), torch.Size([2, 3]))
    >>> bool(rollout["next", "monitor", "ttr"].isnan().any())
    False
    >>> env.close()
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import checkpoint_temperature, model_from_checkpoint
from torchrl_riskworld.modules.quantization import quantize_int8
from torchrl_riskworld.rl.screening import screen_frame
from torchrl_riskworld.rl.world import FrameHistory
from torchrl_riskworld.runtime import intra_op_threads

IN_KEYS = (keys.WORLD_EGO, keys.WORLD_OBJECTS, keys.OBJECT_ID)
OUT_KEYS = (
    keys.MONITOR_RISK,
    keys.MONITOR_TTR,
    keys.MONITOR_MIN_DIST,
    keys.MONITOR_FLAG,
    keys.MONITOR_TOP_ACTOR,
    keys.MONITOR_UNKNOWN,
    keys.MONITOR_VALID,
    keys.MONITOR_FAULTS,
)
ON_FAULT = ("flag", "raise")


class MonitorFaultError(ValueError):
    """``RiskMonitor(on_fault="raise")`` met an input it cannot trust or a score it cannot report; the
    message names the env, the slot, the actor id and what is wrong."""


class RiskMonitorFaultWarning(RuntimeWarning):
    """``RiskMonitor(on_fault="flag")`` reported objects as unknown at a step (the message says why)."""


_SCORED = ("monitor", "_scored")  # internal: [R, N] the slot got a finite score


def _episode_starts(steps: TensorDictBase) -> Tensor:
    """[*B, T] bool: t = 0, and every step where a new episode begins (``is_init``, else after a done)."""
    starts = torch.zeros(steps.batch_size, dtype=torch.bool, device=steps.device)
    if "is_init" in steps.keys():
        starts |= steps.get("is_init").reshape(steps.batch_size)
    elif ("next", "done") in steps.keys(include_nested=True):
        done = steps.get(("next", "done")).reshape(steps.batch_size)
        starts[..., 1:] |= done[..., :-1]
    starts[..., 0] = True
    return starts


class RiskMonitor(Transform):
    """Per-object risk from a RiskWorld model at every step of a (batched) TorchRL env.

    Args:
        model: a RiskWorld model (``make_riskworld``; ``use_world_features=False``), run in eval
            mode without gradients; it writes ``keys.RISK_LOGIT``, ``keys.TTR``, ``keys.MIN_DIST``.
        history_len: K, frames of history the model reads (its ``cfg.history_len``).
        threshold: η, the decision threshold on σ(r) behind ``("monitor", "flag")``.
        temperature: T > 0: ``("monitor", "risk")`` is σ(r / T), the score recalibrated by a
            temperature fitted on validation (``experiments.calibration --write-temperature``;
            ``from_checkpoint`` reads the checkpoint's, 1.0 when none is stored). The flag keeps
            the operating point η was chosen at: it is σ(r) ≥ η whatever T, so T changes the
            reported probability, not which objects are flagged.
        fill: ttr where the risk curve never crosses, and ttr / min_dist in padded slots
            (+inf: "no risk within the horizon"; pass a finite value such as the horizon in
            seconds to feed the keys to a network).
        in_keys: world ego rows [*B, 8], world object rows [*B, N, 8], object ids [*B, N]
            (default ``keys.WORLD_EGO``, ``keys.WORLD_OBJECTS``, ``keys.OBJECT_ID``).
        out_keys: risk, ttr, min_dist, flag, top actor, unknown, valid, faults (default the
            ``keys.MONITOR_*`` keys). A model
            that writes ``keys.RISK_STD`` (:class:`~torchrl_riskworld.modules.uncertainty.SampledRollouts`)
            also gives ``keys.MONITOR_RISK_STD`` [*B, N], the spread of the risk over sampled rollouts.
        reset_key: the parent's reset key (default its only one).
        max_objects: the most candidates the model takes (its ``cfg.max_objects``; ``from_checkpoint``
            sets it): of more observed objects the nearest are scored and the others are reported
            unknown; None: every observed slot.
        on_fault: what an input the monitor cannot trust (see :mod:`~torchrl_riskworld.rl.screening`), an
            object it cannot score (beyond ``max_objects``) or a non-finite score does. ``"flag"`` (the
            default): the step returns; every such object is *unknown* — ``("monitor", "unknown")`` True,
            flagged, risk 1, ttr and min_dist 0, the worst case in every output —, ``("monitor", "valid")``
            is False, ``("monitor", "faults")`` counts them and a :class:`RiskMonitorFaultWarning` says why.
            ``"raise"``: :class:`MonitorFaultError` naming them.
        num_threads: torch intra-op threads while the monitor runs (restored afterwards); 1 by
            default, since a step's inputs are tiny and threads only wait on each other (20 ms
            instead of 0.01 ms per layer norm on a loaded 2-core machine); None leaves torch's setting.
        exploration_type: the :func:`~torchrl.envs.utils.set_exploration_type` the model runs under.
            DETERMINISTIC (the default): the monitor reports the means' future whatever the
            surrounding code sets (a ``Collector`` steps its env under RANDOM); RANDOM: one sampled
            future per step; None: whatever the surrounding code sets (outside any block, the means:
            the model is in eval mode).

    Shapes:
        Reads the in_keys with the env's batch dims *B; writes the out_keys [*B, N] (top actor [*B]),
        aligned with the observation's object slots.

    TorchRL's transform checks (``tests/rl/test_monitor_contract.py``): single, serial and parallel
    envs in both orders, ``Compose`` and env rollouts pass, and the inverse is the identity (actions
    pass untouched). Called as a module on one tensordict it raises: its output at t depends on the
    episode's previous K frames and on the env's resets, which one step does not carry. Logged data —
    a recorded rollout, a collector's batch, consecutive steps out of a replay buffer — is scored along
    its time dimension by :meth:`score`, with the same numbers as stepping the env (docs/rl.md,
    "RiskMonitor and TorchRL's transform contract").
    """

    def __init__(
        self,
        model: torch.nn.Module,
        *,
        history_len: int,
        threshold: float = 0.5,
        temperature: float = 1.0,
        fill: float = math.inf,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        reset_key: NestedKey | None = None,
        num_threads: int | None = 1,
        max_objects: int | None = None,
        exploration_type: ExplorationType | None = ExplorationType.DETERMINISTIC,
        on_fault: str = "flag",
    ):
        if on_fault not in ON_FAULT:
            raise ValueError(f"on_fault must be one of {ON_FAULT}, got {on_fault!r}")
        if max_objects is not None and max_objects < 1:
            raise ValueError(f"max_objects must be >= 1 or None, got {max_objects}")
        in_keys = list(IN_KEYS if in_keys is None else in_keys)
        out_keys = list(OUT_KEYS if out_keys is None else out_keys)
        if len(in_keys) != len(IN_KEYS) or len(out_keys) != len(OUT_KEYS):
            raise ValueError(
                f"RiskMonitor takes {len(IN_KEYS)} in_keys {IN_KEYS} and {len(OUT_KEYS)} out_keys "
                f"{OUT_KEYS}, got {in_keys} and {out_keys}"
            )
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        reads = set(getattr(model, "in_keys", ()))
        if {keys.SCENE_FEATURE, keys.OBJECT_FEATURE} & reads:
            raise ValueError(
                "RiskMonitor feeds object states only, but the model reads video features "
                "(use_world_features=True): use a model trained with use_world_features=False"
            )
        if not isinstance(history_len, int) or history_len < 1:
            raise ValueError(f"history_len must be an int >= 1, got {history_len!r}")
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must lie in (0, 1), got {threshold}")
        if not (temperature > 0 and math.isfinite(temperature)):
            raise ValueError(f"temperature must be finite and > 0, got {temperature}")
        if math.isnan(fill):
            raise ValueError("fill must not be NaN")
        self.model = model.eval()
        # A model with sampled rollouts (modules.uncertainty.SampledRollouts) also gives the risk's spread.
        self.with_spread = keys.RISK_STD in set(getattr(model, "out_keys", ()))
        self.history_len, self.threshold, self.fill = history_len, float(threshold), float(fill)
        self.temperature = float(temperature)
        self._reset_key = reset_key
        self.num_threads = num_threads
        self.max_objects = max_objects
        self.exploration_type = exploration_type
        self.on_fault = on_fault
        self._histories: list[FrameHistory] | None = None  # K frames per env (flattened batch)
        self._last: TensorDictBase | None = None  # the last outputs [*B], for envs a partial reset keeps

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike, *, device: torch.device | str = "cpu", int8: bool = False, **kwargs
    ) -> RiskMonitor:
        """A monitor running a trained checkpoint (on ``device``), with its K, N, validation threshold η
        and stored temperature T (1.0 when none is).

        ``int8``: run an int8 dynamically quantised copy
        (:func:`~torchrl_riskworld.modules.quantization.quantize_int8`; CPU only; its latency and accuracy
        are in benchmarks/RESULTS.md).
        """
        model, cfg, eta = model_from_checkpoint(path)
        if int8 and torch.device(device).type != "cpu":
            raise ValueError(f"int8 quantisation runs on a CPU, not on {device}")
        model = quantize_int8(model) if int8 else model.to(device)
        kwargs.setdefault("threshold", eta)
        kwargs.setdefault("temperature", checkpoint_temperature(path))
        kwargs.setdefault("max_objects", cfg.max_objects)
        return cls(model, history_len=cfg.history_len, **kwargs)

    def train(self, mode: bool = True) -> RiskMonitor:
        """The transform's mode; the model stays in eval mode (sampling is the ``exploration_type``'s
        choice)."""
        super().train(mode)
        self.model.eval()
        return self

    # --- state ----------------------------------------------------------------------------------
    @property
    def num_frames(self) -> list[int]:
        """Frames held in each env's history (flattened batch order); empty before the first reset."""
        return [] if self._histories is None else [len(history) for history in self._histories]

    @property
    def reset_key(self) -> NestedKey:
        if self._reset_key is not None:
            return self._reset_key
        reset_keys = self.parent.reset_keys if self.parent is not None else ["_reset"]
        if len(reset_keys) != 1:
            raise RuntimeError(f"the parent env has reset keys {reset_keys}: pass RiskMonitor(reset_key=...)")
        return reset_keys[0]

    # --- transform API --------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        count = batch.numel()
        reset = None if tensordict is None else tensordict.get(self.reset_key, None)
        if reset is None or self._histories is None or len(self._histories) != count:
            reset = torch.ones(count, dtype=torch.bool)
        else:  # [*B] or [*B, 1] -> [B]
            reset = reset.reshape(count, -1).any(-1).cpu()
        if self._histories is None or len(self._histories) != count:
            self._histories = [FrameHistory(self.history_len) for _ in range(count)]
        for index in reset.nonzero().flatten().tolist():
            self._histories[index].clear()
        return self._update(tensordict_reset, reset)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._histories is None:
            raise RuntimeError("RiskMonitor saw a step before any reset: reset the env first")
        count = next_tensordict.batch_size.numel()
        if len(self._histories) != count:
            raise RuntimeError(
                f"RiskMonitor holds {len(self._histories)} histories but the step has {count} envs"
            )
        return self._update(next_tensordict, torch.ones(count, dtype=torch.bool))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "RiskMonitor keeps per-env history across steps: use it inside a TransformedEnv, or score "
            "logged steps along their time dimension with monitor.score(trajectory)"
        )

    @torch.no_grad()
    def score(self, trajectory: TensorDictBase, *, time_dim: int = -1) -> TensorDictBase:
        """The monitor's outputs along logged steps: what it would have written, stepping the env, at each.

        ``trajectory`` holds the in_keys at every step with batch dims ``[*B, T]`` (the time dimension at
        ``time_dim``): an ``env.rollout(...)``, a collector's batch, or consecutive steps sampled from a
        replay buffer and reshaped to ``[*B, T]``. Each env's history starts at t = 0 and restarts where a
        new episode begins: where ``"is_init"`` (TorchRL's ``InitTracker``) is True when the trajectory has
        it, else after a step whose ``("next", "done")`` is True. Steps are scored as a live env's would
        be — a reset frame with a cleared history, every other frame appended — so the outputs equal the
        ones a monitor wrote while the steps were collected, from an episode start on (a trajectory that
        starts inside an episode lacks the history before its first step). The monitor's own live state is
        left untouched.

        Returns:
            A tensordict of batch size ``[*B, T]`` (time at ``time_dim``) with the out_keys
            (and ``keys.MONITOR_RISK_STD`` for a model with sampled rollouts).
        """
        if trajectory.batch_dims < 1:
            raise ValueError("RiskMonitor.score needs a trajectory with a time dimension, batch size [*B, T]")
        time_dim = time_dim % trajectory.batch_dims
        steps = trajectory.transpose(time_dim, -1) if time_dim != trajectory.batch_dims - 1 else trajectory
        T = steps.batch_size[-1]
        count = steps.batch_size[:-1].numel()
        starts = _episode_starts(steps)  # [*B, T] bool
        saved = self._histories, self._last
        try:
            self._histories = [FrameHistory(self.history_len) for _ in range(count)]
            self._last = None
            outputs = []
            for t in range(T):
                step = steps[..., t].select(*self.in_keys, strict=True)
                for index in starts[..., t].reshape(count).nonzero().flatten().tolist():
                    self._histories[index].clear()
                outputs.append(self._update(step, torch.ones(count, dtype=torch.bool)).exclude(*self.in_keys))
        finally:
            self._histories, self._last = saved
        out = torch.stack(outputs, dim=len(steps.batch_size) - 1)
        return out.transpose(time_dim, -1) if time_dim != trajectory.batch_dims - 1 else out

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        id_spec = observation_spec[self.in_keys[2]]
        shape, device = id_spec.shape, id_spec.device  # [*B, N]
        real = dict(shape=shape, dtype=torch.float32, device=device)
        risk, ttr, min_dist, flag, top, unknown, valid, faults = self.out_keys
        observation_spec[risk] = Bounded(low=0.0, high=1.0, **real)
        observation_spec[ttr] = Unbounded(**real)
        observation_spec[min_dist] = Unbounded(**real)
        observation_spec[flag] = Categorical(2, shape=shape, dtype=torch.bool, device=device)
        observation_spec[top] = Unbounded(shape=shape[:-1], dtype=torch.int64, device=device)
        observation_spec[unknown] = Categorical(2, shape=shape, dtype=torch.bool, device=device)
        observation_spec[valid] = Categorical(2, shape=shape[:-1], dtype=torch.bool, device=device)
        observation_spec[faults] = Unbounded(shape=shape[:-1], dtype=torch.int64, device=device)
        if self.with_spread:
            observation_spec[keys.MONITOR_RISK_STD] = Bounded(low=0.0, high=1.0, **real)
        return observation_spec

    # --- the monitor ----------------------------------------------------------------------------
    def _update(self, tensordict: TensorDictBase, active: Tensor) -> TensorDictBase:
        """Append the frame of the ``active`` envs [B] to their histories and write every env's outputs."""
        with intra_op_threads(self.num_threads):
            return self._update_unthreaded(tensordict, active)

    def _update_unthreaded(self, tensordict: TensorDictBase, active: Tensor) -> TensorDictBase:
        world_ego, world_objects, ids = (tensordict.get(key) for key in self.in_keys)
        batch = tensordict.batch_size
        N = ids.shape[-1]
        if ids.shape != (*batch, N) or world_ego.shape[:-1] != batch or world_objects.shape[:-1] != ids.shape:
            raise ValueError(
                f"RiskMonitor: {self.in_keys} have shapes {tuple(world_ego.shape)}, "
                f"{tuple(world_objects.shape)}, {tuple(ids.shape)}; expected [*B, 8], [*B, N, 8], "
                f"[*B, N] with *B = {tuple(batch)}"
            )
        # Everything stays on the observation's device; only the windows go to the model's.
        flat_ego, flat_objects, flat_ids = (
            x.reshape(batch.numel(), *x.shape[len(batch) :]) for x in (world_ego, world_objects, ids)
        )
        screen = screen_frame(flat_ego, flat_objects, flat_ids)
        rows = active.nonzero().flatten().tolist()
        active_rows = set(rows)
        reasons = [line for env, line in screen.reasons if env in active_rows]
        scored = N if self.max_objects is None else min(N, self.max_objects)  # the nearest the model can take
        windows, placed = [], []
        for position, index in enumerate(rows):
            history = self._histories[index]
            if not bool(screen.ego_trusted[index]):
                history.clear()  # the frame cannot be placed: the history restarts at the next trusted one
                continue
            kept = flat_objects[index].masked_fill(~screen.trusted[index].unsqueeze(-1), 0.0)
            history.append(flat_ego[index], kept, screen.ids[index])
            if scored == 0:  # an env with no object slots: nothing to score, an empty valid answer
                continue
            window = history.window(max_objects=scored)
            if N > scored:  # only then can an object be left out (no host sync on the usual step)
                self._name_unscored(window, screen.ids[index][screen.trusted[index]], index, scored, reasons)
            windows.append(window)
            placed.append(position)
        outputs = self._blank(len(rows), N, flat_ids.device)
        if placed:
            predicted = self._predict(torch.cat(windows), screen.ids[[rows[p] for p in placed]], reasons)
            outputs[torch.tensor(placed, dtype=torch.long, device=flat_ids.device)] = predicted
        outputs = self._fail_safe(outputs, screen.observed[rows], screen.ego_trusted[rows], reasons)
        if self._last is None or self._last.batch_size != (len(flat_ids),) or len(rows) == len(flat_ids):
            last = outputs
        else:
            last = self._last.clone()
            last[torch.tensor(rows, dtype=torch.long, device=flat_ids.device)] = outputs
        self._last = last
        device = tensordict.device if tensordict.device is not None else ids.device
        written = list(zip(OUT_KEYS, self.out_keys, strict=True))
        if self.with_spread:
            written.append((keys.MONITOR_RISK_STD, keys.MONITOR_RISK_STD))
        for key, out_key in written:
            value = last.get(key)
            tensordict.set(out_key, value.reshape(batch + value.shape[1:]).to(device))
        return tensordict

    @staticmethod
    def _name_unscored(
        window: TensorDictBase, trusted_ids: Tensor, index: int, scored: int, reasons: list[str]
    ):
        """Add a line to ``reasons`` for the trusted objects the window left out (beyond the ``scored``
        nearest)."""
        kept = set(window.get(keys.OBJECT_ID)[window.get(keys.OBJECT_MASK)].tolist())
        beyond = sorted(set(trusted_ids.tolist()) - kept)
        if beyond:
            reasons.append(f"env {index}: actor ids {beyond} beyond the {scored} the model scores")

    def _blank(self, count: int, N: int, device) -> TensorDictBase:
        """Outputs of ``count`` envs with nothing scored: padding values, ``scored`` all False."""
        real = dict(dtype=torch.float32, device=device)
        values = {
            keys.MONITOR_RISK: torch.zeros(count, N, **real),
            keys.MONITOR_TTR: torch.full((count, N), self.fill, **real),
            keys.MONITOR_MIN_DIST: torch.full((count, N), self.fill, **real),
            keys.MONITOR_FLAG: torch.zeros(count, N, dtype=torch.bool, device=device),
            keys.MONITOR_TOP_ACTOR: torch.full((count,), -1, dtype=torch.int64, device=device),
            _SCORED: torch.zeros(count, N, dtype=torch.bool, device=device),
        }
        if self.with_spread:
            values[keys.MONITOR_RISK_STD] = torch.zeros(count, N, **real)
        return TensorDict(values, batch_size=[count], device=device)

    def _fail_safe(self, outputs: TensorDictBase, observed: Tensor, ego_trusted: Tensor, reasons: list[str]):
        """Every observed object that was not scored becomes unknown: the worst case in every output."""
        unknown = observed & ~outputs.pop(_SCORED)  # [R, N]
        faults = (~ego_trusted).long() + unknown.sum(-1)  # [R]
        if reasons:
            message = "; ".join(reasons[:5]) + (f"; and {len(reasons) - 5} more" if len(reasons) > 5 else "")
            if self.on_fault == "raise":
                raise MonitorFaultError(f"RiskMonitor: {message}")
            warnings.warn(
                f"RiskMonitor: reporting unknown objects: {message}", RiskMonitorFaultWarning, stacklevel=2
            )
        outputs.set(keys.MONITOR_RISK, outputs.get(keys.MONITOR_RISK).masked_fill(unknown, 1.0))
        outputs.set(keys.MONITOR_TTR, outputs.get(keys.MONITOR_TTR).masked_fill(unknown, 0.0))
        outputs.set(keys.MONITOR_MIN_DIST, outputs.get(keys.MONITOR_MIN_DIST).masked_fill(unknown, 0.0))
        outputs.set(keys.MONITOR_FLAG, outputs.get(keys.MONITOR_FLAG) | unknown)
        outputs.set(keys.MONITOR_UNKNOWN, unknown)
        outputs.set(keys.MONITOR_FAULTS, faults)
        outputs.set(keys.MONITOR_VALID, faults == 0)
        return outputs

    @torch.no_grad()
    def _predict(self, windows: TensorDictBase, ids: Tensor, reasons: list[str]) -> TensorDictBase:
        """Model outputs for B windows, moved into the observation's slots (``ids`` [B, N], -1 where nothing
        trusted is observed). ``_SCORED`` marks the slots that got a finite score; a non-finite one adds a
        line to ``reasons``."""
        parameter = next(self.model.parameters(), None)  # (a parameter-free model runs on the CPU)
        device = parameter.device if parameter is not None else torch.device("cpu")
        if self.exploration_type is None:
            out = self.model(windows.to(device))
        else:
            with set_exploration_type(self.exploration_type):
                out = self.model(windows.to(device))
        out = out.to(ids.device)
        mask = out.get(keys.OBJECT_MASK)  # [B, N'] window slots
        logit = out.get(keys.RISK_LOGIT)
        min_dist = out.get(keys.MIN_DIST)
        finite = torch.isfinite(logit) & ~torch.isnan(min_dist)
        bad = ~finite & mask
        if bool(bad.any()):
            reasons.append(
                "the model gave non-finite risk logits or distances for actor ids "
                f"{out.get(keys.OBJECT_ID)[bad].tolist()}"
            )
        mask = mask & finite  # a non-finite score is never reported as a score
        risk = torch.sigmoid(logit / self.temperature).masked_fill(~mask, 0.0)  # same order as σ(r)
        ttr = out.get(keys.TTR).nan_to_num(nan=self.fill).masked_fill(~mask, self.fill)
        min_dist = min_dist.masked_fill(~mask, self.fill)
        flag = mask & (torch.sigmoid(logit) >= self.threshold)
        window_ids = out.get(keys.OBJECT_ID)  # [B, N'], -1 padding
        top_slot = risk.masked_fill(~flag, -1.0).argmax(-1, keepdim=True) if risk.shape[-1] else None
        top = (
            torch.where(flag.any(-1), window_ids.gather(-1, top_slot).squeeze(-1), -1)
            if top_slot is not None
            else torch.full(ids.shape[:1], -1, dtype=torch.int64, device=ids.device)
        )  # [B]
        # window slot -> observation slot, by actor id (both nearest first, but ids are what is stable)
        match = (
            (ids.unsqueeze(-1) == window_ids.unsqueeze(-2)) & (ids >= 0).unsqueeze(-1) & mask.unsqueeze(-2)
        )
        found = match.any(-1)  # [B, N] observation slots with a prediction
        source = match.float().argmax(-1) if match.shape[-1] else torch.zeros_like(ids)  # [B, N]

        def align(value: Tensor, empty) -> Tensor:
            if value.shape[-1] == 0:
                return torch.full(ids.shape, empty, dtype=value.dtype, device=ids.device)
            return torch.where(found, value.gather(-1, source), torch.as_tensor(empty, dtype=value.dtype))

        spread = {}
        if self.with_spread:
            spread[keys.MONITOR_RISK_STD] = align(out.get(keys.RISK_STD).masked_fill(~mask, 0.0), 0.0).float()
        return TensorDict(
            {
                **spread,
                keys.MONITOR_RISK: align(risk, 0.0).float(),
                keys.MONITOR_TTR: align(ttr, self.fill).float(),
                keys.MONITOR_MIN_DIST: align(min_dist, self.fill).float(),
                keys.MONITOR_FLAG: align(flag, False),
                keys.MONITOR_TOP_ACTOR: top,
                _SCORED: found,
            },
            batch_size=ids.shape[:1],
            device=ids.device,
        )

    def extra_repr(self) -> str:
        return (
            f"history_len={self.history_len}, threshold={self.threshold}, temperature={self.temperature}, "
            f"fill={self.fill}"
        )
