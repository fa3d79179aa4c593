"""Collection over TorchRL's batched envs through several episode ends per env (partial resets included).

TorchRL's ``ParallelEnv`` resets its workers through tensordict's ``apply_(fn, other, default=None)``, which
fails on a nested leaf named like a sub-tensordict of its parent (docs/rl.md, "Batched envs and partial
resets"); the env's world rows are named so that it cannot happen. The monitor's history must restart per
env at each of its episode starts: its live outputs equal :meth:`RiskMonitor.score` of the collected steps,
which restarts each env's history wherever a new episode begins.
"""

from functools import partial

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.rl import RiskMonitor, make_highway_env

pytestmark = pytest.mark.slow

STEPS = 18  # per env: env 0 ends an episode every 5 steps (StepCounter), env 1 every 3 (its own max_steps)
CFG = RiskWorldConfig.tiny(use_world_features=False)
make = partial(make_highway_env, scenario="interactive", family="intersection", max_objects=4)


def _monitor(seed: int = 0) -> RiskMonitor:
    torch.manual_seed(seed)
    return RiskMonitor(make_riskworld(CFG), history_len=CFG.history_len, threshold=CFG.threshold)


def _leaves_named_like_a_parents_subtree(td, prefix=()) -> list[tuple]:
    clashes = []
    subtrees = {key for key in td.keys() if hasattr(td.get(key), "keys")}
    for key in subtrees:
        child = td.get(key)
        for leaf in child.keys(include_nested=True, leaves_only=True):
            name = leaf if isinstance(leaf, str) else leaf[-1]
            if name in subtrees:
                clashes.append((*prefix, key, *((leaf,) if isinstance(leaf, str) else leaf)))
        clashes += _leaves_named_like_a_parents_subtree(child, (*prefix, key))
    return clashes


@pytest.fixture(scope="module", params=[SerialEnv, ParallelEnv], ids=["serial", "parallel"])
def batched(request):
    env = request.param(2, [partial(make, seed=0), partial(make, seed=1, max_steps=3)])
    yield env
    env.close(raise_if_closed=False)


def _collect(env) -> torch.Tensor:
    collector = Collector(env, policy=None, frames_per_batch=2 * STEPS, total_frames=2 * STEPS)
    try:
        return next(iter(collector))
    finally:
        collector.shutdown(close_env=False)


def test_no_leaf_of_the_observation_is_named_like_a_subtree_of_its_parent(batched):
    monitored = TransformedEnv(batched, _monitor())
    assert _leaves_named_like_a_parents_subtree(monitored.observation_spec.zero()) == []


@pytest.mark.parametrize("with_monitor", [False, True], ids=["bare", "monitor"])
def test_collector_runs_through_three_episode_ends_per_env(batched, with_monitor):
    transforms = [StepCounter(max_steps=5)] + ([_monitor()] if with_monitor else [])
    env = TransformedEnv(batched, Compose(*transforms))
    env.set_seed(0)
    data = _collect(env)
    assert data.batch_size == (2, STEPS)
    ends = data.get(("next", "done")).reshape(2, STEPS).sum(-1)
    assert (ends >= 3).all(), ends
    if not with_monitor:
        return
    # the live monitor restarted each env's history at its own episode starts: equal to scoring the
    # collected steps offline, which restarts histories after every done step
    offline = _monitor().score(data.exclude(keys.MONITOR))
    for key in env.transform[-1].out_keys:
        torch.testing.assert_close(offline.get(key), data.get(key), msg=str(key))
    assert data.get(keys.MONITOR_VALID).all()
