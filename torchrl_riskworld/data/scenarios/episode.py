"""Simulate one scripted scene, label it from its counterfactual replays, cut it into a clip.

A recipe draws a scene; the simulation runs it; the type's ``annotate`` replays it unrendered
(:func:`replay`) to confirm the scripted actor as the cause and to find the ego's reaction
(docs/data.md, "Labels"). A scene that fails a check is *rejected* and another is drawn from the
next sub-seed, so the result is still a deterministic function of (scenario type, layout, seed).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, CorruptClipError, validate_clip
from torchrl_riskworld.data.labels import DEFAULT_CAUSAL, CausalThresholds, EgoTrack, anticipation_window
from torchrl_riskworld.data.perception import DEFAULT_CAMERA, CameraConfig, camera_perception
from torchrl_riskworld.data.scenarios import (
    collision,
    interactive,
    lookalike,
    lookalike_obstacle,
    non_interactive,
    obstacle,
)
from torchrl_riskworld.data.scenarios.benchmarks import (
    DEFAULT_BENCHMARK,
    LOOKALIKE_BENCHMARK,
    benchmark_types,
)
from torchrl_riskworld.data.scenarios.causal import ReplayResult
from torchrl_riskworld.data.scenarios.roads import Layout, env_class, env_config
from torchrl_riskworld.data.scenarios.script import Event, Rejected, Script
from torchrl_riskworld.data.scenarios.simulation import Simulation

#: scenario type -> its module (recipes per family, ``NUM_FRAMES``, ``annotate``).
SCENARIO_MODULES = {
    "interactive": interactive,
    "collision": collision,
    "obstacle": obstacle,
    "non-interactive": non_interactive,
}
_ACTOR_KEYS = (
    keys.CLIP_ACTOR_ID,
    keys.CLIP_ACTOR_PRESENT,
    keys.CLIP_ACTOR_XY,
    keys.CLIP_ACTOR_HEADING,
    keys.CLIP_ACTOR_VELOCITY,
    keys.CLIP_ACTOR_LENGTH,
    keys.CLIP_ACTOR_WIDTH,
    keys.CLIP_ACTOR_CATEGORY,
    keys.CLIP_ACTOR_BOX,
    keys.CLIP_ACTOR_BOX_VISIBLE,
)


def recipes(scenario_type: str, benchmark: str = DEFAULT_BENCHMARK) -> dict:
    """Road family -> scene builder of ``scenario_type`` in ``benchmark`` (``scenarios.benchmarks``).

    The default benchmark's are the type module's ``RECIPES``; the look-alike benchmark's are
    :data:`lookalike.RECIPES` (interactive: the risky branch, non-interactive: the negative one) and, for
    ``obstacle``, :data:`lookalike_obstacle.RECIPES` (a pair builds both branches: :func:`pair_places`).

    Raises:
        ValueError: an unknown benchmark, or a type the benchmark has no clips of.
    """
    if scenario_type not in benchmark_types(benchmark):
        raise ValueError(f"the {benchmark} benchmark has no {scenario_type} clips")
    if benchmark == DEFAULT_BENCHMARK:
        return SCENARIO_MODULES[scenario_type].RECIPES
    return lookalike_obstacle.RECIPES if scenario_type == "obstacle" else lookalike.RECIPES[scenario_type]


class GenerationFailed(RuntimeError):
    """No scene drawn for a (type, layout, seed) passed its checks within the allowed attempts."""


def clip_name(layout: Layout, index: int, seed: int) -> str:
    """A RiskBench-style scenario key ``<basic>_<variant>`` (variant = the last three ``_`` fields)."""
    return f"{layout.layout_id}_{index:05d}_s{seed}_clear_"


def scene_seed(seed: int, attempt: int) -> int:
    """The seed of the scene drawn at 0-based ``attempt`` for clip seed ``seed``.

    A generated clip's scene is ``scene_seed(annotation.seed, annotation.extra["attempts"] - 1)``, a
    look-alike pair's ``scene_seed(pair_seed, attempt)`` recorded as ``extra["scene_seed"]``
    (:func:`accepted_scene_seed` reads either): :func:`open_scene` with it rebuilds that scene (the
    planning-aware evaluation replays it; a look-alike clip's with
    ``benchmark=annotation.extra["benchmark"]``).
    """
    return zlib.crc32(f"{seed}:{attempt}".encode())


def accepted_scene_seed(annotation: ClipAnnotation) -> int:
    """The seed of the scene :func:`generate_clip` (or :func:`generate_pair`, which records it as
    ``extra["scene_seed"]``) accepted for ``annotation``'s clip (for :func:`open_scene`)."""
    if "scene_seed" in annotation.extra:
        return int(annotation.extra["scene_seed"])
    return scene_seed(annotation.seed, annotation.extra["attempts"] - 1)


def open_scene(
    scenario_type: str,
    layout: Layout,
    seed: int,
    *,
    render: bool,
    place=None,
    num_frames: int | None = None,
    novel: bool = False,
    benchmark: str = DEFAULT_BENCHMARK,
) -> tuple[Script, Simulation]:
    """Build a recipe's scene, ready to step: ``(script, sim)`` with the script's triggers attached.

    Args:
        scenario_type: a key of :data:`SCENARIO_MODULES`.
        layout: the road layout.
        seed: the scene's seed (:func:`scene_seed`): the recipe's generator and the env's seed.
        render: record RGB frames and pixel boxes.
        place: a recipe to use instead of the type's recipe for the layout's family.
        num_frames: frames the script runs for (default: the type's ``NUM_FRAMES``).
        novel: the recipe draws its held-out manoeuvre families and parameter ranges (``test_novel``).
        benchmark: whose recipes (:func:`recipes`); the type's label rule and length are the same in
            every benchmark.

    Raises:
        Rejected: the recipe refused the scene while placing it.
    """
    module = SCENARIO_MODULES[scenario_type]
    if place is None:
        by_road = recipes(scenario_type, benchmark)
        if layout.family not in by_road:
            raise ValueError(f"no {scenario_type} recipe for road family {layout.family!r}")
        place = by_road[layout.family]
    script = Script(
        layout,
        np.random.default_rng(seed),
        module.NUM_FRAMES if num_frames is None else num_frames,
        place,
        novel=novel,
    )
    sim = Simulation(env_class(layout.family), env_config(layout), script.build, seed=seed, render=render)
    sim.callbacks.append(script.on_frame)
    return script, sim


def ego_track(sim: Simulation) -> EgoTrack:
    """The ego's recorded positions and speeds (every frame of the simulation so far)."""
    ego = torch.tensor([frame.ego[:4] for frame in sim.frames], dtype=torch.float32)  # x, y, heading, speed
    return EgoTrack(ego[:, 0:2], ego[:, 3])


def replay(
    scenario_type: str,
    layout: Layout,
    seed: int,
    *,
    hide_risk: bool = False,
    perceive: str | None = None,
    place=None,
    num_frames: int | None = None,
    novel: bool = False,
    benchmark: str = DEFAULT_BENCHMARK,
) -> ReplayResult:
    """Rerun a scene unrendered with the ego's perception changed (the counterfactuals of the labels).

    Args:
        scenario_type, layout, seed, place, num_frames, novel, benchmark: as :func:`open_scene`.
        hide_risk: the scripted risk actors become ghosts for the ego: it neither perceives them
            nor collides with them (nor does anyone else), as if they were not there for it.
        perceive: ``"risk"``: the ego perceives only the scripted risk actors (every other actor
            stays in the physics); ``"nothing"``: it perceives no one; None: as scripted.

    Returns:
        The ego's track until the end of the scene or its first collision, and what it hit.
    """
    if perceive not in (None, "risk", "nothing"):
        raise ValueError(f"perceive must be None, 'risk' or 'nothing', got {perceive!r}")
    script, sim = open_scene(
        scenario_type,
        layout,
        seed,
        render=False,
        place=place,
        num_frames=num_frames,
        novel=novel,
        benchmark=benchmark,
    )
    try:
        ego = script.ego
        if hide_risk:
            ego.blind_to = frozenset(ego.blind_to | set(script.risk))
            for actor in script.risk:
                actor.collidable = False
        if perceive is not None:
            ego.perceives = frozenset(script.risk if perceive == "risk" else ())
        sim.run(script.run_frames, until=lambda s: bool(s.ego.crashed))
        if not ego.crashed:
            return ReplayResult(ego_track(sim), [], [])
        road = sim.road
        hit = [o for o in [*road.vehicles, *road.objects] if o is not ego and (o.crashed or o.hit)]
        describe = [
            (any(o is r for r in script.risk), f"{type(o).__name__} in lane {o.lane_index}") for o in hit
        ]
        return ReplayResult(
            ego_track(sim),
            [d for risk, d in describe if risk],
            [d for risk, d in describe if not risk] or ([] if hit else ["an unknown object"]),
            hit_frame=sim.frame,
        )
    finally:
        sim.close()


def labelled_only_collision(
    scenario_type: str, layout: Layout, seed: int, *, place=None, num_frames: int | None = None
) -> str | None:
    """Replay a scene with the ego perceiving **only** the scripted risk actors; what it hits, or None.

    Every other actor stays in the physics but is hidden from the ego's IDM/MOBIL, for the recipe's
    whole length. If the ego collides, the actor it hits is one it had to react to, so a label
    that omits it is incomplete. This is the planning-aware evaluation's *Ground-truth risk* run
    (:mod:`torchrl_riskworld.experiments.planning`): on accepted scenes it is collision-free by construction.

    Args: as :func:`open_scene` (the scene is not rendered).

    Returns:
        None when the run is collision-free, else a description of what the ego hit.
    """
    result = replay(scenario_type, layout, seed, perceive="risk", place=place, num_frames=num_frames)
    if result.hit_frame is None:
        return None
    what = ", ".join(result.hit_risk + result.hit_other)
    return f"an ego perceiving only the labelled risk actors hits {what} at frame {result.hit_frame}"


def _cut(full: TensorDict, first: int, last: int) -> TensorDict:
    clip = full[first : last + 1].clone()
    keep = clip.get(keys.CLIP_ACTOR_PRESENT).any(0)  # actor slots seen inside the window
    for key in _ACTOR_KEYS:
        clip.set(key, clip.get(key)[:, keep])
    clip.set(keys.CLIP_FRAME, torch.arange(1, clip.batch_size[0] + 1))
    return clip


def generate_clip(
    scenario_type: str,
    layout: Layout,
    seed: int,
    *,
    index: int = 0,
    render: bool = True,
    thresholds: CausalThresholds = DEFAULT_CAUSAL,
    max_attempts: int = 30,
    check_labels: bool = True,
    camera: CameraConfig | None = DEFAULT_CAMERA,
    novel: bool = False,
    lead: int = 0,
    benchmark: str = DEFAULT_BENCHMARK,
) -> tuple[TensorDict, ClipAnnotation]:
    """One annotated clip of ``scenario_type`` on ``layout``, a deterministic function of ``seed``.

    The scene runs once as recorded (rendered when ``render``) and again unrendered for its
    counterfactuals (the type's ``annotate``: :mod:`~torchrl_riskworld.data.scenarios.causal`).
    ``check_labels``: also reject scenes in which an actor the labels do not name changed the
    ego's behaviour (one more unrendered run); off only to study the rejected scenes.
    ``camera``: the front camera whose detections the clip stores (:mod:`~torchrl_riskworld.data.perception`);
    None stores none (oracle perception). ``novel``: draw the type's held-out manoeuvre families
    and parameter ranges (the ``test_novel`` split) instead of the training ones. ``lead``: open
    interactive and obstacle windows up to this many frames before the ego's reaction
    (:func:`~torchrl_riskworld.data.labels.anticipation_window`; 0: RiskBench's reaction window).
    The scene and the clip's frames do not depend on it, only the labels. ``benchmark``: whose scene
    recipes (:func:`recipes`); a look-alike clip's annotation also holds its decision frame and branch.

    Returns:
        ``(clip, annotation)``: frames renumbered from 1, actor slots limited to the actors seen
        in the clip; the annotation's frames refer to that numbering.

    Raises:
        GenerationFailed: when ``max_attempts`` scenes in a row are rejected (the reasons are listed).
    """
    if layout.family not in recipes(scenario_type, benchmark):
        raise ValueError(f"no {scenario_type} recipe for road family {layout.family!r}")
    recording = _Recording(
        render, novel, thresholds, check_labels, lead, benchmark, camera, noise_per_actor=False
    )
    reasons: list[str] = []
    for attempt in range(max_attempts):
        try:
            return _attempt(
                scenario_type, layout, (index, seed, attempt), scene_seed(seed, attempt), recording
            )
        except Rejected as reason:
            reasons.append(f"attempt {attempt}: {reason}")
    raise GenerationFailed(
        f"no {scenario_type} clip on {layout.layout_id} for seed {seed} after {max_attempts} attempts:\n  "
        + "\n  ".join(reasons)
    )


def generate_pair(
    layout: Layout,
    pair_seed: int,
    names: dict[str, tuple[int, int]],
    *,
    render: bool = True,
    thresholds: CausalThresholds = DEFAULT_CAUSAL,
    max_attempts: int = 30,
    check_labels: bool = True,
    camera: CameraConfig | None = DEFAULT_CAMERA,
    novel: bool = False,
    lead: int = 0,
    benchmark: str = LOOKALIKE_BENCHMARK,
) -> dict[str, tuple[TensorDict, ClipAnnotation]]:
    """A look-alike scene's two branches as two clips of one scene: scenario type -> ``(clip, annotation)``.

    ``names``: the pair's risky type (``interactive`` or ``obstacle``) and ``non-interactive``, each ->
    the ``(index, clip seed)`` its clip's name and ``annotation.seed`` hold. Each attempt draws one scene
    (``scene_seed(pair_seed, attempt)``) of the risky type's family (:func:`pair_places`) and runs it once
    per branch, the risky one first; the first scene that *both* branches' checks accept gives both clips.
    The two clips are then the same scene up to t_d (same draws, same layout, same window, same camera
    noise), so nothing before t_d tells them apart, and acceptance cannot keep one kind of scene in one
    branch only. The scene's seed is ``annotation.extra["scene_seed"]`` (:func:`accepted_scene_seed`) and
    ``extra["pair"]`` names the other clip. The camera's drops and noise are drawn per actor
    (``camera_perception``'s ``seed``), so an actor seen in one branch only after t_d changes nothing
    before it. Other arguments: as :func:`generate_clip`.

    Raises:
        GenerationFailed: when ``max_attempts`` scenes in a row are rejected by either branch.
    """
    places = pair_places(names, layout.family)
    recording = _Recording(
        render, novel, thresholds, check_labels, lead, benchmark, camera, noise_per_actor=True
    )
    reasons: list[str] = []
    for attempt in range(max_attempts):
        sub_seed = scene_seed(pair_seed, attempt)
        clips = {}
        try:
            for scenario_type, place in places.items():
                named = (*names[scenario_type], attempt)
                clips[scenario_type] = _attempt(scenario_type, layout, named, sub_seed, recording, place)
        except Rejected as reason:
            reasons.append(f"attempt {attempt}: {lookalike.BRANCH_OF_TYPE[scenario_type]} branch: {reason}")
            continue
        pair = {scenario_type: annotation.name for scenario_type, (_, annotation) in clips.items()}
        for scenario_type, (_, annotation) in clips.items():
            (annotation.extra["pair"],) = (name for other, name in pair.items() if other != scenario_type)
            annotation.extra["scene_seed"] = sub_seed
        return clips
    shown = " and ".join(clip_name(layout, *named) for named in names.values())
    raise GenerationFailed(
        f"no look-alike pair ({shown}) on {layout.layout_id} for pair seed {pair_seed} after {max_attempts} "
        "attempts:\n  " + "\n  ".join(reasons)
    )


#: The type of a look-alike pair's negative branch.
NEGATIVE_TYPE = "non-interactive"


def pair_places(names, road_family: str) -> dict:
    """A look-alike pair's scene builders, risky type first: ``{risky type: its family's risky branch,
    "non-interactive": the same family's negative branch}`` (``names``: the pair's two types)."""
    risky = [scenario_type for scenario_type in names if scenario_type != NEGATIVE_TYPE]
    if len(risky) != 1 or NEGATIVE_TYPE not in names or len(names) != 2:
        raise ValueError(f"a pair is a risky type and {NEGATIVE_TYPE}, got {sorted(names)}")
    (risky_type,) = risky
    family = {"interactive": lookalike, "obstacle": lookalike_obstacle}.get(risky_type)
    if family is None or road_family not in family.ROAD_RECIPES:
        raise ValueError(f"no look-alike {risky_type} pair on road family {road_family!r}")
    return {
        risky_type: family.recipe(road_family, lookalike.RISKY),
        NEGATIVE_TYPE: family.recipe(road_family, lookalike.NEGATIVE),
    }


@dataclass(frozen=True)
class _Recording:
    # How a scene is recorded and labelled (generate_clip's and generate_pair's arguments); the camera's
    # drops and noise per actor for a pair (the two branches share them before t_d).
    render: bool
    novel: bool
    thresholds: CausalThresholds
    check_labels: bool
    lead: int
    benchmark: str
    camera: CameraConfig | None
    noise_per_actor: bool


def _attempt(
    scenario_type: str,
    layout: Layout,
    named: tuple[int, int, int],
    sub_seed: int,
    recording: _Recording,
    place=None,
) -> tuple[TensorDict, ClipAnnotation]:
    # One scene (seed `sub_seed`; built by `place`, None: the type's recipe) run, labelled and cut into
    # the clip named by (index, clip seed, attempt); raises Rejected.
    event, full, sim = _run_and_annotate(
        scenario_type,
        layout,
        sub_seed,
        place=place,
        render=recording.render,
        novel=recording.novel,
        thresholds=recording.thresholds,
        check_labels=recording.check_labels,
        lead=recording.lead,
        benchmark=recording.benchmark,
    )
    first, last = event.window
    clip = _cut(full, first, last)
    camera = recording.camera
    if camera is not None:
        noise_seed = zlib.crc32(f"camera:{sub_seed}".encode())
        if recording.noise_per_actor:
            clip.update(camera_perception(clip, camera, seed=noise_seed))
        else:
            clip.update(camera_perception(clip, camera, generator=torch.Generator().manual_seed(noise_seed)))
    annotation = _annotation(event, sim, scenario_type, layout, *named, recording.benchmark)
    try:  # e.g. a critical frame cut to the clip's end where the risk actor is not recorded
        validate_clip(clip, annotation)
    except CorruptClipError as err:
        raise Rejected(f"the cut clip is inconsistent ({err})") from err
    return clip, annotation


def _run_and_annotate(
    scenario_type: str,
    layout: Layout,
    seed: int,
    *,
    render: bool,
    novel: bool,
    thresholds: CausalThresholds,
    check_labels: bool,
    lead: int = 0,
    benchmark: str = DEFAULT_BENCHMARK,
    place=None,
) -> tuple[Event, TensorDict, Simulation]:
    # The recorded run, then the type's counterfactual annotation (raises Rejected); `place`: the scene's
    # builder, the replays' too (None: the type's recipe).
    module = SCENARIO_MODULES[scenario_type]
    until = getattr(module, "stop_when", None)
    script, sim = open_scene(
        scenario_type, layout, seed, render=render, novel=novel, benchmark=benchmark, place=place
    )
    try:
        sim.run(script.run_frames, until=until)
    finally:
        sim.close()
    full = sim.to_clip()
    slot_of = {int(actor): m for m, actor in enumerate(full.get(keys.CLIP_ACTOR_ID)[0].tolist())}
    risk_ids = [sim.actor_id(obj) for obj in script.risk]
    if any(actor not in slot_of for actor in risk_ids):
        raise Rejected("a scripted risk actor never came within the radius")

    def counterfactual(**kwargs) -> ReplayResult:
        return replay(scenario_type, layout, seed, novel=novel, benchmark=benchmark, place=place, **kwargs)

    checks = counterfactual if check_labels else _no_check(counterfactual)
    risk_slots = [slot_of[a] for a in risk_ids]
    event = module.annotate(full, script, risk_slots, ego_track(sim), checks, thresholds)
    event.family, event.density, event.decision = (
        script.family,
        getattr(script, "density", ""),
        script.decision,
    )
    if event.decision is not None:
        if not event.window[0] <= event.decision.frame <= event.window[1]:
            raise Rejected("the decision frame falls outside the clip")
        event.decision_actor = risk_ids[0]
    if scenario_type in ("interactive", "obstacle"):
        event.reaction = event.interval
        seen = full.get(keys.CLIP_ACTOR_PRESENT)[:, risk_slots].any(-1)  # [T] any risk actor recorded
        event.interval = anticipation_window(
            event.reaction, lead=lead, onset=script.onset, first_seen=int(torch.nonzero(seen)[0])
        )
    return event, full, sim


def _no_check(counterfactual):
    # check_labels=False: the cause is still confirmed (it gives the window); the completeness replay is
    # skipped.
    def replay_or_skip(*, hide_risk: bool = False, perceive: str | None = None) -> ReplayResult:
        if perceive is not None:
            return ReplayResult(EgoTrack(torch.zeros(0, 2), torch.zeros(0)), [], [])
        return counterfactual(hide_risk=hide_risk)

    return replay_or_skip


def _annotation(
    event: Event,
    sim: Simulation,
    scenario_type: str,
    layout: Layout,
    index: int,
    seed: int,
    attempt: int,
    benchmark: str = DEFAULT_BENCHMARK,
) -> ClipAnnotation:
    first, last = event.window
    ids = [sim.actor_id(obj) for obj in event.risk_objects]

    def in_clip(
        frames: tuple[int, int] | None,
    ) -> list[int] | None:  # the clip's frame numbers (from 1), clipped
        return (
            None if frames is None else [max(first, frames[0]) - first + 1, min(last, frames[1]) - first + 1]
        )

    interval = in_clip(event.interval)
    extra = {"attempts": attempt + 1, "family": event.family, "density": event.density}
    if event.reaction is not None:
        extra["reaction"] = in_clip(event.reaction)
    if benchmark != DEFAULT_BENCHMARK:
        extra["benchmark"] = benchmark
    if event.decision is not None:  # a look-alike scene: t_d and the cue's end in the clip's frame numbers
        extra["decision_frame"] = event.decision.frame - first + 1
        extra["cue_end_frame"] = min(event.decision.cue_end, last) - first + 1
        extra["branch"] = event.decision.branch
        extra["decision_actor"] = event.decision_actor
    return ClipAnnotation(
        name=clip_name(layout, index, seed),
        scenario_type=scenario_type,
        risk_actor_ids=ids,
        event_interval=interval,
        behavior_window=interval if scenario_type in ("interactive", "obstacle") else None,
        critical_frame=None if event.critical is None else min(max(event.critical, first), last) - first + 1,
        road_family=layout.family,
        layout_id=layout.layout_id,
        seed=seed,
        extra=extra,
    )
