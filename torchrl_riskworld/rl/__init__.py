"""RiskWorld inside TorchRL pipelines: the highway env, the online risk monitor and the imagination.

:func:`make_highway_env`, :class:`RiskMonitor`, :class:`RiskShield`, :class:`ObjectImaginationEnv` with
:func:`score_action_sequences`, planner-conditioned risk (:func:`risk_under_plans`, :class:`PlanShield`),
plans scored in one forward, searched from the IDM's action (:func:`plan_returns`, :class:`WarmStartPlanner`)
and a command policy learned in the imagination (:func:`train_imagination_policy`).
``docs/rl.md`` lists what each module holds.
"""

from torchrl_riskworld.cli import plain_torchrl_logs
from torchrl_riskworld.rl.closed_loop import drive_episode, summarise_episodes
from torchrl_riskworld.rl.command_env import PolicyReward
from torchrl_riskworld.rl.env import (
    ACTIONS,
    BRAKE,
    BRAKE_DECELERATION,
    FOLLOW,
    KEEP_LANE,
    HighwayScenarioEnv,
    make_highway_env,
)
from torchrl_riskworld.rl.model_based import ObjectImaginationEnv, score_action_sequences
from torchrl_riskworld.rl.plan_search import WarmStartPlanner, plan_returns
from torchrl_riskworld.rl.plans import PLANS, PlanShield, plan_actions, risk_under_plans
from torchrl_riskworld.rl.policy import (
    CommandImaginationEnv,
    CommandPolicy,
    ImaginationPolicy,
    PlannerCommandPolicy,
    load_imagination_policy,
    make_policy_reward,
    save_imagination_policy,
    train_imagination_policy,
)
from torchrl_riskworld.rl.screening import screen_frame
from torchrl_riskworld.rl.shield import RiskShield
from torchrl_riskworld.rl.transforms import MonitorFaultError, RiskMonitor, RiskMonitorFaultWarning
from torchrl_riskworld.rl.world import FrameHistory, clip_from_world, world_rows

__all__ = [
    "ACTIONS",
    "CommandImaginationEnv",
    "CommandPolicy",
    "ImaginationPolicy",
    "PlannerCommandPolicy",
    "load_imagination_policy",
    "save_imagination_policy",
    "drive_episode",
    "make_policy_reward",
    "summarise_episodes",
    "train_imagination_policy",
    "BRAKE",
    "BRAKE_DECELERATION",
    "FOLLOW",
    "FrameHistory",
    "KEEP_LANE",
    "HighwayScenarioEnv",
    "ObjectImaginationEnv",
    "PLANS",
    "PlanShield",
    "PolicyReward",
    "WarmStartPlanner",
    "plan_returns",
    "MonitorFaultError",
    "RiskMonitor",
    "RiskMonitorFaultWarning",
    "RiskShield",
    "clip_from_world",
    "make_highway_env",
    "plan_actions",
    "risk_under_plans",
    "score_action_sequences",
    "screen_frame",
    "world_rows",
]

# torchrl's log lines (check_env_specs's "succeeded!", a collector's notes) without colour codes when piped
plain_torchrl_logs()
