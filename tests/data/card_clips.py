"""A four-clip dataset whose Range (5m)/(10m) scores are worked out by hand (tests of the dataset card).

Every clip has 4 frames with the ego standing at the origin; ids are the actor slots (0, 1, ...).

- test, interactive: the risk actor 0 at 3 m, positive in its behaviour window [1, 2]; a distractor
  at 8 m. Both rules flag actor 0 in every frame: TP 2 (frames 1-2), FP 2 (frames 3-4).
- test, collision: the risk actor 0 at 7 m, positive over the whole clip. Range (5m): FN 4;
  Range (10m): TP 4.
- test, non-interactive: one actor at 7 m. Range (5m) never flags (FA 0); Range (10m) flags it in
  every frame (FP 4, FA 1).
- train, collision: the risk actor at 3 m: TP 4 for both rules (F1 1, no FA: no non-interactive clip).

Test split, all types pooled: Range (5m) TP 2, FP 2, FN 4, so P 1/2, R 1/3, F1 2/5; Range (10m)
TP 6, FP 6, FN 0, so P 1/2, R 1, F1 2/3. No clip is in val.
"""

from pathlib import Path

from tests.data.hand_clips import hand_clip, static
from torchrl_riskworld.data.clip_format import ClipAnnotation, save_clip
from torchrl_riskworld.data.metadata import write_metadata

T = 4
EXPECTED = {
    "test": {"clips": 3, "range5": {"f1": 2 / 5, "fa": 0.0}, "range10": {"f1": 2 / 3, "fa": 1.0}},
    "train": {"clips": 1, "range5": {"f1": 1.0, "fa": None}, "range10": {"f1": 1.0, "fa": None}},
}


def range_card_dataset(root) -> Path:
    """Write the dataset described above into ``root`` (clips, RiskBench metadata, split.json)."""
    root = Path(root)
    ego = [0.0] * T
    clips = [
        ("test", "interactive", [static(3.0, 0.0, T), static(8.0, 0.0, T)], [1, 2], 1),
        ("test", "collision", [static(7.0, 0.0, T)], [2, 2], 2),
        ("test", "non-interactive", [static(7.0, 0.0, T)], None, None),
        ("train", "collision", [static(3.0, 0.0, T)], [2, 2], 2),
    ]
    for index, (split, scenario_type, actors, interval, critical) in enumerate(clips):
        name = f"card-{index}_00000_s{index}_clear_"
        annotation = ClipAnnotation(
            name=name,
            scenario_type=scenario_type,
            risk_actor_ids=[] if interval is None else [0],
            event_interval=interval,
            critical_frame=critical,
            road_family="highway",
            layout_id=f"hand-{split}",
            behavior_window=interval if scenario_type == "interactive" else None,
            split=split,
        )
        save_clip(root / "clips" / scenario_type / name, hand_clip(ego, actors), annotation)
    write_metadata(root)
    return root
