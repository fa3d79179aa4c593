"""Planning-aware evaluation: the paper's filtered-observation protocol (RQ4, Table 4) on highway-env.

The ego (highway-env's IDM/MOBIL) perceives only the objects a method selects, on the same scene and
script for every method; per type: D̄, IR against full observation, CR. Protocol, methods, metrics:
``docs/planning.md``.

    python -m torchrl_riskworld.experiments planning --scenarios 20 --seed 0 --out runs/planning
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from torchrl_riskworld.cli import dataclass_argv, refuse_existing, run_main
from torchrl_riskworld.experiments.planning_args import (
    DEFAULT_METHODS,
    METHOD_LABELS,
    PLANNING_TYPES,
    PlanningArgs,
    parse_args,
)
from torchrl_riskworld.experiments.planning_args import PROG as _PROG

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import numpy as np
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint
from torchrl_riskworld.data.atomic import write_json_atomic, write_text_atomic
from torchrl_riskworld.data.clip_format import TEST_SPLITS, ClipAnnotation
from torchrl_riskworld.data.generate import plan
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.data.scenarios.episode import (
    GenerationFailed,
    accepted_scene_seed,
    generate_clip,
    open_scene,
)
from torchrl_riskworld.data.scenarios.roads import Layout, layouts_in
from torchrl_riskworld.data.windows import observation_windows
from torchrl_riskworld.evaluation.baselines import KalmanBaseline, RandomBaseline, RangeBaseline
from torchrl_riskworld.geometry import box_gap
from torchrl_riskworld.runtime import intra_op_threads

REFERENCE = "full"


# --------------------------------------------------------------------------------------------
# Scenarios and selectors
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanningScenario:
    """A scene to run closed-loop.

    Attributes:
        name: scenario key (the dataset clip's name for generator scenarios).
        scenario_type: ``"interactive"`` or ``"obstacle"`` (any type with a recipe works).
        layout: the road layout.
        scene_seed: the scene's seed (the sub-seed of the generator's accepted attempt).
        place: a recipe (``place(script)``, placing the ego, ``script.risk`` and every other
            object); None: the type's recipe for the layout's family.
        num_frames: frames to simulate; None: the type's ``NUM_FRAMES``.
        novel: the recipe draws its held-out families and ranges (a ``test_novel`` scene).
    """

    name: str
    scenario_type: str
    layout: Layout
    scene_seed: int
    place: Callable | None = None
    num_frames: int | None = None
    novel: bool = False


class Episode:
    """What a selector reads at frame t: the recording up to t (``sim``), the scene's ``script``
    (its ``risk`` actors) and the ``scenario``.

    A selector is any object with ``perceived(episode) -> frozenset | None``: the highway-env
    objects the ego perceives for the next step (None: all of them).
    """

    def __init__(self, scenario: PlanningScenario, script, sim) -> None:
        self.scenario, self.script, self.sim = scenario, script, sim

    def window(self, frames: int):
        """The last ``frames`` recorded frames (up to t) as a clip."""
        return self.sim.to_clip(first=max(0, self.sim.frame - frames + 1))

    def objects_with_ids(self, ids: Sequence[int]) -> frozenset:
        wanted = set(ids)
        road = self.sim.road
        return frozenset(
            o for o in [*road.vehicles, *road.objects] if getattr(o, "_riskworld_id", None) in wanted
        )


class FullObservation:
    """Everything perceived (``perceives = None``)."""

    def perceived(self, episode: Episode) -> frozenset | None:
        return None


class GroundTruthRisk:
    """The recipe's scripted risk actors, from the first frame on."""

    def perceived(self, episode: Episode) -> frozenset | None:
        return frozenset(episode.script.risk)


class NoObservation:
    """Nothing perceived."""

    def perceived(self, episode: Episode) -> frozenset | None:
        return frozenset()


class FlagSelector:
    """A method that flags actors in a clip: the last frame's flags on the recent recording.

    Args:
        flags: ``flags(clip, annotation) -> [T, M] bool`` over a clip's actor slots, causal
            (frame t uses frames ≤ t), e.g. a baseline's ``flags``.
        frames: how many recent frames ``flags`` reads for its last frame.
    """

    def __init__(self, flags: Callable, frames: int) -> None:
        if frames < 1:
            raise ValueError(f"frames must be >= 1, got {frames}")
        self.flags, self.frames = flags, frames

    def perceived(self, episode: Episode) -> frozenset | None:
        clip = episode.window(self.frames)
        if clip.get(keys.CLIP_ACTOR_ID).shape[1] == 0:
            return frozenset()
        # A per-frame name: the Random baseline seeds its draw with it (reproducible, independent per frame).
        name = f"{episode.scenario.name}:{episode.sim.frame}"
        annotation = ClipAnnotation(name=name, scenario_type="non-interactive")
        flagged = self.flags(clip, annotation)[-1]  # [M]
        ids = clip.get(keys.CLIP_ACTOR_ID)[-1][flagged & clip.get(keys.CLIP_ACTOR_PRESENT)[-1]]
        return episode.objects_with_ids(ids.tolist())


def baseline_selector(baseline) -> FlagSelector:
    """A :class:`FlagSelector` of a RiskBench baseline, reading as many frames as the baseline needs.

    Range and Random read frame t only; the Kalman filter its ``history`` (1 s: 20 frames).
    """
    frames = max(1, round(baseline.history / baseline.dt)) if isinstance(baseline, KalmanBaseline) else 1
    return FlagSelector(baseline.flags, frames)


class RiskWorldSelector:
    """A RiskWorld model: candidates with σ(risk logit) ≥ η at the last frame.

    Args:
        model: ``make_riskworld(cfg)`` (eval mode is set); it must not read world features (the
            loop renders no frames).
        history_len, max_objects: the model's K and N.
        threshold: η.
    """

    def __init__(
        self, model: torch.nn.Module, *, history_len: int, max_objects: int, threshold: float
    ) -> None:
        self.model, self.threshold = model.eval(), threshold
        self.history_len, self.max_objects = history_len, max_objects

    @classmethod
    def from_checkpoint(cls, path) -> RiskWorldSelector:
        """The selector of a training checkpoint (``model_from_checkpoint``: model, K, N and η)."""
        model, cfg, eta = model_from_checkpoint(path)
        if cfg.use_world_features:
            raise ValueError(
                f"{path}: this model reads world (video) features; the planning loop renders no frames and "
                "computes none. Use a checkpoint trained with --features none."
            )
        return cls(model, history_len=cfg.history_len, max_objects=cfg.max_objects, threshold=eta)

    @torch.no_grad()
    def perceived(self, episode: Episode) -> frozenset | None:
        clip = episode.window(self.history_len)
        inputs = observation_windows(clip, history_len=self.history_len, max_objects=self.max_objects)
        out = self.model(inputs)
        flagged = (torch.sigmoid(out.get(keys.RISK_LOGIT).float()) >= self.threshold) & out.get(
            keys.OBJECT_MASK
        )
        return episode.objects_with_ids(out.get(keys.OBJECT_ID)[flagged].tolist())


def make_selectors(methods: Sequence[str], checkpoint=None) -> dict[str, object]:
    """The selectors of method names (keys of :data:`METHOD_LABELS`); ``riskworld`` needs ``checkpoint``."""
    unknown = [m for m in methods if m not in METHOD_LABELS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {list(METHOD_LABELS)}")
    builders = {
        "full": FullObservation,
        "ground_truth": GroundTruthRisk,
        "blind": NoObservation,
        "random": lambda: baseline_selector(RandomBaseline()),
        "range10": lambda: baseline_selector(RangeBaseline(10.0)),
        "kalman": lambda: baseline_selector(KalmanBaseline()),
        "riskworld": lambda: RiskWorldSelector.from_checkpoint(checkpoint),
    }
    if "riskworld" in methods and checkpoint is None:
        raise ValueError("method 'riskworld' needs a checkpoint")
    return {method: builders[method]() for method in methods}


# --------------------------------------------------------------------------------------------
# One closed-loop run
# --------------------------------------------------------------------------------------------


@dataclass
class Run:
    """One closed-loop run of a method on a scenario.

    Attributes:
        scenario: its name.
        collided: the ego collided with anything.
        min_gap: the smallest ego–risk-actor box gap over the run [m] (0 when they touched).
        distance: D, ``min_gap`` or 0 when the ego collided [m].
        frames: frames simulated (the run stops at a collision).
    """

    scenario: str
    collided: bool
    min_gap: float
    distance: float
    frames: int


def _corners(obj) -> np.ndarray:
    return np.asarray(obj.polygon()[:4], dtype=np.float64)  # [4, 2], highway-env's frame (a rotation of ours)


def run_episode(scenario: PlanningScenario, selector, *, ego_lane_changes: bool = True) -> Run:
    """Run ``scenario`` closed-loop with the ego perceiving what ``selector`` selects each frame.

    Args:
        scenario: the scene.
        selector: ``perceived(episode) -> frozenset | None`` (see :class:`Episode`).
        ego_lane_changes: True: the recipe's planner (IDM/MOBIL with lane changes where the recipe
            allows them); False: IDM only, the ego keeps its lane (then Full observation is no
            longer the generator's own run).
    """
    script, sim = open_scene(
        scenario.scenario_type,
        scenario.layout,
        scenario.scene_seed,
        render=False,
        place=scenario.place,
        num_frames=scenario.num_frames,
        novel=scenario.novel,
    )
    # The selectors run tiny tensor ops every frame: with intra-op threads they wait on each
    # other (40x slower for the Kalman filter on a loaded 2-core machine); one thread is fastest.
    with intra_op_threads(1):
        try:
            ego = script.ego
            if not hasattr(ego, "perceives"):
                raise TypeError(
                    f"{scenario.name}: the ego ({type(ego).__name__}) cannot have its perception restricted"
                )
            if not script.risk:
                raise ValueError(f"{scenario.name}: the recipe scripted no risk actor")
            episode = Episode(scenario, script, sim)
            ego_corners, risk_corners = [], []

            def measure() -> None:
                ego_corners.append(_corners(ego))
                risk_corners.append(np.stack([_corners(obj) for obj in script.risk]))

            def perceive(frame: int) -> None:
                measure()  # the state of frame - 1, before it is stepped
                ego.perceives = selector.perceived(episode)
                if not ego_lane_changes:  # after the script's triggers, which may enable lane changes
                    ego.enable_lane_change = False

            sim.callbacks.append(perceive)
            sim.run(script.run_frames, until=lambda s: bool(s.ego.crashed))
            measure()
            collided = bool(ego.crashed)
            frames = sim.frame
        finally:
            sim.close()
    gap = box_gap(
        torch.from_numpy(np.stack(ego_corners)).unsqueeze(1), torch.from_numpy(np.stack(risk_corners))
    )
    min_gap = float(gap.min())  # [F, R] -> the closest risk actor at the closest frame
    return Run(scenario.name, collided, min_gap, 0.0 if collided else min_gap, frames)


# --------------------------------------------------------------------------------------------
# Scenarios of the generator, runs, summary
# --------------------------------------------------------------------------------------------


def _progress(total: int, desc: str, enabled: bool, unit: str = "run"):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm ships with torchrl
        return None
    return tqdm(total=total, desc=desc, unit=unit)


def _test_jobs(scenario_type: str, seed: int, split: str = "test"):
    # The generator's plan is prefix-stable (clip i depends on (seed, type, i) only): grow it as needed.
    seen, per_type = 0, 16
    while True:
        jobs = [j for j in plan(per_type, seed) if j.scenario_type == scenario_type and j.split == split]
        yield from jobs[seen:]
        seen, per_type = len(jobs), 2 * per_type


def planning_scenarios(
    scenario_type: str,
    count: int,
    seed: int,
    *,
    max_skipped: int = 20,
    on_skip: Callable[[str], None] | None = None,
    progress: bool = False,
    split: str = "test",
) -> list[PlanningScenario]:
    """The first ``count`` clips of ``split`` (a test split) and ``scenario_type`` in the generator's plan
    for ``seed``, as scenarios.

    Each is the scene the generator accepts for that clip (found by generating it, unrendered),
    named like the clip. A clip the generator fails on is skipped (``on_skip`` gets the reason)
    and the next one taken, at most ``max_skipped`` times.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if split not in TEST_SPLITS:
        raise ValueError(f"split must be one of {TEST_SPLITS}, got {split!r}")
    novel = split == "test_novel"
    scenarios: list[PlanningScenario] = []
    skipped = 0
    bar = _progress(count, f"{scenario_type} scenes", progress, unit="scene")
    for job in _test_jobs(scenario_type, seed, split):
        layout = layouts_in(job.family, job.split)[job.layout_index]
        try:
            _, annotation = generate_clip(
                scenario_type, layout, job.seed, index=job.index, render=False, novel=novel
            )
        except GenerationFailed as error:
            skipped += 1
            if on_skip is not None:
                on_skip(str(error).splitlines()[0])
            if skipped > max_skipped:
                raise
            continue
        scenarios.append(
            PlanningScenario(
                annotation.name, scenario_type, layout, accepted_scene_seed(annotation), novel=novel
            )
        )
        if bar is not None:
            bar.update()
        if len(scenarios) == count:
            if bar is not None:
                bar.close()
            return scenarios
    raise AssertionError("unreachable: the plan is infinite")


def evaluate_planning(
    scenarios: dict[str, list[PlanningScenario]],
    selectors: dict[str, object],
    *,
    ego_lane_changes: bool = True,
    progress: bool = False,
) -> dict[str, dict[str, list[Run]]]:
    """Every selector on every scenario: ``{method: {type: [Run, ...]}}`` (scenario order kept).

    ``ego_lane_changes``: see :func:`run_episode`.
    """
    total = len(selectors) * sum(len(s) for s in scenarios.values())
    bar = _progress(total, "planning", progress)
    runs: dict[str, dict[str, list[Run]]] = {method: {t: [] for t in scenarios} for method in selectors}
    try:
        for scenario_type, type_scenarios in scenarios.items():
            for scenario in type_scenarios:
                for method, selector in selectors.items():
                    runs[method][scenario_type].append(
                        run_episode(scenario, selector, ego_lane_changes=ego_lane_changes)
                    )
                    if bar is not None:
                        bar.update()
    finally:
        if bar is not None:
            bar.close()
    return runs


def summarize(runs: dict[str, dict[str, list[Run]]], reference: str = REFERENCE) -> dict[str, dict]:
    """IR, CR and D̄ per method and scenario type.

    Args:
        runs: ``{method: {type: [Run, ...]}}``, every method on the same scenarios in the same order.
        reference: the method whose D̄ is D_full (Full observation).

    Returns:
        ``{method: {"label": row label, type: {"IR", "CR", "D", "D_full", "runs"}}}``; IR is None
        when D_full is 0 (every reference run collided or touched the risk actor).

    Examples:
        >>> full = [Run("a", False, 4.0, 4.0, 100), Run("b", False, 2.0, 2.0, 100)]
        >>> late = [Run("a", True, 0.0, 0.0, 60), Run("b", False, 1.5, 1.5, 100)]
        >>> table = summarize({"full": {"obstacle": full}, "range10": {"obstacle": late}})
        >>> full, range10 = table["full"]["obstacle"], table["range10"]["obstacle"]
        >>> full["IR"], range10["IR"], range10["CR"]
        (0.0, 0.75, 0.5)
    """
    if reference not in runs:
        raise ValueError(f"IR needs the reference method {reference!r} among the runs, got {list(runs)}")
    out: dict[str, dict] = {}
    for method, by_type in runs.items():
        row: dict = {"label": METHOD_LABELS.get(method, method)}
        for scenario_type, type_runs in by_type.items():
            reference_runs = runs[reference].get(scenario_type, [])
            if [r.scenario for r in type_runs] != [r.scenario for r in reference_runs]:
                raise ValueError(
                    f"{method} and {reference} were not run on the same {scenario_type} scenarios"
                )
            if not type_runs:
                continue
            mean = sum(r.distance for r in type_runs) / len(type_runs)
            mean_full = sum(r.distance for r in reference_runs) / len(reference_runs)
            # "+ 0.0" turns the reference's -0.0 into 0.0
            ir = -(mean - mean_full) / mean_full + 0.0 if mean_full > 0 else None
            row[scenario_type] = {
                "IR": ir,
                "CR": sum(r.collided for r in type_runs) / len(type_runs),
                "D": mean,
                "D_full": mean_full,
                "runs": len(type_runs),
            }
        out[method] = row
    return out


def planning_table(summary: dict[str, dict], types: Sequence[str] = PLANNING_TYPES) -> str:
    """A markdown table in the layout of the paper's Table 4: IR and CR (%) per scenario type.

    Args:
        summary: :func:`summarize`'s output (rows in its order).
        types: the column groups.

    Examples:
        >>> row = {"label": "Range (10m)", "obstacle": {"IR": 0.24, "CR": 0.264}}
        >>> print(planning_table({"range10": row}).splitlines()[2])
        | Range (10m) | - | - | 0.24 | 26.4 |
    """
    header = ["Method"]
    for scenario_type in types:
        short = scenario_type.capitalize()
        header += [f"{short} IR ↓", f"{short} CR (%) ↓"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, row in summary.items():
        cells = [row.get("label", method)]
        for scenario_type in types:
            values = row.get(scenario_type)
            ir = None if values is None else values["IR"]
            cells += [
                "-" if ir is None else f"{ir:.2f}",
                "-" if values is None else f"{100 * values['CR']:.1f}",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _planning_methods(args: PlanningArgs) -> list[str]:
    # The methods run, in METHOD_LABELS' order, 'full' always (IR's reference); riskworld needs a checkpoint.
    if args.scenarios < 1:
        raise ValueError(f"--scenarios must be >= 1, got {args.scenarios}")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        raise FileNotFoundError(f"--checkpoint {args.checkpoint}: no such file")
    requested = args.methods
    if requested is None:
        requested = [m for m in DEFAULT_METHODS if m != "riskworld" or args.checkpoint is not None]
        if args.checkpoint is None:
            print("no --checkpoint: RiskWorld is skipped", file=sys.stderr)
    elif "riskworld" in requested and args.checkpoint is None:
        raise ValueError("method 'riskworld' needs --checkpoint")
    return [m for m in METHOD_LABELS if m == REFERENCE or m in requested]


@one_writer()
def run_planning(args: PlanningArgs, *, command: str | None = None) -> dict:
    """The planning study as ``args`` say: writes ``OUT/planning.json`` and ``planning.md``, prints the table.

    ``command`` heads ``planning.md`` (default: the command line that gives ``args``). Returns what
    ``planning.json`` holds.

    Raises:
        ValueError: ``scenarios`` below 1, or ``riskworld`` without a checkpoint. FileNotFoundError: no
            such checkpoint. FileExistsError: ``out`` holds results and not ``force``.
    """
    methods = _planning_methods(args)
    refuse_existing(args.out, force=args.force)
    selectors = make_selectors(methods, args.checkpoint)  # CheckpointError: a ValueError, one line
    scenarios: dict[str, list[PlanningScenario]] = {}
    skipped: list[str] = []
    for scenario_type in args.types:
        scenarios[scenario_type] = planning_scenarios(
            scenario_type,
            args.scenarios,
            args.seed,
            split=args.split,
            on_skip=skipped.append,
            progress=args.progress,
        )
    runs = evaluate_planning(
        scenarios, selectors, ego_lane_changes=args.ego_lane_changes == "recipe", progress=args.progress
    )
    summary = summarize(runs)
    table = planning_table(summary, args.types)
    settings = {
        "scenarios": args.scenarios,
        "seed": args.seed,
        "split": args.split,
        "types": args.types,
        "methods": methods,
        "ego_lane_changes": args.ego_lane_changes,
        "checkpoint": None if args.checkpoint is None else str(args.checkpoint),
    }
    result = {
        "settings": settings,
        "scenarios": {
            t: [{"name": s.name, "layout_id": s.layout.layout_id, "scene_seed": s.scene_seed} for s in ss]
            for t, ss in scenarios.items()
        },
        "skipped": skipped,
        "runs": {m: {t: [asdict(r) for r in rs] for t, rs in by_type.items()} for m, by_type in runs.items()},
        "summary": summary,
    }
    out = Path(args.out)
    write_json_atomic(out / "planning.json", result)
    command = f"{_PROG} {' '.join(dataclass_argv(args))}" if command is None else command
    write_text_atomic(out / "planning.md", f"`{command}`\n\n{table}\n")
    print(table)
    print(f"\nwritten: {out / 'planning.json'}, {out / 'planning.md'}")
    return result


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    run_planning(parse_args(argv), command=f"{_PROG} {' '.join(argv)}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
