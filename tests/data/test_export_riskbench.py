"""Export to RiskBench's layout and read it back with the project's RiskBench loader: the round trip."""

import json
import math

import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import REQUIRED_CLIP_KEYS, ClipAnnotation, clip_from_rows, save_clip
from torchrl_riskworld.data.export_riskbench import (
    MANIFEST_FILE,
    carla_box_corners,
    ego_id_for,
    export_riskbench,
    heading_to_carla_yaw,
    main,
    world_to_carla_xy,
)
from torchrl_riskworld.data.metadata import write_metadata
from torchrl_riskworld.data.riskbench import (
    carla_to_world_xy,
    carla_yaw_to_heading,
    iter_riskbench,
    load_riskbench_scenario,
)

CAR, TRUCK, PEDESTRIAN, OBSTACLE, MOTORCYCLE = (
    keys.OBJECT_CATEGORIES.index(n) for n in ("car", "truck", "pedestrian", "obstacle", "motorcycle")
)
T = 12
DT = 0.05
EGO_KEYS = [key for key in REQUIRED_CLIP_KEYS if key[0] == keys.EGO_TRACK or key == keys.CLIP_FRAME]


# --- clips built in code ---------------------------------------------------------------------------


def actor(actor_id, category, xy, heading, velocity, size, frames=range(T)):
    """One actor: constant velocity from ``xy`` at frame index 0, present in ``frames``."""
    return dict(
        id=actor_id, category=category, xy=xy, heading=heading, velocity=velocity, size=size, frames=frames
    )


def build_clip(actors, *, boxes="visible", perception=False, heading0=0.3):
    """A clip of T frames; ``boxes``: "visible" (a box wherever present), "float" (fractional ones) or
    None."""
    t = torch.arange(T, dtype=torch.float32)
    heading = heading0 + 0.04 * t
    ego = torch.stack(
        [
            10.0 + 0.6 * t,
            2.0 + 0.3 * torch.sin(t / 5),
            heading,
            12.0 + 0.1 * t,
            0.5 - 0.1 * t,
            0.05 + 0.01 * t,
            torch.full((T,), 4.6),
            torch.full((T,), 1.9),
        ],
        -1,
    )
    M = len(actors)
    present = torch.zeros(T, M, dtype=torch.bool)
    rows = torch.zeros(T, M, 8)
    for m, a in enumerate(actors):
        for f in a["frames"]:
            x = a["xy"][0] + a["velocity"][0] * DT * f
            y = a["xy"][1] + a["velocity"][1] * DT * f
            rows[f, m] = torch.tensor([x, y, a["heading"], *a["velocity"], *a["size"], a["category"]])
            present[f, m] = True
    box = torch.zeros(T, M, 4)
    visible = torch.zeros(T, M, dtype=torch.bool)
    if boxes is not None:
        corner = torch.arange(T * M, dtype=torch.float32).view(T, M, 1) + (0.25 if boxes == "float" else 0.0)
        box = torch.cat([corner, corner + 3, corner + 10, corner + 7], -1) * present.unsqueeze(-1)
        visible = present.clone()
    ids = torch.tensor([a["id"] for a in actors])
    td = clip_from_rows(torch.arange(1, T + 1), ego, ids, present, rows, box, visible)
    if perception:  # a front camera: every other frame misses the last actor; noisy observations
        detected = present.clone()
        detected[::2, -1] = False
        noise = torch.Generator().manual_seed(0)
        td.set(keys.CLIP_ACTOR_DETECTED, detected)
        td.set(
            keys.CLIP_ACTOR_OBSERVED_XY,
            (rows[..., 0:2] + torch.randn(T, M, 2, generator=noise)) * detected[..., None],
        )
        td.set(keys.CLIP_ACTOR_OBSERVED_VELOCITY, rows[..., 3:5] * detected[..., None])
    return td


def annotation(name, scenario_type, risk, window, split, family="highway"):
    """As the generator annotates: the event is the behaviour window (interactive, obstacle) or the impact."""
    layout = name.split("_")[0]
    if scenario_type == "non-interactive":
        return ClipAnnotation(
            name=name, scenario_type=scenario_type, road_family=family, layout_id=layout, split=split, seed=1
        )
    windowed = scenario_type in ("interactive", "obstacle")
    return ClipAnnotation(
        name=name,
        scenario_type=scenario_type,
        risk_actor_ids=risk,
        event_interval=list(window),
        behavior_window=list(window) if windowed else None,
        critical_frame=window[1] if scenario_type == "obstacle" else window[0],
        road_family=family,
        layout_id=layout,
        split=split,
        seed=2,
        extra={"attempts": 1},
    )


def clips():
    """The four scenario types: an actor entering and leaving mid-clip, obstacles, pedestrians, perception."""
    interactive = build_clip(
        [
            actor(7, CAR, (30.0, 5.5), 3.1, (-6.0, -0.5), (4.5, 1.9)),  # the risk car, heading near π
            actor(
                3, TRUCK, (50.0, -3.0), -0.1, (9.0, 0.0), (11.0, 2.5), frames=range(3, 9)
            ),  # appears, disappears
            actor(65535, PEDESTRIAN, (25.0, 8.0), 2.0, (-0.6, 1.2), (0.6, 0.6)),
            actor(
                12, CAR, (5.0, -4.0), -3.0, (0.0, 0.0), (4.8, 2.0), frames=range(0, 5)
            ),  # parked, leaves the radius
        ]
    )
    collision = build_clip(
        [
            actor(5, CAR, (20.0, 2.0), 0.3, (3.0, 1.0), (4.2, 1.8)),
            actor(9, CAR, (-10.0, 2.0), 0.25, (14.0, 0.5), (4.4, 1.8), frames=range(2, T)),
        ],
        boxes="float",
        heading0=-2.8,
    )
    obstacle = build_clip(
        [
            # enters the radius
            actor(40, OBSTACLE, (60.0, 2.0), 0.5, (0.0, 0.0), (1.5, 1.2), frames=range(4, T)),
            actor(41, OBSTACLE, (62.0, 3.0), -1.2, (0.0, 0.0), (0.5, 0.5)),
            actor(2, CAR, (40.0, -1.0), 0.2, (10.0, 0.0), (4.5, 1.9)),
        ],
        boxes=None,
    )  # --no-render: no box at all
    non_interactive = build_clip(
        [
            actor(1, CAR, (35.0, 2.0), 0.3, (11.0, 3.0), (4.5, 1.9)),
            actor(2, PEDESTRIAN, (15.0, -6.0), 1.6, (0.0, 1.4), (0.6, 0.6), frames=range(1, 10)),
            actor(3, CAR, (45.0, 5.0), 0.35, (12.0, 3.0), (4.5, 1.9)),
            actor(4, MOTORCYCLE, (30.0, -2.0), 0.1, (13.0, 0.0), (2.2, 0.9)),  # a two-wheeler: its base_type
        ],
        perception=True,
    )
    return [
        (interactive, annotation("highway-lanes3_00000_s11_clear_", "interactive", [7], (4, 8), "test")),
        (collision, annotation("merge-a1_00001_s12_clear_", "collision", [5], (7, 7), "train", "merge")),
        (obstacle, annotation("highway-lanes2_00002_s13_clear_", "obstacle", [40, 41], (5, 11), "val")),
        (
            non_interactive,
            annotation("merge-a2_00003_s14_clear_", "non-interactive", [], None, "test", "merge"),
        ),
    ]


@pytest.fixture
def dataset(tmp_path):
    data = tmp_path / "data"
    for td, ann in clips():
        save_clip(data / "clips" / ann.scenario_type / ann.name, td, ann)
    write_metadata(data)
    return data


# --- what the loader gives back --------------------------------------------------------------------


def expected_listed(td):
    """The actors bbox.json lists: detected, else with a visible box, else (no box at all) present."""
    if keys.CLIP_ACTOR_DETECTED in td.keys(include_nested=True):
        return td.get(keys.CLIP_ACTOR_DETECTED)
    visible = td.get(keys.CLIP_ACTOR_BOX_VISIBLE)
    return visible if visible.any() else td.get(keys.CLIP_ACTOR_PRESENT)


def assert_round_trip(td, ann, loaded, loaded_ann):
    ids = td.get(keys.CLIP_ACTOR_ID)[0].tolist()
    loaded_ids = loaded.get(keys.CLIP_ACTOR_ID)[0].tolist()
    assert sorted(loaded_ids) == sorted(ids)
    order = [loaded_ids.index(i) for i in ids]  # the loader orders vehicles, pedestrians, obstacles by id
    listed = expected_listed(td)
    for key in REQUIRED_CLIP_KEYS:
        original, back = td.get(key), loaded.get(key)
        if key not in EGO_KEYS:
            back = back[:, order]
        assert back.dtype == original.dtype and back.shape == original.shape, key
        if key in (keys.CLIP_EGO_HEADING, keys.CLIP_ACTOR_HEADING):
            back = original + torch.remainder(back - original + math.pi, 2 * math.pi) - math.pi  # modulo 2π
        if key == keys.CLIP_ACTOR_BOX_VISIBLE:
            original = listed
        if key == keys.CLIP_ACTOR_BOX:
            original = original * (listed & td.get(keys.CLIP_ACTOR_BOX_VISIBLE)).unsqueeze(-1)
        if (
            key == keys.CLIP_ACTOR_CATEGORY
        ):  # where absent, the loader repeats the actor's category (clips hold 0)
            back = torch.where(td.get(keys.CLIP_ACTOR_PRESENT), back, original)
        if original.is_floating_point():
            torch.testing.assert_close(
                back, original, atol=1e-5, rtol=0, msg=lambda m, key=key: f"{key}: {m}"
            )
        else:
            assert torch.equal(back, original), key
    for name in (
        "name",
        "scenario_type",
        "risk_actor_ids",
        "event_interval",
        "behavior_window",
        "critical_frame",
        "fps",
        "layout_id",
    ):
        assert getattr(loaded_ann, name) == getattr(ann, name), name
    assert (loaded_ann.source, loaded_ann.road_family) == ("riskbench", "carla")


def test_round_trip_every_type(dataset, tmp_path):
    out = tmp_path / "riskbench"
    summary = export_riskbench(dataset, out, progress=False)
    assert len(summary.written) == 4 and summary.per_type == {t: 1 for t in keys.SCENARIO_TYPES}
    loaded = {ann.name: (td, ann) for td, ann in iter_riskbench(out, out)}
    assert len(loaded) == 4
    for td, ann in clips():
        assert_round_trip(td, ann, *loaded[ann.name])
    manifest = json.loads((out / MANIFEST_FILE).read_text())
    assert manifest["split_of"] == {ann.name: ann.split for _, ann in clips()}
    assert "lookalike" not in manifest  # only an export of look-alike clips records decisions


def test_an_export_of_lookalike_clips_records_their_decisions(tmp_path):
    from tests.evaluation.lookalike_clips import CUE_END_FRAME, DECISION_FRAME, lookalike_dataset

    data = lookalike_dataset(tmp_path / "data", per_split=1, recorded=True)
    out = tmp_path / "riskbench"
    export_riskbench(data, out, splits=["test"], progress=False)
    decisions = json.loads((out / MANIFEST_FILE).read_text())["lookalike"]
    assert len(decisions) == 2
    branches = {entry["branch"]: entry for entry in decisions.values()}
    assert set(branches) == {"risky", "negative"}
    for entry in branches.values():
        assert (entry["decision_frame"], entry["cue_end_frame"]) == (DECISION_FRAME, CUE_END_FRAME)
        assert entry["family"] == "drift_or_correct" and entry["decision_actor"] == 0
    assert "reaction" in branches["risky"] and "reaction" not in branches["negative"]
    # The twins name each other, so a RiskBench user can compare them before t_d.
    assert {name: entry["pair"] for name, entry in decisions.items()} == dict(
        zip(decisions, reversed(decisions), strict=True)
    )


def test_layout_and_files(dataset, tmp_path):
    out = tmp_path / "riskbench"
    export_riskbench(dataset, out, progress=False)
    scenario = out / "collision" / "merge-a1_00001" / "variant_scenario" / "s12_clear_"
    assert sorted(p.name for p in scenario.iterdir()) == [
        "actor_attribute.json",
        "actors_data",
        "bbox.json",
        "collision_frame.json",
        "ego_data",
    ]
    assert sorted(p.name for p in (scenario / "ego_data").iterdir())[0] == "00000001.json"
    assert json.loads((scenario / "collision_frame.json").read_text()) == {
        "frame": 7,
        "id": 5,
        "type": "vehicle.riskworld.car",
    }
    attributes = json.loads((scenario / "actor_attribute.json").read_text())
    assert (
        attributes["ego_id"] == 0
        and attributes["interactor_id"] == 5
        and set(attributes["vehicle"]) == {"0", "5", "9"}
    )
    frame = json.loads((scenario / "actors_data" / "00000001.json").read_text())
    assert frame["vehicles_ids"] == [0, 5] and "9" not in frame  # actor 9 joins at frame 3
    # the metadata is the generator's, byte for byte in content
    for folder in ("GT_risk", "GT_critical_point", "behavior"):
        for path in (dataset / folder).glob("*.json"):
            assert json.loads((out / folder / path.name).read_text()) == json.loads(path.read_text())
    obstacle = out / "obstacle" / "highway-lanes2_00002" / "variant_scenario" / "s13_clear_"
    assert set(json.loads((obstacle / "obstacle_info.json").read_text())) == {"40", "41"}
    # --no-render: every present actor is listed, with a zero box
    boxes = json.loads((obstacle / "bbox.json").read_text())
    assert boxes["00000001"] == {"2": [0, 0, 0, 0], "41": [0, 0, 0, 0]} and len(boxes) == T


def test_perception_maps_to_bbox(dataset, tmp_path):
    # bbox.json lists the detected actors; the observed positions and velocities do not survive.
    out = tmp_path / "riskbench"
    export_riskbench(dataset, out, progress=False)
    td, ann = clips()[3]
    back, _ = load_riskbench_scenario(
        out / "non-interactive" / "merge-a2_00003" / "variant_scenario" / "s14_clear_", "non-interactive", out
    )
    order = [
        back.get(keys.CLIP_ACTOR_ID)[0].tolist().index(i) for i in td.get(keys.CLIP_ACTOR_ID)[0].tolist()
    ]
    assert torch.equal(back.get(keys.CLIP_ACTOR_BOX_VISIBLE)[:, order], td.get(keys.CLIP_ACTOR_DETECTED))
    assert keys.CLIP_ACTOR_DETECTED not in back.keys(include_nested=True)


def test_split_filter(dataset, tmp_path):
    out = tmp_path / "riskbench"
    summary = export_riskbench(dataset, out, splits=["test"], progress=False)
    assert summary.per_type == {"interactive": 1, "non-interactive": 1}
    assert sorted(ann.name for _, ann in iter_riskbench(out, out)) == [
        "highway-lanes3_00000_s11_clear_",
        "merge-a2_00003_s14_clear_",
    ]
    assert json.loads((out / "GT_risk" / "collision.json").read_text()) == {}


def test_conversions_invert_the_loader():
    for x, y in ((3.0, -4.0), (-1.5, 2.25)):
        assert carla_to_world_xy(*world_to_carla_xy(x, y)) == (x, y)
    for heading in (0.0, 1.0, -2.5, math.pi - 1e-6, -math.pi):
        back = carla_yaw_to_heading(heading_to_carla_yaw(heading))
        assert math.remainder(back - heading, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    corners = carla_box_corners(1.0, 2.0, 0.7, 4.0, 2.0)
    length = math.dist(corners["cord_4"][:2], corners["cord_0"][:2])
    width = math.dist(corners["cord_2"][:2], corners["cord_0"][:2])
    assert (length, width) == (pytest.approx(4.0), pytest.approx(2.0))
    assert ego_id_for([0, 1, 65538]) == 3


def test_moving_obstacle_and_absent_actor_warn(tmp_path):
    td = build_clip(
        [
            actor(1, OBSTACLE, (20.0, 0.0), 0.0, (1.0, 0.0), (1.0, 1.0)),
            actor(2, CAR, (30.0, 0.0), 0.0, (5.0, 0.0), (4.5, 1.9), frames=[]),
        ]
    )
    ann = annotation("highway-x_00000_s1_clear_", "obstacle", [1], (2, 5), "train")
    save_clip(tmp_path / "data" / "clips" / "obstacle" / ann.name, td, ann)
    write_metadata(tmp_path / "data")
    with pytest.warns(UserWarning) as record:
        export_riskbench(tmp_path / "data", tmp_path / "out", progress=False)
    messages = " ".join(str(w.message) for w in record)
    assert "obstacle 1 moves" in messages and "actor 2 is never present" in messages
    back, _ = next(iter_riskbench(tmp_path / "out", tmp_path / "out"))
    assert back.get(keys.CLIP_ACTOR_ID)[0].tolist() == [1]
    assert (
        back.get(keys.CLIP_ACTOR_XY)[:, 0] == torch.tensor([20.0, 0.0])
    ).all()  # static, at its first pose


# --- the command line ------------------------------------------------------------------------------


def test_cli(dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--data", str(dataset), "--out", str(out), "--split", "val", "train", "--no-progress"]) == 0
    assert "2 scenario(s) written (1 collision, 1 obstacle)" in capsys.readouterr().out
    assert main(["--data", str(dataset), "--out", str(out), "--no-progress"]) == 2  # not empty
    assert "not empty" in capsys.readouterr().err
    (out / "notes.txt").write_text("kept")
    assert main(["--data", str(dataset), "--out", str(out), "--force", "--no-progress"]) == 0
    assert len(list(iter_riskbench(out, out))) == 4 and (out / "notes.txt").read_text() == "kept"
    capsys.readouterr()


@pytest.mark.parametrize("problem", ["missing", "not_a_dataset", "no_metadata", "same_dir", "inside_clips"])
def test_cli_input_errors_are_one_line(dataset, tmp_path, capsys, problem):
    data, out = {
        "missing": (tmp_path / "nowhere", tmp_path / "out"),
        "not_a_dataset": (tmp_path, tmp_path / "out"),
        "same_dir": (dataset, dataset),
        "inside_clips": (dataset, dataset / "clips"),  # OUT/{type} would be the dataset's own clip folders
        "no_metadata": (dataset, tmp_path / "out"),
    }[problem]
    if problem == "no_metadata":
        (dataset / "GT_risk" / "obstacle.json").unlink()
    assert main(["--data", str(data), "--out", str(out), "--force", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "error:" in err
    assert not (tmp_path / "out").exists() and len(list((dataset / "clips").glob("*/*"))) == 4


def test_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert "--force" in text and "variant_scenario" in text and "--split" in text


@pytest.mark.slow
def test_generated_clip_round_trip(tmp_path):
    # A real generated obstacle clip: its obstacles enter the 50 m radius mid-clip.
    pytest.importorskip("highway_env")
    from torchrl_riskworld.data.scenarios.episode import generate_clip
    from torchrl_riskworld.data.scenarios.roads import layouts_in

    td, ann = generate_clip("obstacle", layouts_in("highway", "train")[0], 3, index=0, render=False)
    ann.split = "train"
    obstacle = (td.get(keys.CLIP_ACTOR_CATEGORY) == OBSTACLE) & td.get(keys.CLIP_ACTOR_PRESENT)
    assert obstacle.any() and not td.get(keys.CLIP_ACTOR_PRESENT)[:, obstacle.any(0)].all()
    save_clip(tmp_path / "data" / "clips" / "obstacle" / ann.name, td, ann)
    write_metadata(tmp_path / "data")
    export_riskbench(tmp_path / "data", tmp_path / "out", progress=False)
    ((back, back_ann),) = iter_riskbench(tmp_path / "out", tmp_path / "out")
    assert_round_trip(td, ann, back, back_ann)
