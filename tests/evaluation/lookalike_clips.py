"""Hand-built look-alike clips whose branches are identical up to t_d and part after it.

Every clip has :data:`T` frames and t_d at frame :data:`DECISION_FRAME` (row :data:`DECISION_ROW`). The ego
stands at the origin (recorded speed 10 m/s). The decision actor sits in slot ``slot`` of 3: up to t_d it
is 20 m ahead and drifts towards the ego's lane at :data:`DRIFT` m/s from y = 4.5 m, both branches alike;
from t_d it keeps drifting (risky: it reaches the ego's lane) or drifts back at ``speed`` m/s (negative).
The other two actors are parked on the road side, at positions that depend on ``seed`` only. Actor ids
are the slots.
"""

import itertools
from pathlib import Path

import torch

from tests.data.hand_clips import hand_clip, static
from torchrl_riskworld.data.clip_format import ClipAnnotation, save_clip
from torchrl_riskworld.data.generate import write_metadata

T = 60
DECISION_ROW = 30
DECISION_FRAME = DECISION_ROW + 1  # clip frame numbers start at 1
REACTION_FRAME = DECISION_FRAME + 10  # the ego reacts half a second after t_d
CUE_END_FRAME = DECISION_FRAME + 20  # the cue is complete a second after t_d (recorded sets only)
DRIFT = 0.4  # [m/s], towards the ego's lane
DT = 0.05
FAMILY = "drift_or_correct"


def lateral_track(branch: str, speed: float) -> torch.Tensor:
    """The decision actor's y [m] per frame: the shared drift up to t_d, then the branch's."""
    t = torch.arange(T, dtype=torch.float32)
    shared = 4.5 - DRIFT * DT * t.clamp_max(DECISION_ROW)
    after = (t - DECISION_ROW).clamp_min(0) * DT
    return shared - after * speed if branch == "risky" else shared + after * speed


def lookalike_clip(branch: str, *, slot: int = 0, speed: float = 1.0, seed: int = 0):
    """A look-alike clip of ``branch`` ("risky" or "negative"), its decision actor in ``slot``."""
    y = lateral_track(branch, speed)
    velocity_y = torch.diff(y, prepend=y[:1]) / DT
    actor = (
        torch.stack((torch.full((T,), 20.0), y), -1),
        torch.stack((torch.zeros(T), velocity_y), -1),
        torch.ones(T, dtype=torch.bool),
    )
    generator = torch.Generator().manual_seed(seed)
    parked = [
        static(float(x), float(side), T)
        for x, side in zip((torch.rand(2, generator=generator) * 30 + 5).tolist(), (-8.0, 9.0), strict=True)
    ]
    actors = parked[:slot] + [actor] + parked[slot:]
    return hand_clip([0.0] * T, actors)


def lookalike_annotation(
    branch: str,
    *,
    slot: int = 0,
    split: str = "test",
    name: str = "clip",
    family: str = FAMILY,
    recorded: bool = False,
):
    """The clip's annotation: a risky clip is ``interactive`` with its window from t_d (the ego reacting at
    :data:`REACTION_FRAME`), a negative one ``non-interactive`` naming no actor. ``recorded``: it records
    the decision actor and the cue's end, as generated sets do."""
    risky = branch == "risky"
    window = [DECISION_FRAME, T] if risky else None
    return ClipAnnotation(
        name=name,
        scenario_type="interactive" if risky else "non-interactive",
        risk_actor_ids=[slot] if risky else [],
        event_interval=window,
        behavior_window=window,
        critical_frame=T if risky else None,
        road_family="highway",
        layout_id=f"hand-{split}",
        split=split,
        extra={
            "family": family,
            "branch": branch,
            "decision_frame": DECISION_FRAME,
            "benchmark": "lookalike",
            **({"reaction": [REACTION_FRAME, T]} if risky else {}),
            **({"decision_actor": slot, "cue_end_frame": CUE_END_FRAME} if recorded else {}),
        },
    )


BRANCHES = ("risky", "negative")


def lookalike_clips(
    split: str,
    count: int,
    *,
    first_seed: int = 0,
    slots=(0, 1, 2),
    family: str = FAMILY,
    recorded: bool = False,
):
    """``count`` risky and ``count`` negative ``(clip, annotation)`` pairs of ``split``, with varied branch
    speeds, decision-actor slots and parked actors; each index's two are twins, identical before t_d
    (``recorded``: their annotations name each other in ``extra["pair"]``, as a generated set's do)."""
    out = []
    for i in range(count):
        seed = first_seed + i
        slot, speed = slots[i % len(slots)], 0.5 + (i % 5) * 0.25
        names = {branch: f"hand-{split}-{family}-{branch}-{i}_00000_s{seed}_clear_" for branch in BRANCHES}
        for branch, name in names.items():
            annotation = lookalike_annotation(
                branch, slot=slot, split=split, name=name, family=family, recorded=recorded
            )
            if recorded:  # a generated set's twins: one scene's two branches
                (annotation.extra["pair"],) = (other for b, other in names.items() if b != branch)
            out.append((lookalike_clip(branch, slot=slot, speed=speed, seed=seed), annotation))
    return out


def lookalike_dataset(root, per_split: int = 3, families=(FAMILY,), recorded: bool = False) -> Path:
    """A dataset of :func:`lookalike_clips` of each family in train, val and test, with RiskBench's
    metadata."""
    root = Path(root)
    for offset, (split, family) in enumerate(itertools.product(("train", "val", "test"), families)):
        pairs = lookalike_clips(split, per_split, first_seed=100 * offset, family=family, recorded=recorded)
        for clip, annotation in pairs:
            save_clip(root / "clips" / annotation.scenario_type / annotation.name, clip, annotation)
    write_metadata(root)
    return root
