"""A risk shield: override a driving policy's command when RiskWorld's monitor flags an urgent object.

:class:`RiskShield` reads :class:`~torchrl_riskworld.rl.transforms.RiskMonitor`'s outputs and the
base policy's ``"action"`` (one of ``rl.env.ACTIONS``) and brakes for an urgent object ahead, keeps
the lane for one beside or behind. ``examples/risk_shield.py`` evaluates it; ``docs/rl.md`` has its numbers.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_riskworld import keys
from torchrl_riskworld.rl.env import BRAKE, KEEP_LANE

#: What makes an object urgent to a shield: the flag (σ(r) ≥ η) and a short time-to-risk, or the curve alone.
TRIGGERS = ("flag", "curve")


class RiskShield(TensorDictModuleBase):
    """Override the base ``"action"`` when the monitor flags an object with a short time-to-risk.

    Urgent objects, by ``trigger``: ``"flag"`` — flagged (``("monitor", "flag")``: σ(r) ≥ η, or
    unknown) with ``("monitor", "ttr")`` below ``ttr_threshold`` [s]; ``"curve"`` — the risk curve
    crosses γ_ttr within ``ttr_threshold`` (``ttr`` below it, flagged or not, unknown objects
    included: their ttr is 0), so the shield can act on the curve's rise before the pooled score
    reaches η. Any urgent object ahead of the ego (ego-frame x > 0) → ``brake``; otherwise any urgent
    object (beside or behind) → ``keep_lane``; otherwise the base action.

    Shapes:
        action [*B]; flag, ttr [*B, N]; ("objects", "state") [*B, N, F_obj]. Writes action [*B].

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_riskworld import keys
        >>> state = torch.zeros(2, 1, len(keys.OBJECT_STATE_FIELDS))
        >>> state[0, 0, 0], state[1, 0, 0] = 10.0, -10.0  # ahead, behind
        >>> td = TensorDict({"action": torch.zeros(2, dtype=torch.int64), keys.MONITOR_FLAG: torch.ones(2, 1,
        ...     dtype=torch.bool),
        ...                  keys.MONITOR_TTR: torch.full((2, 1), 0.5), keys.OBJECT_STATE: state}, [2])
        >>> RiskShield(ttr_threshold=1.5)(td)["action"]  # brake, keep_lane
        tensor([1, 2])
        >>> td[keys.MONITOR_FLAG] = torch.zeros(2, 1, dtype=torch.bool)  # the curve rises, σ(r) is below η
        >>> RiskShield(ttr_threshold=1.5)(td.set("action", torch.zeros(2, dtype=torch.int64)))["action"]
        tensor([0, 0])
        >>> RiskShield(ttr_threshold=1.5, trigger="curve")(td)["action"]
        tensor([1, 2])
    """

    def __init__(self, ttr_threshold: float, trigger: str = "flag"):
        super().__init__()
        if trigger not in TRIGGERS:
            raise ValueError(f"trigger must be one of {TRIGGERS}, got {trigger!r}")
        self.ttr_threshold, self.trigger = float(ttr_threshold), trigger
        self.in_keys = ["action", keys.MONITOR_FLAG, keys.MONITOR_TTR, keys.OBJECT_STATE]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        urgent = tensordict.get(keys.MONITOR_TTR) < self.ttr_threshold  # [*B, N]
        if self.trigger == "flag":
            urgent = urgent & tensordict.get(keys.MONITOR_FLAG)
        # NaN counts as ahead: an unknown object whose position is not known gets the brake
        ahead = ~(
            tensordict.get(keys.OBJECT_STATE)[..., keys.OBJECT_STATE_FIELDS.index("x")] <= 0.0
        )  # [*B, N]
        brake, keep = (urgent & ahead).any(-1), urgent.any(-1)
        action = tensordict.get("action")
        action = torch.where(brake, BRAKE, torch.where(keep, KEEP_LANE, action))
        return tensordict.set("action", action)
