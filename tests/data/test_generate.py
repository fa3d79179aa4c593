"""The generator end to end on a small set (no rendering except where frames are the point)."""

import json
import shutil

import numpy as np
import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import SPLITS, load_clip, load_frames
from torchrl_riskworld.data.dataset_check import check
from torchrl_riskworld.data.generate import main
from torchrl_riskworld.data.generation import generate, plan, split_of_index
from torchrl_riskworld.data.metadata import annotations
from torchrl_riskworld.data.scenarios.roads import LAYOUT_SPLIT, LAYOUTS, layouts_in, map_split

pytestmark = pytest.mark.slow
PER_TYPE = 5  # clip indices 0, 1 -> test, 2 -> val, 3 -> test_novel, 4 -> train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("generated") / "seed0"
    counts = generate(out, PER_TYPE, seed=0, workers=2, render=False, progress=False)
    assert counts.get("written", 0) + counts.get("failed", 0) == 4 * PER_TYPE
    return out


def _metadata(out):
    return {
        path.relative_to(out).as_posix(): path.read_bytes()
        for folder in ("GT_risk", "GT_critical_point", "behavior")
        for path in sorted((out / folder).glob("*.json"))
    }


def test_every_type_in_every_split(dataset):
    found = {(a.scenario_type, a.split) for a in annotations(dataset)}
    for scenario_type in keys.SCENARIO_TYPES:
        for split in SPLITS:
            assert (scenario_type, split) in found


def test_no_layout_crosses_splits(dataset):
    split = json.loads((dataset / "split.json").read_text())
    for annotation in annotations(dataset):
        assert LAYOUT_SPLIT[annotation.layout_id] == map_split(annotation.split)
        assert annotation.split == split["clips"][annotation.name]
    for family, layouts in LAYOUTS.items():
        splits = {LAYOUT_SPLIT[layout.layout_id] for layout in layouts}
        assert splits == {"train", "val", "test"}, family
    for layout_id, layout_split in split["layouts"].items():
        assert LAYOUT_SPLIT[layout_id] == layout_split


def test_annotations_are_consistent(dataset):
    assert check(dataset) == []
    for annotation in annotations(dataset):
        clip, _ = load_clip(dataset / "clips" / annotation.scenario_type / annotation.name)
        T = clip.batch_size[0]
        if annotation.scenario_type == "non-interactive":
            assert annotation.risk_actor_ids == [] and annotation.critical_frame is None
            continue
        # The risk actor exists at its critical frame (load_clip validated it too) ...
        slot = clip.get(keys.CLIP_ACTOR_ID)[0].tolist().index(annotation.risk_actor_ids[0])
        assert clip.get(keys.CLIP_ACTOR_PRESENT)[annotation.critical_frame - 1, slot]
        a, b = annotation.event_interval
        assert 1 <= a <= annotation.critical_frame <= b <= T
        if annotation.scenario_type == "collision":
            assert a == b and T - a <= 21 and a <= 81  # ~4 s before, ~1 s after the impact
            assert annotation.behavior_window is None
        else:
            assert annotation.behavior_window == annotation.event_interval


def test_metadata_in_riskbench_format(dataset):
    risk = json.loads((dataset / "GT_risk" / "non-interactive.json").read_text())
    assert risk and all(ids == [None] for ids in risk.values())
    collision = json.loads((dataset / "GT_risk" / "collision.json").read_text())
    assert all(len(ids) == 1 and isinstance(ids[0], str) for ids in collision.values())
    behavior = json.loads((dataset / "behavior" / "interactive.json").read_text())
    names = {a.name for a in annotations(dataset) if a.scenario_type == "interactive"}
    rebuilt = {f"{basic}_{variant}" for basic, variants in behavior.items() for variant in variants}
    assert rebuilt == names


def test_same_seed_same_clips_whatever_the_workers_and_interruptions(dataset, tmp_path):
    # An interrupted run: some clips missing, a half-written one left behind, metadata stale.
    again = tmp_path / "again"
    shutil.copytree(dataset, again)
    victims = [
        sorted(folder.iterdir())[0] for folder in sorted((again / "clips").iterdir())
    ]  # one of each type
    for victim in victims:
        shutil.rmtree(victim)
    stale = again / "clips" / "collision" / ".half-written.tmp-1"
    stale.mkdir()
    (again / "GT_risk" / "interactive.json").unlink()
    counts = generate(again, PER_TYPE, seed=0, workers=1, render=False, progress=False)  # 1 worker, not 2
    assert counts["skipped"] == len(list(dataset.glob("clips/*/*"))) - len(victims)
    assert not stale.exists()
    assert _metadata(again) == _metadata(dataset)
    for directory in sorted((dataset / "clips").glob("*/*")):
        ours, annotation = load_clip(directory)
        theirs, other = load_clip(again / directory.relative_to(dataset))
        assert annotation == other and (ours == theirs).all()


def test_another_seed_gives_other_clips(dataset, tmp_path):
    other = tmp_path / "seed1"
    generate(other, 1, seed=1, workers=1, render=False, progress=False, shard=(1, 4))  # one clip is enough
    assert len(annotations(other)) == 1
    ours = {a.name for a in annotations(dataset)}
    assert not ours & {a.name for a in annotations(other)}


def test_check_reports_every_bad_file(dataset, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(dataset, broken)
    clips = sorted((broken / "clips").glob("*/*"))
    (clips[0] / "annotation.json").write_text("{")
    tensor = clips[1] / "actors" / "xy.memmap"
    tensor.write_bytes(tensor.read_bytes()[:7])
    problems = check(broken)
    assert any(str(clips[0]) in p for p in problems) and any("xy.memmap" in p for p in problems)
    assert main(["--check", str(broken)]) == 1
    assert main(["--check", str(dataset)]) == 0


def test_stats(dataset, capsys):
    assert main(["--stats", str(dataset)]) == 0
    card = capsys.readouterr().out
    for scenario_type in keys.SCENARIO_TYPES:
        assert f"| {scenario_type} |" in card
    assert "| split | clips | Range (5m) F1 | Range (5m) FA | Range (10m) F1 | Range (10m) FA |" in card
    assert f"\n| test | {sum(a.split == 'test' for a in annotations(dataset))} |" in card


def test_plan_is_deterministic_and_split_by_index():
    jobs = plan(10, seed=3)
    assert jobs == plan(10, seed=3) and jobs != plan(10, seed=4)
    assert [split_of_index(i) for i in range(10)] == ["test", "test", "val", "test_novel"] + ["train"] * 6
    for job in jobs:
        assert LAYOUT_SPLIT[layouts_in(job.family, job.split)[job.layout_index].layout_id] == map_split(
            job.split
        )


def test_rendered_frames_carry_no_label(tmp_path):
    from torchrl_riskworld.data.scenarios.episode import generate_clip
    from torchrl_riskworld.data.scenarios.simulation import OBSTACLE_COLOUR, VEHICLE_COLOUR

    clip, annotation = generate_clip("collision", LAYOUTS["highway"][0], seed=5, render=True)
    frames = clip.get(keys.CLIP_RGB)
    assert frames.shape[1:] == (256, 256, 3) and frames.dtype == torch.uint8
    assert frames.float().mean() > 20  # not the black frames of SDL_VIDEODRIVER=dummy
    # After the impact every vehicle keeps the one vehicle colour: no red crashed car.
    after = frames[annotation.critical_frame :].reshape(-1, 3).numpy()
    colours = {tuple(c) for c in np.unique(after, axis=0)}
    assert VEHICLE_COLOUR in colours
    assert (255, 100, 100) not in colours  # highway-env's RED
    assert all(not (r > 200 and g < 120 and b < 120) for r, g, b in colours)
    assert OBSTACLE_COLOUR != VEHICLE_COLOUR
    # Boxes of visible actors lie inside the image.
    box = clip.get(keys.CLIP_ACTOR_BOX)[clip.get(keys.CLIP_ACTOR_BOX_VISIBLE)]
    assert (box >= 0).all() and (box <= 256).all() and (box[:, 2] > box[:, 0]).all()
    from torchrl_riskworld.data.clip_format import save_clip

    path = save_clip(tmp_path / "c", clip, annotation)
    assert torch.equal(load_frames(path), frames)


def test_ids_do_not_say_which_actor_is_the_risk_actor(dataset):
    # Ids are random 16-bit numbers drawn at first sight, and slots are sorted by id: neither the
    # smallest id nor the first slot is the risk actor by construction.
    first_slot, smallest = [], []
    for annotation in annotations(dataset):
        if not annotation.risk_actor_ids:
            continue
        clip, _ = load_clip(dataset / "clips" / annotation.scenario_type / annotation.name)
        ids = clip.get(keys.CLIP_ACTOR_ID)[0].tolist()
        assert all(1 <= i < 1 << 16 for i in ids) and len(set(ids)) == len(ids)
        first_slot.append(ids.index(annotation.risk_actor_ids[0]) == 0)
        smallest.append(annotation.risk_actor_ids[0] == min(ids))
    assert len(first_slot) >= 10 and not all(first_slot) and not all(smallest)


def test_clips_carry_the_camera_and_their_family(dataset):
    for annotation in annotations(dataset):
        clip, _ = load_clip(dataset / "clips" / annotation.scenario_type / annotation.name)
        detected = clip.get(keys.CLIP_ACTOR_DETECTED)
        assert not (detected & ~clip.get(keys.CLIP_ACTOR_PRESENT)).any()  # only recorded actors are detected
        assert annotation.extra["family"]
        if annotation.split != "test_novel":
            module = {
                "interactive": "interactive",
                "collision": "collision",
                "obstacle": "obstacle",
                "non-interactive": "non_interactive",
            }[annotation.scenario_type]
            held_out = __import__(
                f"torchrl_riskworld.data.scenarios.{module}", fromlist=["HELD_OUT"]
            ).HELD_OUT
            assert annotation.extra["family"] not in held_out


def test_anticipation_labels_change_the_windows_only():
    from torchrl_riskworld.data.scenarios.episode import generate_clip

    layout = layouts_in("intersection", "train")[0]
    clip, reaction = generate_clip("interactive", layout, seed=5, render=False)
    early_clip, early = generate_clip("interactive", layout, seed=5, render=False, lead=40)
    assert all(torch.equal(clip.get(k), early_clip.get(k)) for k in clip.keys(True, True))  # the same scene
    assert early.extra["reaction"] == reaction.behavior_window == reaction.extra["reaction"]
    a, b = early.behavior_window
    assert (
        b == reaction.behavior_window[1]
        and reaction.behavior_window[0] - 40 <= a <= reaction.behavior_window[0]
    )
    assert early.critical_frame == reaction.critical_frame


def test_lead_is_validated_and_recorded(tmp_path):
    for bad in ("nan", "-1", "11"):
        with pytest.raises(ValueError, match=r"--lead must be in \[0, 10\] seconds"):
            main(["--out", str(tmp_path / "x"), "--lead", bad])
    generate(tmp_path / "d", 1, seed=0, workers=1, render=False, progress=False, shard=(2, 4), lead=20)
    assert json.loads((tmp_path / "d" / "manifest.json").read_text())["lead"] == 20
