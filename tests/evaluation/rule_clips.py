"""Hand-built clips whose TTC-rule scores are worked out by hand (tests of the rules and the data audit).

Every clip has 2 frames. The ego stands at the origin but its recorded speed is 10 m/s, so a rule that
reads frame t sees a constant-velocity TTC of (d - 4) / 10 s to a static 4 m car d m ahead (both boxes
4 m long), rounded up to the TTC's 0.1 s grid. Actor ids are the slots.

- train and val: a collision whose risk actor is at d = 33.7 m (TTC 3.0 s; family "cut_in" in val) and
  a non-interactive clip with a car at d = 43.7 m (TTC 4.0 s).
- test, collision (family "braking_leader"): a parked car at (5, 8) (slot 0, TTC inf) and the risk
  actor (slot 1) at d = 18.7 m (TTC 1.5 s), which the camera detects in the first frame only.
- test, non-interactive: a car at d = 23.7 m (TTC 2.0 s).

On val the TTC rule's best τ is 3.25 s (the risk actor flagged, not the distractor: All-F1 1); on
test alone it would be 1.75 s. At τ = 3.25 s on test: TP 1 (the one perceived risk frame), FP 2 (the
non-interactive car), FN 0, so All-F1 1/2.
"""

from pathlib import Path

import torch

from tests.data.hand_clips import hand_clip, static
from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, save_clip
from torchrl_riskworld.data.generate import write_metadata
from torchrl_riskworld.evaluation.clip_scoring import split_loader

T = 2


def closing(x, vx, T, y=0.0):
    """An actor at (x, y) at frame 0 moving along x at ``vx`` [m/s], in ``hand_clip``'s format."""
    return (
        torch.tensor([[x + vx * 0.05 * t, y] for t in range(T)]),
        torch.tensor([[vx, 0.0]] * T),
        torch.ones(T, dtype=torch.bool),
    )


def spying(data):
    """A split loader of ``data`` that records every split it is asked for: ``(load, read)``."""
    clips, read = split_loader(data), []

    def load(split):
        read.append(split)
        return clips(split)

    return load, read


def with_camera(clip, detected, observed_xy=None):
    """``clip`` with perception keys: ``detected`` [T, M] bool, detected positions (default: the true
    ones)."""
    xy = clip.get(keys.CLIP_ACTOR_XY) if observed_xy is None else observed_xy
    off = ~detected.unsqueeze(-1)
    clip.set(keys.CLIP_ACTOR_DETECTED, detected.clone())
    clip.set(keys.CLIP_ACTOR_OBSERVED_XY, xy.masked_fill(off, 0.0))
    clip.set(keys.CLIP_ACTOR_OBSERVED_VELOCITY, clip.get(keys.CLIP_ACTOR_VELOCITY).masked_fill(off, 0.0))
    return clip


def _clips():
    # (split, type, actors, family, detected)
    camera = torch.tensor([[True, True], [True, False]])
    return [
        ("train", "collision", [static(33.7, 0.0, T)], None, None),
        ("train", "non-interactive", [static(43.7, 0.0, T)], None, None),
        ("val", "collision", [static(33.7, 0.0, T)], "cut_in", None),
        ("val", "non-interactive", [static(43.7, 0.0, T)], None, None),
        ("test", "collision", [static(5.0, 8.0, T), static(18.7, 0.0, T)], "braking_leader", camera),
        ("test", "non-interactive", [static(23.7, 0.0, T)], None, None),
    ]


def rule_dataset(root) -> Path:
    """Write the dataset described above into ``root`` (clips, RiskBench metadata, split.json)."""
    root = Path(root)
    for index, (split, scenario_type, actors, family, detected) in enumerate(_clips()):
        name = f"rule-{index}_00000_s{index}_clear_"
        risky = scenario_type == "collision"
        annotation = ClipAnnotation(
            name=name,
            scenario_type=scenario_type,
            risk_actor_ids=[len(actors) - 1] if risky else [],
            event_interval=[1, 1] if risky else None,
            critical_frame=1 if risky else None,
            road_family="highway",
            layout_id=f"hand-{split}",
            split=split,
            extra={} if family is None else {"family": family},
        )
        clip = hand_clip([0.0] * T, actors)
        save_clip(
            root / "clips" / scenario_type / name,
            clip if detected is None else with_camera(clip, detected),
            annotation,
        )
    write_metadata(root)
    return root
