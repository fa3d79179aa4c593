"""A batched TorchRL env of hand-written world frames, and a model whose outputs are closed-form.

``ScriptedFrames``: env b drives at 20 m/s along +x (1 m per frame) with ``len(gaps[b])`` actors
ahead, actor k (id k + 1) at a fixed gap ``gaps[b][k]`` [m] in the same lane; the observation lists
them farthest first after one padding slot, so the monitor must align by id, not by position.

``ClosedFormModel``: risk logit 12 - distance, ttr distance / 10 s within 20 m (NaN beyond), and
"min_dist" = the number of history frames the monitor fed for the candidate (exposes its memory).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_riskworld import keys

SPEED = 20.0  # [m/s]
DT = 0.05  # [s]


class ScriptedFrames(EnvBase):
    def __init__(self, gaps: list[list[float]], num_slots: int = 4):
        super().__init__(batch_size=[len(gaps)])
        self.gaps, self.num_slots = gaps, num_slots
        B, N = len(gaps), num_slots
        self.observation_spec = Composite(
            {
                keys.WORLD_EGO: Unbounded((B, 8)),
                keys.WORLD_OBJECTS: Unbounded((B, N, 8)),
                keys.OBJECT_ID: Unbounded((B, N), dtype=torch.int64),
            },
            shape=(B,),
        )
        self.action_spec = Unbounded((B, 1))
        self.reward_spec = Unbounded((B, 1))
        self.t = torch.zeros(B, dtype=torch.long)

    def frame(self) -> TensorDict:
        B, N = self.batch_size[0], self.num_slots
        ego = torch.zeros(B, 8)
        ego[:, 0] = self.t.float() * SPEED * DT  # x [m]
        ego[:, 3], ego[:, 6], ego[:, 7] = SPEED, 4.5, 2.0  # speed, length, width
        objects = torch.zeros(B, N, 8)
        ids = torch.full((B, N), -1, dtype=torch.int64)
        for b, gaps in enumerate(self.gaps):
            for k, gap in enumerate(gaps):
                slot = N - 1 - k  # farthest first, slot 0 stays padding
                ids[b, slot] = k + 1
                objects[b, slot, 0] = ego[b, 0] + gap
                objects[b, slot, 3], objects[b, slot, 5], objects[b, slot, 6] = (
                    SPEED,
                    4.5,
                    2.0,
                )  # vx, length, width
        return TensorDict(
            {keys.WORLD_EGO: ego, keys.WORLD_OBJECTS: objects, keys.OBJECT_ID: ids}, batch_size=[B]
        )

    def _reset(self, tensordict):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.t.zero_()
        else:
            self.t[reset.reshape(-1)] = 0
        return self.frame()

    def _step(self, tensordict):
        self.t += 1
        out = self.frame()
        B = self.batch_size[0]
        out.set("reward", torch.zeros(B, 1))
        out.set("done", torch.zeros(B, 1, dtype=torch.bool))
        out.set("terminated", torch.zeros(B, 1, dtype=torch.bool))
        return out

    def _set_seed(self, seed):
        return seed


class _ClosedForm(nn.Module):
    def forward(self, state, history_mask, mask):
        dist = state[..., :2].norm(dim=-1)  # [*B, N] [m]
        risk_logit = 12.0 - dist
        ttr = torch.where(dist < 20.0, dist / 10.0, torch.full_like(dist, float("nan")))
        frames_seen = history_mask.sum(-1).float()
        return risk_logit, ttr, frames_seen


def closed_form_model() -> TensorDictModule:
    return TensorDictModule(
        _ClosedForm(),
        in_keys=[keys.OBJECT_STATE, keys.OBJECT_HISTORY_MASK, keys.OBJECT_MASK],
        out_keys=[keys.RISK_LOGIT, keys.TTR, keys.MIN_DIST],
    )
