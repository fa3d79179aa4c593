"""Shield a driving policy with RiskWorld: brake (or keep the lane) when an object's time-to-risk is short.

    python examples/risk_shield.py --checkpoint runs/tiny/best.pt --scenarios 20       # held-out test maps
    python examples/risk_shield.py --tiny --scenarios 1 --max-steps 20 --family intersection   # smoke test

1. Env: :func:`torchrl_riskworld.rl.make_highway_env`, the library's scripted scenes of each
   ``--types`` scenario type on the ``--split`` maps (held-out by default), by default only those
   the dataset generator accepts (``--no-accepted-only``: the recipes' raw draws), with
   :class:`~torchrl_riskworld.rl.RiskMonitor` running the model causally at every 50 ms frame.
2. Base policy: highway-env's IDM/MOBIL ego as the recipe placed it (action ``follow``), or any
   TensorDict policy passed to :func:`evaluate` (it writes ``"action"``, one of
   :data:`torchrl_riskworld.rl.ACTIONS`). In collision scenes the IDM ego is scripted to miss the actor.
3. Shield (:class:`~torchrl_riskworld.rl.shield.RiskShield`): when the monitor flags an object
   (σ(r) ≥ η) whose time-to-risk is below ``--ttr-threshold``, it overrides the base action: ``brake`` for
   such an object ahead of
   the ego, ``keep_lane`` for one beside or behind it (braking would not help there).
4. Every scene runs twice, without and with the shield (same seed: the same scene), and the script
   prints per scenario type the collision rate, the mean ego speed over all frames driven and the
   share of frames the shield overrode; ``--out`` also writes them, with every episode, as JSON.

``--tiny`` loads nothing: the model is an untrained tiny RiskWorld, for smoke tests only; its
flags mean nothing, and the output says so.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp
from tqdm import tqdm

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.cli import dataclass_parser, run_main
from torchrl_riskworld.data import FAMILIES, SCENARIO_MODULES, write_json_atomic
from torchrl_riskworld.rl import FOLLOW, RiskMonitor, RiskShield, make_highway_env


@dataclass
class Args:
    checkpoint: str | None = field(
        default=None, metadata={"help": "RiskWorld checkpoint (use_world_features=False)"}
    )
    tiny: bool = field(
        default=False, metadata={"help": "no checkpoint: an untrained tiny model (smoke test only)"}
    )
    types: list[str] = field(
        default_factory=lambda: ["collision", "interactive"],
        metadata={"help": "scenario types", "nargs": "+", "choices": tuple(SCENARIO_MODULES)},
    )
    scenarios: int = field(default=10, metadata={"help": "scenes per scenario type"})
    family: list[str] | None = field(
        default=None, metadata={"help": "road families (default: all)", "nargs": "+", "choices": FAMILIES}
    )
    split: str = field(
        default="test", metadata={"help": "maps the scenes are drawn on", "choices": ("train", "val", "test")}
    )
    accepted_only: bool = field(
        default=True,
        metadata={
            "help": "only scenes the dataset generator accepts (each reset runs it once); "
            "--no-accepted-only: the recipe's raw draws"
        },
    )
    ttr_threshold: float = field(
        default=1.5, metadata={"help": "shield when a flagged object's time-to-risk is below this [s]"}
    )
    max_objects: int | None = field(
        default=None,
        metadata={
            "help": "candidate slots of the env (default: the model's N; more are "
            "observed, and the monitor scores the model's N nearest)"
        },
    )
    max_steps: int | None = field(
        default=None, metadata={"help": "frames per scene (default: the scenario type's length)"}
    )
    seed: int = field(default=0, metadata={"help": "scene i of a type uses seed + i"})
    device: str = field(default="cpu", metadata={"help": "device of the model"})
    out: str | None = field(default=None, metadata={"help": "write the results as JSON to this file"})
    progress: bool = field(default=True, metadata={"help": "tqdm progress bar"})


def parse_args(argv: list[str] | None = None) -> Args:
    parser = dataclass_parser(Args, prog="risk_shield.py", description=__doc__)
    args = Args(**vars(parser.parse_args(argv)))
    if (args.checkpoint is None) == (not args.tiny):
        parser.error("pass either --checkpoint PATH or --tiny")
    if args.scenarios < 1 or args.ttr_threshold <= 0:
        parser.error("--scenarios must be >= 1 and --ttr-threshold > 0")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        parser.error(f"--checkpoint {args.checkpoint}: no such file")
    return args


def follow_idm(tensordict: TensorDictBase) -> TensorDictBase:
    """The base policy: highway-env's IDM/MOBIL ego, untouched (action ``follow``)."""
    return tensordict.set("action", torch.full(tensordict.batch_size, FOLLOW, dtype=torch.int64))


def load_monitor(args: Args) -> tuple[RiskMonitor, int, str]:
    """The monitor, the candidate slots N of the env, and a line describing the model."""
    if args.tiny:
        cfg = RiskWorldConfig.tiny(use_world_features=False)
        torch.manual_seed(args.seed)
        monitor = RiskMonitor(
            make_riskworld(cfg).to(args.device),
            history_len=cfg.history_len,
            threshold=cfg.threshold,
            max_objects=cfg.max_objects,
        )
        what = "UNTRAINED tiny RiskWorld (--tiny): a smoke test, its flags mean nothing"
    else:
        monitor = RiskMonitor.from_checkpoint(args.checkpoint, device=args.device)
        what = f"checkpoint {args.checkpoint}"
    max_objects = monitor.max_objects if args.max_objects is None else args.max_objects
    if max_objects < 1:
        raise ValueError(f"--max-objects must be >= 1, got {max_objects}")
    eta = monitor.threshold
    return (
        monitor,
        max_objects,
        (f"{what} (K={monitor.history_len}, N={max_objects}, model N={monitor.max_objects}, η={eta:.2f})"),
    )


def run_episode(env, seed: int, base_policy: Callable, shield: RiskShield | None) -> dict:
    """One scene: the base policy (shielded or not) until a crash or the end; returns its numbers."""
    td = env.reset(seed=seed)  # one scene build (set_seed would build one, reset another)
    speeds, overrides = [], 0
    while True:
        td = base_policy(td)
        if shield is not None:
            base = td.get("action").clone()
            td = shield(td)
            overrides += int((td.get("action") != base).sum())
        td = env.step(td)
        after = td.get("next")
        speeds.append(float(after.get(keys.EGO_STATE)[..., keys.EGO_STATE_FIELDS.index("speed")]))
        if bool(after.get("done").any()):
            break
        td = step_mdp(td)
    return {
        "seed": seed,
        "crashed": bool(after.get(keys.CRASHED)),
        "frames": len(speeds),
        "mean_speed": sum(speeds) / len(speeds),
        "overrides": overrides,
    }


def summarise(episodes: list[dict]) -> dict:
    frames = sum(e["frames"] for e in episodes)
    return {
        "episodes": len(episodes),
        "collision_rate": sum(e["crashed"] for e in episodes) / len(episodes),
        "mean_speed": sum(e["mean_speed"] * e["frames"] for e in episodes) / frames,  # over all frames driven
        "override_rate": sum(e["overrides"] for e in episodes) / frames,
    }


def evaluate(args: Args, base_policy: Callable | None = None) -> dict:
    """Run every scene without and with the shield; returns ``{"model", "args", "results"}``."""
    base_policy = follow_idm if base_policy is None else base_policy
    monitor, max_objects, model_line = load_monitor(args)
    shield = RiskShield(args.ttr_threshold)
    results = {}
    bar = tqdm(total=2 * len(args.types) * args.scenarios, desc="scenes", disable=not args.progress)
    for scenario in args.types:
        env = TransformedEnv(
            make_highway_env(
                scenario=scenario,
                family=args.family,
                split=args.split,
                max_objects=max_objects,
                max_steps=args.max_steps,
                accepted_only=args.accepted_only,
            ),
            monitor,
        )
        results[scenario] = {}
        for name, guard in (("base", None), ("shielded", shield)):
            episodes = []
            for i in range(args.scenarios):
                episodes.append(run_episode(env, args.seed + i, base_policy, guard))
                bar.update()
            results[scenario][name] = {**summarise(episodes), "per_episode": episodes}
        env.close()
        monitor = monitor.clone()  # a transform belongs to one env
    bar.close()
    return {"model": model_line, "args": dataclasses.asdict(args), "results": results}


def table(results: dict) -> str:
    lines = [
        "| scenario | policy | episodes | collision rate | mean speed [m/s] | shield overrides |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for scenario, by_policy in results.items():
        for name, row in by_policy.items():
            overrides = "-" if name == "base" else f"{row['override_rate']:.1%} of frames"
            lines.append(
                f"| {scenario} | {name} | {row['episodes']} | {row['collision_rate']:.2f} | "
                f"{row['mean_speed']:.2f} | {overrides} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None, base_policy: Callable | None = None) -> dict:
    args = parse_args(argv)
    report = evaluate(args, base_policy)
    print(f"model: {report['model']}")
    print(
        f"scenes: {args.scenarios} per type on the {args.split} maps, shield at ttr < {args.ttr_threshold} s"
    )
    print(table(report["results"]))
    if args.out is not None:
        write_json_atomic(Path(args.out), report)
        print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    run_main(main)
