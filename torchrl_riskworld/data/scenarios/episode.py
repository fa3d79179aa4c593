"""Simulate one scripted scene, annotate it with the label rules, cut it into a clip.

A recipe draws a scene; the simulation runs it; the scenario type's ``annotate`` checks that
the scene shows what the recipe intended (and nothing else) and finds its event. Interactive and
obstacle scenes must also have *complete* labels (:func:`labelled_only_collision`): an ego that
perceives only the labelled risk actors drives the scene without a collision, so no other actor
is one the ego has to react to. A scene that fails a check is *rejected* and another is drawn from
the next sub-seed, so the result is still a deterministic function of (scenario type, layout, seed).
"""

from __future__ import annotations

import zlib

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip import ClipAnnotation
from torchrl_riskworld.data.labels import DEFAULT_THRESHOLDS, DetectorThresholds, ego_actor_ttc
from torchrl_riskworld.data.scenarios import collision, interactive, non_interactive, obstacle
from torchrl_riskworld.data.scenarios.roads import Layout, env_class, env_config
from torchrl_riskworld.data.scenarios.script import Rejected, Script
from torchrl_riskworld.data.scenarios.simulation import Simulation

#: scenario type -> its module (recipes per family, ``NUM_FRAMES``, ``annotate``).
SCENARIO_MODULES = {
    "interactive": interactive,
    "collision": collision,
    "obstacle": obstacle,
    "non-interactive": non_interactive,
}
_ACTOR_KEYS = (
    keys.CLIP_ACTOR_ID, keys.CLIP_ACTOR_PRESENT, keys.CLIP_ACTOR_XY, keys.CLIP_ACTOR_HEADING,
    keys.CLIP_ACTOR_VELOCITY, keys.CLIP_ACTOR_LENGTH, keys.CLIP_ACTOR_WIDTH, keys.CLIP_ACTOR_CATEGORY,
    keys.CLIP_ACTOR_BOX, keys.CLIP_ACTOR_BOX_VISIBLE,
)  # fmt: skip


#: Scenario types whose labels must name every actor the ego has to react to (:func:`labelled_only_collision`).
COMPLETE_LABEL_TYPES = ("interactive", "obstacle")


class GenerationFailed(RuntimeError):
    """No scene drawn for a (type, layout, seed) passed its checks within the allowed attempts."""


def clip_name(layout: Layout, index: int, seed: int) -> str:
    """A RiskBench-style scenario key ``<basic>_<variant>`` (variant = the last three ``_`` fields)."""
    return f"{layout.layout_id}_{index:05d}_s{seed}_clear_"


def scene_seed(seed: int, attempt: int) -> int:
    """The seed of the scene drawn at 0-based ``attempt`` for clip seed ``seed``.

    A generated clip's scene is ``scene_seed(annotation.seed, annotation.extra["attempts"] - 1)``
    (:func:`accepted_scene_seed`): :func:`open_scene` with it rebuilds that scene (the planning-aware evaluation replays it).
    """
    return zlib.crc32(f"{seed}:{attempt}".encode())


def accepted_scene_seed(annotation: ClipAnnotation) -> int:
    """The seed of the scene :func:`generate_clip` accepted for ``annotation``'s clip (for :func:`open_scene`)."""
    return scene_seed(annotation.seed, annotation.extra["attempts"] - 1)


def open_scene(scenario_type: str, layout: Layout, seed: int, *, render: bool, place=None,
               num_frames: int | None = None) -> tuple[Script, Simulation]:  # fmt: skip
    """Build a recipe's scene, ready to step: ``(script, sim)`` with the script's triggers attached.

    Args:
        scenario_type: a key of :data:`SCENARIO_MODULES`.
        layout: the road layout.
        seed: the scene's seed (:func:`scene_seed`): the recipe's generator and the env's seed.
        render: record RGB frames and pixel boxes.
        place: a recipe to use instead of the type's recipe for the layout's family.
        num_frames: frames the script runs for (default: the type's ``NUM_FRAMES``).

    Raises:
        Rejected: the recipe refused the scene while placing it.
    """
    module = SCENARIO_MODULES[scenario_type]
    if place is None and layout.family not in module.RECIPES:
        raise ValueError(f"no {scenario_type} recipe for road family {layout.family!r}")
    script = Script(layout, np.random.default_rng(seed), module.NUM_FRAMES if num_frames is None else num_frames,
                    module.RECIPES[layout.family] if place is None else place)  # fmt: skip
    sim = Simulation(env_class(layout.family), env_config(layout), script.build, seed=seed, render=render)
    sim.callbacks.append(script.on_frame)
    return script, sim


def labelled_only_collision(scenario_type: str, layout: Layout, seed: int, *, place=None,
                            num_frames: int | None = None) -> str | None:  # fmt: skip
    """Replay a scene with the ego perceiving **only** the scripted risk actors; what it hits, or None.

    The counterfactual of the labels: every other actor stays in the physics but is hidden from
    the ego's IDM/MOBIL (``perceives``), for the recipe's whole length. If the ego collides, the
    actor it hits is one it had to react to, so a label that omits it is incomplete. This is the
    planning-aware evaluation's *Ground-truth risk* run
    (:mod:`torchrl_riskworld.evaluation.planning`): on accepted scenes it is collision-free by
    construction.

    Args: as :func:`open_scene` (the scene is not rendered).

    Returns:
        None when the run is collision-free, else a description of what the ego hit.
    """
    script, sim = open_scene(scenario_type, layout, seed, render=False, place=place, num_frames=num_frames)
    try:
        ego = script.ego
        ego.perceives = frozenset(script.risk)
        sim.run(script.num_frames, until=lambda s: bool(s.ego.crashed))
        if not ego.crashed:
            return None
        road = sim.road
        hit = [o for o in [*road.vehicles, *road.objects] if o is not ego and (o.crashed or o.hit)]
        what = ", ".join(f"{type(o).__name__} in lane {o.lane_index}" for o in hit) or "an unknown object"
        return f"an ego perceiving only the labelled risk actors hits {what} at frame {sim.frame}"
    finally:
        sim.close()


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
    thresholds: DetectorThresholds = DEFAULT_THRESHOLDS,
    max_attempts: int = 30,
    check_labels: bool = True,
) -> tuple[TensorDict, ClipAnnotation]:
    """One annotated clip of ``scenario_type`` on ``layout``, a deterministic function of ``seed``.

    ``check_labels``: reject interactive and obstacle scenes whose labels are incomplete
    (:func:`labelled_only_collision`; one more unrendered run of the scene). Off only to study
    the rejected scenes.

    Returns:
        ``(clip, annotation)``: frames renumbered from 1, actor slots limited to the actors seen
        in the clip; the annotation's frames refer to that numbering.

    Raises:
        GenerationFailed: when ``max_attempts`` scenes in a row are rejected (the reasons are listed).
    """
    module = SCENARIO_MODULES[scenario_type]
    if layout.family not in module.RECIPES:
        raise ValueError(f"no {scenario_type} recipe for road family {layout.family!r}")
    reasons: list[str] = []
    for attempt in range(max_attempts):
        sim = None
        try:
            script, sim = open_scene(scenario_type, layout, scene_seed(seed, attempt), render=render)
            sim.run(script.num_frames, until=getattr(module, "stop_when", None))
            full = sim.to_clip()
            slot_of = {int(actor): m for m, actor in enumerate(full.get(keys.CLIP_ACTOR_ID)[0].tolist())}
            risk_ids = [sim.actor_id(obj) for obj in script.risk]
            if any(actor not in slot_of for actor in risk_ids):
                raise Rejected("a scripted risk actor never came within the radius")
            ttc = ego_actor_ttc(full, horizon=thresholds.horizon, step=thresholds.step)
            event = module.annotate(full, script, [slot_of[a] for a in risk_ids], ttc, thresholds)
            if check_labels and scenario_type in COMPLETE_LABEL_TYPES:
                hazard = labelled_only_collision(scenario_type, layout, scene_seed(seed, attempt))
                if hazard is not None:
                    raise Rejected(f"incomplete labels: {hazard}")
        except Rejected as reason:
            reasons.append(f"attempt {attempt}: {reason}")
            continue
        finally:
            if sim is not None:
                sim.close()
        first, last = event.window
        clip = _cut(full, first, last)
        ids = [sim.actor_id(obj) for obj in event.risk_objects]
        interval = None  # in the clip's frame numbers (from 1), clipped to the window
        if event.interval is not None:  # (an obstacle the ego stops at lasts to the clip's end)
            interval = [max(first, event.interval[0]) - first + 1, min(last, event.interval[1]) - first + 1]
        annotation = ClipAnnotation(
            name=clip_name(layout, index, seed),
            scenario_type=scenario_type,
            risk_actor_ids=ids,
            event_interval=interval,
            behavior_window=interval if scenario_type in ("interactive", "obstacle") else None,
            critical_frame=None if event.critical is None else event.critical - first + 1,
            road_family=layout.family,
            layout_id=layout.layout_id,
            seed=seed,
            extra={"attempts": attempt + 1},
        )
        return clip, annotation
    raise GenerationFailed(
        f"no {scenario_type} clip on {layout.layout_id} for seed {seed} after {max_attempts} attempts:\n  "
        + "\n  ".join(reasons)
    )
