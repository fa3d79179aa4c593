"""An MPC agent that plans in RiskWorld's imagination and drives highway-env's scenarios; vs plain IDM.

    # train, then drive
    python examples/imagination_agent.py --data runs/demo/data --out runs/imagination
    python examples/imagination_agent.py --checkpoint runs/act/best.pt --out runs/imagination --episodes 20
    python examples/imagination_agent.py --data DIR --out runs/smoke --train-steps 3 --episodes 1 --max-steps
    20

1. Model: an *action-conditioned* RiskWorld (``--action-dim 2``: the object prior reads the ego's
   acceleration and yaw rate) trained by :func:`torchrl_riskworld.experiments.train.main` on ``--data`` into
   ``OUT/model`` (the library's recipe; windows carry the logged ego actions), or ``--checkpoint``.
2. Real env: :func:`torchrl_riskworld.rl.make_highway_env`, the library's scenario recipes on the
   ``--split`` maps (the scenes the dataset generator accepts; ``--no-accepted-only``: raw draws)
   with the recipe's IDM ego taking a discrete command per 50 ms frame
   (``follow``: the IDM itself, ``brake``, ``keep_lane``; :data:`torchrl_riskworld.rl.ACTIONS`).
3. Agent: at every frame the last K observed frames become the model's window, and each command
   is scored in the imagination env (:class:`~torchrl_riskworld.rl.model_based.ObjectImaginationEnv`)
   as a constant ego action held over the planning horizon (:func:`imagined_actions`: ``follow``
   holds the ego's current acceleration and yaw rate, ``brake`` is the env's braking deceleration
   going straight, ``keep_lane`` the current acceleration going straight). The best imagined
   return (progress − λ·risk − contact penalty) is applied; ties go to ``follow``.
4. Baseline: plain IDM, i.e. ``follow`` at every frame, on exactly the same scenes (same seeds).

Writes ``OUT/results.json``: per policy the collision rate, mean distance driven [m] and the share
of frames where the agent overrode the IDM, plus every episode. With the tiny preset and a few
training steps the model knows little and its horizon is 8 frames (0.4 s): the numbers show the
pipeline works, not that the agent drives well.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint
from torchrl_riskworld.cli import dataclass_parser, run_main
from torchrl_riskworld.data import write_json_atomic
from torchrl_riskworld.experiments import TrainArgs, train_riskworld
from torchrl_riskworld.rl import (
    ACTIONS,
    BRAKE,
    BRAKE_DECELERATION,
    FOLLOW,
    KEEP_LANE,
    FrameHistory,
    ObjectImaginationEnv,
    make_highway_env,
    score_action_sequences,
)

POLICIES = ("idm", "mpc")


@dataclass
class Args:
    data: str = field(
        default="", metadata={"help": "dataset directory to train the model on (or pass --checkpoint)"}
    )
    out: str = field(
        default="runs/imagination", metadata={"help": "output: OUT/model (training), OUT/results.json"}
    )
    checkpoint: str = field(
        default="", metadata={"help": "an action-conditioned checkpoint to use instead of training"}
    )
    preset: str = field(
        default="tiny", metadata={"help": "config preset of the trained model", "choices": ("paper", "tiny")}
    )
    epochs: int = field(default=2, metadata={"help": "training epochs"})
    train_steps: int = field(default=50, metadata={"help": "training steps per epoch"})
    batch_size: int | None = field(
        default=None, metadata={"help": "training windows per step (default: the preset's)"}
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
            "help": "only scenes the dataset generator accepts (each reset runs it once); "
            "--no-accepted-only: the recipe's raw draws"
        },
    )
    episodes: int = field(
        default=5, metadata={"help": "scenes per scenario type (each driven by every policy)"}
    )
    max_steps: int | None = field(
        default=None, metadata={"help": "frames per episode (default: the scenario's length)"}
    )
    plan_steps: int | None = field(
        default=None, metadata={"help": "imagined frames per plan (default: the model's H)"}
    )
    risk_weight: float = field(
        default=1.0, metadata={"help": "λ: imagined reward lost per unit of step risk"}
    )
    collision_penalty: float = field(
        default=100.0, metadata={"help": "imagined reward lost on an imagined contact"}
    )
    seed: int = field(
        default=0, metadata={"help": "seed of training and of the scene draws (episode e: seed + e)"}
    )
    progress: bool = field(default=True, metadata={"help": "tqdm progress bars"})


def parse_args(argv: list[str] | None = None) -> Args:
    parser = dataclass_parser(Args, prog="imagination_agent.py", description=__doc__)
    args = Args(**vars(parser.parse_args(argv)))
    for name in ("epochs", "train_steps", "episodes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def load_or_train(args: Args):
    """The action-conditioned model: ``--checkpoint``, else trained by the library's recipe into OUT/model."""
    path = Path(args.checkpoint) if args.checkpoint else None
    if path is None:
        if not args.data:
            raise ValueError("pass --data DIR (a dataset to train the model on) or --checkpoint")
        if not Path(args.data).is_dir():
            raise FileNotFoundError(f"--data {args.data}: no such dataset directory (or pass --checkpoint)")
        path = train_riskworld(
            TrainArgs(
                data=args.data,
                out=str(Path(args.out) / "model"),
                preset=args.preset,
                action_dim=len(keys.EGO_ACTION_FIELDS),
                epochs=args.epochs,
                steps_per_epoch=args.train_steps,
                batch_size=args.batch_size,
                seed=args.seed,
                progress=args.progress,
            )
        )
    model, cfg, _ = model_from_checkpoint(path)
    if cfg.action_dim != len(keys.EGO_ACTION_FIELDS):
        raise ValueError(
            f"{path}: the model reads no ego action (action_dim={cfg.action_dim}); train one with "
            f"--action-dim {len(keys.EGO_ACTION_FIELDS)}"
        )
    if cfg.use_world_features:
        raise ValueError(f"{path}: the model reads video features, which the live env does not render")
    return model, cfg


def imagined_actions(ego_state: Tensor, brake_deceleration: float) -> Tensor:
    """The constant ego action (acceleration [m/s²], yaw rate [rad/s]) imagined for each command of ACTIONS.

    Shapes:
        ego_state: [F_ego] (``keys.EGO_STATE_FIELDS``). Returns [len(ACTIONS), 2], rows in ACTIONS order.
    """
    acceleration = float(ego_state[keys.EGO_STATE_FIELDS.index("acceleration")])
    yaw_rate = float(ego_state[keys.EGO_STATE_FIELDS.index("yaw_rate")])
    actions = torch.zeros(len(ACTIONS), 2)
    actions[FOLLOW] = torch.tensor([acceleration, yaw_rate])  # the IDM's latest decision, held
    actions[BRAKE] = torch.tensor([-brake_deceleration, 0.0])
    actions[KEEP_LANE] = torch.tensor([acceleration, 0.0])
    return actions


@torch.no_grad()
def drive(
    env, policy: str, seed: int, history: FrameHistory, imagination: ObjectImaginationEnv | None
) -> dict:
    """One episode of ``policy`` on the scene of ``seed``: crashed, distance driven [m], frames, overrides."""
    td = env.reset(seed=seed)  # one scene build (set_seed would build one, reset another)
    history.clear()
    travelled, frames, overrides = 0.0, 0, 0
    while True:
        history.append(*(td.get(key) for key in (keys.WORLD_EGO, keys.WORLD_OBJECTS, keys.OBJECT_ID)))
        command = FOLLOW
        if policy == "mpc":
            candidates = imagined_actions(td.get(keys.EGO_STATE), BRAKE_DECELERATION)
            command = int(
                score_action_sequences(
                    imagination, history.window(max_objects=imagination.num_objects), candidates
                ).argmax()
            )  # first max
        overrides += int(command != FOLLOW)
        before = td.get(keys.WORLD_EGO)[:2]
        td = env.step(td.set("action", torch.tensor(command)))
        nxt = td.get("next")
        travelled += float(torch.linalg.vector_norm(nxt.get(keys.WORLD_EGO)[:2] - before))
        frames += 1
        if bool(nxt.get("done")):
            return {
                "seed": seed,
                "crashed": bool(nxt.get(keys.CRASHED)),
                "distance": travelled,
                "frames": frames,
                "overrides": overrides,
            }
        td = nxt


def summarise(episodes: list[dict]) -> dict:
    frames = sum(e["frames"] for e in episodes)
    return {
        "episodes": len(episodes),
        "collisions": sum(e["crashed"] for e in episodes),
        "collision_rate": sum(e["crashed"] for e in episodes) / len(episodes),
        "mean_distance_m": sum(e["distance"] for e in episodes) / len(episodes),
        "override_rate": sum(e["overrides"] for e in episodes) / max(frames, 1),
    }


def main(argv: list[str] | None = None) -> dict:
    """Train (or load) the model, drive every scene with every policy; returns what OUT/results.json holds."""
    from tqdm import tqdm

    args = parse_args(argv)
    out = Path(args.out)
    model, cfg = load_or_train(args)
    N = cfg.max_objects
    imagination = ObjectImaginationEnv(
        model.eval(),
        num_objects=N,
        batch_size=[len(ACTIONS)],
        max_steps=args.plan_steps,
        risk_weight=args.risk_weight,
        collision_penalty=args.collision_penalty,
    )
    history = FrameHistory(cfg.history_len)
    results: dict = {"settings": dataclasses.asdict(args), "policies": {}}
    episodes: dict[str, dict[str, list]] = {policy: {} for policy in POLICIES}
    bar = tqdm(
        total=len(args.scenarios) * args.episodes * len(POLICIES), desc="episodes", disable=not args.progress
    )
    for scenario in args.scenarios:
        env = make_highway_env(
            scenario=scenario,
            family=args.family,
            split=args.split,
            max_objects=N,
            max_steps=args.max_steps,
            accepted_only=args.accepted_only,
        )
        try:
            for e in range(args.episodes):
                for policy in POLICIES:
                    run = drive(env, policy, args.seed + e, history, imagination)
                    episodes[policy].setdefault(scenario, []).append(run)
                    bar.update(1)
        finally:
            env.close()
    bar.close()
    for policy in POLICIES:
        every = [run for runs in episodes[policy].values() for run in runs]
        results["policies"][policy] = {
            "all": summarise(every),
            "by_scenario": {scenario: summarise(runs) for scenario, runs in episodes[policy].items()},
            "episodes": episodes[policy],
        }
    results["planning"] = {
        "plan_steps": imagination.max_steps,
        "frame_dt": cfg.frame_dt,
        "commands": list(ACTIONS),
        "model": cfg.to_dict(),
    }
    write_json_atomic(out / "results.json", results)
    print("| policy | scenario | episodes | collision rate | mean distance [m] | override rate |")
    print("|---|---|---|---|---|---|")
    for policy in POLICIES:
        rows = {**results["policies"][policy]["by_scenario"], "all": results["policies"][policy]["all"]}
        for scenario, row in rows.items():
            print(
                f"| {policy} | {scenario} | {row['episodes']} | {row['collision_rate']:.2f} | "
                f"{row['mean_distance_m']:.1f} | {row['override_rate']:.2f} |"
            )
    return results


if __name__ == "__main__":
    run_main(main)
