"""A driving policy learned in RiskWorld's imagination, closed-loop on highway-env against IDM, a shield and
MPC.

    # everything
    python examples/imagination_policy.py --data runs/demo/data --out runs/policy
    python examples/imagination_policy.py --data DIR --checkpoint runs/act/best.pt --shield-checkpoint
    runs/tiny/best.pt
    python examples/imagination_policy.py --data DIR --out runs/smoke --train-steps 2 --policy-steps 2
    --episodes 1 --max-steps 12

1. World model: an *action-conditioned* RiskWorld (``--action-dim 2``) trained on ``--data`` by the
   library's recipe into ``OUT/model``, or ``--checkpoint``.
2. Policy: an actor-critic over the real env's commands (``follow``, ``brake``, ``keep_lane``),
   trained in the imagination (:class:`~torchrl_riskworld.rl.policy.CommandImaginationEnv`, each
   command imagined as a constant ego action) with TorchRL's ``DreamerActorLoss`` and
   ``DreamerValueLoss`` (:func:`~torchrl_riskworld.rl.policy.train_imagination_policy`) from real
   windows of the training split, on a reward of progress minus imagined risk
   (:class:`~torchrl_riskworld.rl.policy.PolicyReward`). Saved to ``OUT/policy.pt``.
3. Closed loop: the held-out scenes of ``--split`` (test maps; the scenes the generator accepts),
   scene e of a type with seed ``--seed + e`` for every policy:
   ``idm`` (``follow`` every frame); ``shield`` (the IDM under
   :class:`~torchrl_riskworld.rl.shield.RiskShield`,
   with an action-free model: ``--shield-checkpoint`` or one trained into ``OUT/shield_model``);
   ``plan_shield`` (:class:`~torchrl_riskworld.rl.plans.PlanShield`: the IDM unless the action-conditioned
   model foresees an urgent object under ``follow``, then the command whose imagined minimum distance is
   largest);
   ``shield_curve`` / ``plan_shield_curve`` (the same shields triggered by the risk curve's crossing
   within ``--curve-ttr-threshold`` alone, before σ(r) reaches η);
   ``learned`` (the actor's most probable command on the current window); ``cem`` and ``mppi``
   (TorchRL's ``CEMPlanner`` / ``MPPIPlanner`` over continuous ego actions in the imagination with the
   same reward, MPPI bootstrapped by the learned critic; the first planned action is snapped to
   the nearest command); ``cem_idm`` and ``mppi_idm``
   (:class:`~torchrl_riskworld.rl.plan_search.WarmStartPlanner`: the same search started at the IDM's
   action, with the commands' own plans among the candidates, each round scored in one forward).
4. Writes ``OUT/results.json`` (every episode, and per policy and type the collision rate, mean
   speed and distance driven with 95 % intervals) and ``OUT/closed_loop.md`` (the table).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv
from torchrl.modules.planners import CEMPlanner, MPPIPlanner
from torchrl.objectives.value import TDLambdaEstimator

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint
from torchrl_riskworld.cli import dataclass_parser, run_main
from torchrl_riskworld.data import ClipDataset, write_json_atomic
from torchrl_riskworld.experiments import TrainArgs, train_riskworld
from torchrl_riskworld.rl import (
    FOLLOW,
    CommandImaginationEnv,
    CommandPolicy,
    FrameHistory,
    ObjectImaginationEnv,
    PlannerCommandPolicy,
    PlanShield,
    PolicyReward,
    RiskMonitor,
    RiskShield,
    WarmStartPlanner,
    drive_episode,
    load_imagination_policy,
    make_highway_env,
    make_policy_reward,
    save_imagination_policy,
    summarise_episodes,
    train_imagination_policy,
)

POLICIES = (
    "idm",
    "shield",
    "plan_shield",
    "shield_curve",
    "plan_shield_curve",
    "learned",
    "cem",
    "mppi",
    "cem_idm",
    "mppi_idm",
)


@dataclass
class Args:
    data: str = field(
        metadata={"help": "dataset: trains the models and gives the policy's start windows; required"},
    )
    out: str = field(default="runs/policy", metadata={"help": "output directory"})
    checkpoint: str = field(
        default="", metadata={"help": "an action-conditioned checkpoint to use instead of training one"}
    )
    policy_checkpoint: str = field(
        default="",
        metadata={
            "help": "the OUT/policy.pt of an earlier run: its actor and critic are driven instead of "
            "training new ones (--policy-steps and the policy's training options are then unused)"
        },
    )
    shield_checkpoint: str = field(
        default="",
        metadata={
            "help": "an action-free checkpoint for the shield's monitor "
            "(default: train one into OUT/shield_model)"
        },
    )
    preset: str = field(
        default="tiny", metadata={"help": "config preset of trained models", "choices": ("paper", "tiny")}
    )
    epochs: int = field(default=2, metadata={"help": "world-model training epochs"})
    train_steps: int = field(default=300, metadata={"help": "world-model training steps per epoch"})
    batch_size: int | None = field(
        default=None, metadata={"help": "world-model windows per step (default: the preset's)"}
    )
    policy_steps: int = field(default=300, metadata={"help": "actor-critic optimisation steps"})
    policy_batch: int = field(default=64, metadata={"help": "imagined scenes per actor-critic step"})
    hidden_dim: int = field(default=64, metadata={"help": "width of the actor and the critic"})
    gamma: float = field(default=0.99, metadata={"help": "discount per 50 ms step of the λ-return"})
    progress_weight: float = field(default=1.0, metadata={"help": "reward per metre driven"})
    risk_weight: float = field(default=0.5, metadata={"help": "penalty per unit of the highest step risk"})
    proximity_weight: float = field(
        default=1.0, metadata={"help": "penalty of the closest intrusion into --safe-distance"}
    )
    safe_distance: float = field(
        default=5.0, metadata={"help": "distance [m] below which a decoded candidate costs"}
    )
    collision_penalty: float = field(
        default=10.0, metadata={"help": "penalty of a step with an imagined contact"}
    )
    policies: list[str] = field(
        default_factory=lambda: list(POLICIES),
        metadata={"help": "policies to drive", "nargs": "+", "choices": POLICIES},
    )
    scenarios: list[str] = field(
        default_factory=lambda: ["collision", "interactive"],
        metadata={
            "help": "scenario types to drive",
            "nargs": "+",
            "choices": ("interactive", "collision", "obstacle", "non-interactive"),
        },
    )
    family: str = field(default="highway", metadata={"help": "road family of the scenes"})
    split: str = field(
        default="test", metadata={"help": "maps the scenes are drawn on", "choices": ("train", "val", "test")}
    )
    accepted_only: bool = field(
        default=True,
        metadata={
            "help": "only scenes the dataset generator accepts (--no-accepted-only: the recipe's raw draws)"
        },
    )
    episodes: int = field(
        default=10, metadata={"help": "scenes per scenario type (each driven by every policy)"}
    )
    max_steps: int | None = field(
        default=None, metadata={"help": "frames per episode (default: the scenario's length)"}
    )
    candidates: int = field(
        default=32, metadata={"help": "CEM / MPPI candidate sequences per optimisation step"}
    )
    top_k: int = field(default=4, metadata={"help": "CEM / MPPI elite sequences"})
    optim_steps: int = field(default=3, metadata={"help": "CEM / MPPI optimisation steps per frame"})
    ttr_threshold: float = field(
        default=1.5, metadata={"help": "the shield acts below this time-to-risk [s]"}
    )
    curve_ttr_threshold: float = field(
        default=1.5,
        metadata={"help": "the curve-triggered shields act below this time-to-risk [s], flagged or not"},
    )
    seed: int = field(default=0, metadata={"help": "seed of training and of the scenes (scene e: seed + e)"})
    progress: bool = field(default=True, metadata={"help": "tqdm progress bars"})


def parse_args(argv: list[str] | None = None) -> Args:
    parser = dataclass_parser(Args, prog="imagination_policy.py", description=__doc__)
    args = Args(**vars(parser.parse_args(argv)))
    for name in (
        "epochs",
        "train_steps",
        "policy_steps",
        "policy_batch",
        "hidden_dim",
        "episodes",
        "candidates",
        "top_k",
        "optim_steps",
    ):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.top_k > args.candidates:
        parser.error("--top-k must be <= --candidates")
    return args


def trained_checkpoint(args: Args, name: str, action_dim: int) -> Path:
    """A RiskWorld checkpoint trained on ``--data`` by the library's recipe into ``OUT/name``."""
    return train_riskworld(
        TrainArgs(
            data=args.data,
            out=str(Path(args.out) / name),
            preset=args.preset,
            action_dim=action_dim,
            epochs=args.epochs,
            steps_per_epoch=args.train_steps,
            batch_size=args.batch_size,
            seed=args.seed,
            progress=args.progress,
        )
    )


def load_models(args: Args):
    """The action-conditioned model and its config, and the shield's monitor (None without ``shield``)."""
    if not Path(args.data).is_dir():
        raise FileNotFoundError(f"--data {args.data}: no such dataset directory")
    path = (
        Path(args.checkpoint)
        if args.checkpoint
        else trained_checkpoint(args, "model", len(keys.EGO_ACTION_FIELDS))
    )
    model, cfg, threshold = model_from_checkpoint(path)
    if cfg.action_dim != len(keys.EGO_ACTION_FIELDS):
        raise ValueError(
            f"{path}: the model reads no ego action (action_dim={cfg.action_dim}); train one with "
            f"--action-dim {len(keys.EGO_ACTION_FIELDS)}"
        )
    if cfg.use_world_features:
        raise ValueError(f"{path}: the model reads video features, which the live env does not render")
    monitor = None
    if "shield" in args.policies:
        shield_path = (
            Path(args.shield_checkpoint)
            if args.shield_checkpoint
            else trained_checkpoint(args, "shield_model", 0)
        )
        monitor = RiskMonitor.from_checkpoint(shield_path)
    return model.eval(), cfg, threshold, monitor


def reward_kwargs(args: Args) -> dict:
    return dict(
        progress_weight=args.progress_weight,
        risk_weight=args.risk_weight,
        proximity_weight=args.proximity_weight,
        safe_distance=args.safe_distance,
        collision_penalty=args.collision_penalty,
    )


def train_policy(args: Args, model, cfg):
    """The actor-critic, trained in the imagination from windows of the training split."""
    dataset = ClipDataset.from_config(args.data, cfg, split="train", progress=args.progress)
    log_every = max(args.policy_steps // 10, 1)

    def report(step: int, log: dict) -> None:
        if args.progress and (step % log_every == 0 or step == args.policy_steps - 1):
            print(f"policy step {step}: " + ", ".join(f"{k} {v:.3f}" for k, v in log.items()))

    return train_imagination_policy(
        model,
        dataset.sample,
        steps=args.policy_steps,
        batch_size=args.policy_batch,
        hidden_dim=args.hidden_dim,
        gamma=args.gamma,
        reward_kwargs=reward_kwargs(args),
        seed=args.seed,
        callback=report,
    )


def command_policies(args: Args, model, cfg, threshold: float, trained, monitor) -> dict:
    """``{name: (policy(td, history) -> command, uses the monitor)}`` for every ``--policies`` entry, and
    ``{name: manual_seed}`` of the policies that draw (seeded per scene, so that every scene plans alike
    whatever was driven before it)."""
    N, H = cfg.max_objects, cfg.horizon
    learned = CommandPolicy(trained.actor, CommandImaginationEnv(model, num_objects=N, batch_size=[]))

    def planner_env() -> ObjectImaginationEnv:
        return ObjectImaginationEnv(
            model,
            num_objects=N,
            batch_size=[],
            reward_module=make_policy_reward(max_steps=H, **reward_kwargs(args)),
        )

    sizes = dict(
        planning_horizon=H, optim_steps=args.optim_steps, num_candidates=args.candidates, top_k=args.top_k
    )
    cem = PlannerCommandPolicy(CEMPlanner(planner_env(), **sizes))
    advantage = TDLambdaEstimator(gamma=args.gamma, lmbda=0.95, value_network=trained.value)
    mppi = PlannerCommandPolicy(
        MPPIPlanner(planner_env(), advantage_module=advantage, temperature=1.0, **sizes)
    )
    shield = RiskShield(args.ttr_threshold)
    shield_curve = RiskShield(args.curve_ttr_threshold, trigger="curve")
    plan_shield = PlanShield(model, threshold=threshold, ttr_threshold=args.ttr_threshold)
    plan_shield_curve = PlanShield(
        model, threshold=threshold, ttr_threshold=args.curve_ttr_threshold, trigger="curve"
    )
    reward = PolicyReward(max_steps=H, **reward_kwargs(args))
    searched = dict(candidates=args.candidates, top_k=args.top_k, iterations=args.optim_steps, seed=args.seed)
    cem_idm = WarmStartPlanner(model, reward, update="cem", **searched)
    mppi_idm = WarmStartPlanner(model, reward, update="mppi", **searched)
    every = {
        "idm": (lambda td, history: FOLLOW, False),
        "shield": (
            lambda td, history: int(shield(td.set("action", torch.tensor(FOLLOW))).get("action")),
            True,
        ),
        "plan_shield": (lambda td, history: int(plan_shield(history.window(max_objects=N))[0]), False),
        "shield_curve": (
            lambda td, history: int(shield_curve(td.set("action", torch.tensor(FOLLOW))).get("action")),
            True,
        ),
        "plan_shield_curve": (
            lambda td, history: int(plan_shield_curve(history.window(max_objects=N))[0]),
            False,
        ),
        "learned": (lambda td, history: int(learned(history.window(max_objects=N))[0]), False),
        "cem": (lambda td, history: int(cem(history.window(max_objects=N))[0]), False),
        "mppi": (lambda td, history: int(mppi(history.window(max_objects=N))[0]), False),
        "cem_idm": (lambda td, history: int(cem_idm(history.window(max_objects=N))[0]), False),
        "mppi_idm": (lambda td, history: int(mppi_idm(history.window(max_objects=N))[0]), False),
    }
    reseed = {"cem_idm": cem_idm.manual_seed, "mppi_idm": mppi_idm.manual_seed}
    return {name: every[name] for name in args.policies}, reseed


def table(results: dict) -> str:
    lines = [
        "| scenario | policy | scenes | collision rate [95 % CI] | mean speed [m/s] [95 % CI] | "
        "distance [m] [95 % CI] | not follow |",
        "|---|---|---:|---|---|---|---:|",
    ]
    for scenario, by_policy in results.items():
        for name, row in by_policy.items():
            (c0, c1), (s0, s1), (d0, d1) = row["collision_rate_ci"], row["mean_speed_ci"], row["distance_ci"]
            lines.append(
                f"| {scenario} | {name} | {row['episodes']} | {row['collision_rate']:.2f} [{c0:.2f}, "
                f"{c1:.2f}] | "
                f"{row['mean_speed']:.1f} [{s0:.1f}, {s1:.1f}] | {row['distance']:.0f} [{d0:.0f}, {d1:.0f}] "
                "| "
                f"{row['override_rate']:.0%} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    """Train (or load) the models and the policy, drive every scene with every policy; returns
    OUT/results.json."""
    from tqdm import tqdm

    args = parse_args(argv)
    out = Path(args.out)
    torch.manual_seed(args.seed)
    model, cfg, threshold, monitor = load_models(args)
    if args.policy_checkpoint:
        trained = load_imagination_policy(args.policy_checkpoint, model, num_objects=cfg.max_objects)
    else:
        trained = train_policy(args, model, cfg)
    out.mkdir(parents=True, exist_ok=True)
    save_imagination_policy(trained, out / "policy.pt", settings=dataclasses.asdict(args))
    policies, reseed = command_policies(args, model, cfg, threshold, trained, monitor)
    history = FrameHistory(cfg.history_len)
    episodes: dict[str, dict[str, list]] = {
        scenario: {name: [] for name in policies} for scenario in args.scenarios
    }
    bar = tqdm(
        total=len(args.scenarios) * args.episodes * len(policies), desc="episodes", disable=not args.progress
    )
    scene_kwargs = dict(
        family=args.family,
        split=args.split,
        max_objects=cfg.max_objects,
        max_steps=args.max_steps,
        accepted_only=args.accepted_only,
    )
    for scenario in args.scenarios:
        plain = make_highway_env(scenario=scenario, **scene_kwargs)
        monitored = None  # the same scenes under the shield's monitor
        if monitor is not None:
            monitored = TransformedEnv(make_highway_env(scenario=scenario, **scene_kwargs), monitor.clone())
        try:
            for e in range(args.episodes):
                for name, (policy, uses_monitor) in policies.items():
                    env = monitored if uses_monitor else plain
                    if name in reseed:
                        reseed[name](args.seed + e)
                    episodes[scenario][name].append(
                        drive_episode(env, policy, seed=args.seed + e, history=history)
                    )
                    bar.update(1)
        finally:
            plain.close()
            if monitored is not None:
                monitored.close()
    bar.close()
    summary = {
        scenario: {name: summarise_episodes(runs) for name, runs in by_policy.items()}
        for scenario, by_policy in episodes.items()
    }
    results = {
        "settings": dataclasses.asdict(args),
        "model": cfg.to_dict(),
        "summary": summary,
        "episodes": episodes,
        "policy_training": trained.history[-1],
    }
    write_json_atomic(out / "results.json", results)
    text = table(summary)
    (out / "closed_loop.md").write_text(text + "\n")
    print(text)
    return results


if __name__ == "__main__":
    run_main(main)
