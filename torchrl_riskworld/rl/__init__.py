"""RiskWorld inside TorchRL pipelines: the online risk monitor and model-based use of the object RSSM.

- :func:`make_highway_env` (:mod:`.env`): the library's highway-env scenarios as a TorchRL env whose
  observations follow the RiskWorld schema (gymnasium and highway-env are imported on first use);
- :class:`RiskMonitor` (:mod:`.transforms`): a transform writing per-object risk at every step;
- :class:`ObjectImaginationEnv` (:mod:`.model_based`): the object RSSM as a TorchRL model-based env,
  every candidate imagined forward under the agent's actions, and :func:`score_action_sequences` for MPC;
- :mod:`.policy`: a policy over the env's commands learned in the imagination with TorchRL's Dreamer
  actor / value losses, and command adapters for TorchRL's CEM / MPPI planners;
- :mod:`.shield`: :class:`~.shield.RiskShield`, overriding a policy when the monitor flags an urgent object;
- :mod:`.closed_loop`: closed-loop episodes of command policies, summarised with 95 % intervals;
- :mod:`.world`: the world-frame rows of an observation, to and from the clip format.
"""

from torchrl_riskworld.rl.closed_loop import drive_episode, summarise_episodes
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
from torchrl_riskworld.rl.policy import (
    CommandImaginationEnv,
    CommandPolicy,
    PlannerCommandPolicy,
    make_policy_reward,
    train_imagination_policy,
)
from torchrl_riskworld.rl.shield import RiskShield
from torchrl_riskworld.rl.transforms import RiskMonitor
from torchrl_riskworld.rl.world import FrameHistory, clip_from_world, world_rows

__all__ = [
    "ACTIONS",
    "CommandImaginationEnv",
    "CommandPolicy",
    "PlannerCommandPolicy",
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
    "RiskMonitor",
    "RiskShield",
    "clip_from_world",
    "make_highway_env",
    "score_action_sequences",
    "world_rows",
]
