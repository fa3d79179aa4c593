"""The RiskBench loader, on a tiny hand-built copy of the real layout and on the real sample scenario."""

import json
import math
from pathlib import Path

import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import REQUIRED_CLIP_KEYS, CorruptClipError, load_clip, validate_clip
from torchrl_riskworld.data.riskbench import (
    MissingMetadataError,
    RiskBenchMetadata,
    carla_yaw_to_heading,
    convert_riskbench,
    iter_riskbench,
    list_riskbench_scenarios,
    load_riskbench_scenario,
    riskbench_split,
    split_scenario_key,
)

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "riskbench"
CAR, TRUCK, PEDESTRIAN, OBSTACLE, MOTORCYCLE, BICYCLE = (
    keys.OBJECT_CATEGORIES.index(n)
    for n in ("car", "truck", "pedestrian", "obstacle", "motorcycle", "bicycle")
)

EGO = 100
CAR_ID = 65536 + 1234  # ≥ 65536: GT_risk and bbox.json name it 1234 (RiskBench compares ids modulo 65536)
TRUCK_ID = 300
WALKER_ID = 65536 + 4465
LIGHT_ID = 500
PROP_ID = 600  # a static prop in a non-obstacle scenario
CONE_A, CONE_B = 65536 + 64, 65536 + 68

INTERACTIVE = ("interactive", "10_t1-1_1_f_sl", "ClearNoon_low_")  # map 10 → test
COLLISION = ("collision", "3_c-1_0_r", "HardRainNoon_mid_")  # map 3 → train
OBSTACLE_S = ("obstacle", "5_o-1_0_sl", "ClearSunset_low_")  # map 5 → val
NON_INTERACTIVE = ("non-interactive", "A1_n-1_0_f", "WetNoon_high_")  # map A1 → train


# --- a tiny RiskBench copy, written with CARLA's conventions (y right, yaw clockwise [deg]) --------


def corners(x, y, yaw_deg, length, width):
    """CARLA's cord_bounding_box: cord_0 → cord_4 along the box x, cord_0 → cord_2 along its y."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    out = {}
    for i, (lx, ly, lz) in enumerate(
        (sx * length / 2, sy * width / 2, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (0.0, 1.5)
    ):
        out[f"cord_{i}"] = [x + c * lx - s * ly, y + s * lx + c * ly, lz]
    return out


def vec(x=0.0, y=0.0, z=0.0):
    return {"x": x, "y": y, "z": z}


def vehicle(x, y, yaw, vx=0.0, vy=0.0, ax=0.0, ay=0.0, wz=0.0, length=4.0, width=2.0):
    return {
        "location": vec(x, y),
        "rotation": {"pitch": 0.0, "yaw": yaw, "roll": 0.0},
        "distance": 1.0,
        "acceleration": vec(ax, ay),
        "velocity": vec(vx, vy),
        "speed": math.hypot(vx, vy),
        "angular_velocity": vec(z=wz),
        "control": {"throttle": 0.5, "steer": 0.0, "brake": 0.0},
        "cord_bounding_box": corners(x, y, yaw, length, width),
        "type": "vehicle",
    }


def walker(x, y, dx, dy, speed):
    n = math.hypot(dx, dy)
    return {
        "location": vec(x, y, 1.0),
        "distance": 1.0,
        "acceleration": vec(),
        "velocity": vec(speed * dx / n, speed * dy / n),
        "angular_velocity": vec(),
        "control": {"direction": vec(dx / n, dy / n), "speed": speed, "jump": False},
        "cord_bounding_box": corners(x, y, math.degrees(math.atan2(dy, dx)), 0.4, 0.4),
        "type": "pedestrian",
    }


def attribute(length, width):
    return {
        "type_id": "x",
        "semantic_tags": [],
        "attributes": {},
        "bounding_box": {"extent": vec(length / 2, width / 2, 1.0), "location": vec()},
    }


def write(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value))


def write_scenario(root, kind, basic, variant, frames, attributes, bbox, *, extra_files=None):
    """frames: {frame: (ego record, {id: record})}."""
    d = root / kind / basic / "variant_scenario" / variant
    for frame, (ego, actors) in frames.items():
        write(d / "ego_data" / f"{frame:08d}.json", {**ego, "compass": 0.0})
        ids = {"vehicles_ids": [], "pedestrian_ids": [], "traffic_light_ids": [], "obstacle_ids": []}
        for actor_id, record in actors.items():
            ids[
                {
                    "vehicle": "vehicles_ids",
                    "pedestrian": "pedestrian_ids",
                    "traffic_light": "traffic_light_ids",
                    "obstacle": "obstacle_ids",
                }[record["type"]]
            ].append(actor_id)
        write(d / "actors_data" / f"{frame:08d}.json", {**{str(k): v for k, v in actors.items()}, **ids})
    write(d / "actor_attribute.json", attributes)
    write(d / "bbox.json", bbox)
    for name, value in (extra_files or {}).items():
        write(d / name, value)
    return d


def ego_at(frame, yaw=0.0):
    # The ego drives along +x_carla at 10 m/s, accelerating at 1 m/s² (plus a lateral 0.5), turning 10 deg/s.
    x = 0.5 * (frame - 1)
    return vehicle(x, 0.0, yaw, vx=10.0, ax=1.0, ay=0.5, wz=10.0, length=4.8, width=2.1)


LIGHT = {"state": 0, "location": vec(5, 5), "distance": 7.0, "type": "traffic_light"}


def make_riskbench(base: Path) -> tuple[Path, Path]:
    root, meta = base / "RiskBench", base / "metadata"
    # Interactive: the risk car drives at CARLA yaw 90° along +y_carla; a truck joins at frame 3; a walker.
    frames = {}
    for f in (1, 2, 3, 4):
        actors = {
            EGO: ego_at(f),
            CAR_ID: vehicle(10.0, 5.0 + 0.4 * (f - 1), 90.0, vy=8.0),
            WALKER_ID: walker(20.0, -3.0, 1.0, 1.0, 1.5),
            LIGHT_ID: LIGHT,
        }
        if f >= 3:
            actors[TRUCK_ID] = vehicle(30.0, 3.5, 180.0, vx=-5.0, length=8.0, width=2.5)
        frames[f] = (ego_at(f), actors)
    d = write_scenario(
        root,
        *INTERACTIVE,
        frames,
        {
            "vehicle": {
                str(EGO): attribute(4.8, 2.1),
                str(CAR_ID): attribute(4.0, 2.0),
                str(TRUCK_ID): attribute(8.0, 2.5),
            },
            "pedestrian": {str(WALKER_ID): attribute(0.4, 0.4)},
            "traffic_light": {str(LIGHT_ID): {}},
            "obstacle": {
                str(PROP_ID): {**attribute(1.0, 0.5), "location": vec(40.0, 2.0), "rotation": {"yaw": 90.0}}
            },
            "ego_id": EGO,
            "interactor_id": CAR_ID,
        },
        {
            "00000001": {"1234": [10, 20, 30, 40], "4465": [50, 60, 55, 80], "9999": [0, 0, 5, 5]},
            "00000002": {"1234": [11, 21, 31, 41]},
            "00000004": {str(TRUCK_ID): [100, 100, 140, 120], str(EGO): [0, 200, 639, 255]},
            "00000079": {"1234": [1, 1, 2, 2]},
        },
    )
    write(d / "ego_data" / "00000005.json", ego_at(5))  # no actors_data for it: not a clip frame

    # Collision: frames 10..12, impact at 12 with car 77.
    frames = {
        f: (ego_at(f), {EGO: ego_at(f), 77: vehicle(8.0 - (f - 10), 0.0, 0.0, vx=2.0)}) for f in (10, 11, 12)
    }
    write_scenario(
        root,
        *COLLISION,
        frames,
        {
            "vehicle": {str(EGO): attribute(4.8, 2.1), "77": attribute(4.0, 2.0)},
            "ego_id": EGO,
            "interactor_id": 77,
        },
        {"00000012": {"77": [300, 100, 400, 200]}},
        extra_files={"collision_frame.json": {"frame": 12, "id": 77, "type": "vehicle"}},
    )

    # Obstacle: two cones (ids ≥ 65536) in obstacle_info.json, seen in actors_data as {distance, type}.
    cone = {"distance": 10.0, "type": "obstacle"}
    frames = {f: (ego_at(f), {EGO: ego_at(f), CONE_A: cone, CONE_B: cone}) for f in (1, 2, 3)}
    info = {
        str(CONE_A): {
            "obstacle_type": "static.prop.trafficwarning",
            "basic_id": -1,
            "location": vec(15.0, 2.0),
            "rotation": {"pitch": 0.0, "yaw": -90.0, "roll": 0.0},
        },
        str(CONE_B): {
            "obstacle_type": "static.prop.trafficcone01",
            "basic_id": -1,
            "location": vec(16.0, 2.5),
            "rotation": {"pitch": 0.0, "yaw": 0.0, "roll": 0.0},
        },
    }
    write_scenario(
        root,
        *OBSTACLE_S,
        frames,
        {
            "vehicle": {str(EGO): attribute(4.8, 2.1)},
            "obstacle": {str(CONE_A): attribute(2.9, 2.4), str(CONE_B): attribute(0.9, 0.9)},
            "ego_id": EGO,
            "interactor_id": -1,
        },
        {"00000002": {"64": [200, 100, 260, 150]}},
        extra_files={"obstacle_info.json": info},
    )

    # Non-interactive: one car ahead; walker 43 stands still at frame 1 (no direction), then walks along
    # -y_carla.
    standing = {
        **walker(5.0, 5.0, 0.0, -1.0, 1.0),
        "velocity": vec(),
        "control": {"direction": vec(), "speed": 0.0},
    }
    frames = {
        f: (
            ego_at(f),
            {
                EGO: ego_at(f),
                42: vehicle(20.0, 0.0, 0.0, vx=10.0),
                43: standing if f == 1 else walker(5.0, 5.0, 0.0, -1.0, 1.0),
            },
        )
        for f in (1, 2)
    }
    write_scenario(
        root,
        *NON_INTERACTIVE,
        frames,
        {
            "vehicle": {str(EGO): attribute(4.8, 2.1), "42": attribute(4.0, 2.0)},
            "pedestrian": {"43": attribute(0.4, 0.4)},
            "ego_id": EGO,
            "interactor_id": -1,
        },
        {},
    )

    key = lambda s: f"{s[1]}_{s[2]}"  # noqa: E731
    write(meta / "GT_risk" / "interactive.json", {key(INTERACTIVE): ["1234"]})
    write(meta / "GT_risk" / "collision.json", {key(COLLISION): ["77"]})
    write(meta / "GT_risk" / "obstacle.json", {key(OBSTACLE_S): ["64", "68"]})
    write(meta / "GT_risk" / "non-interactive.json", {key(NON_INTERACTIVE): [None]})
    write(meta / "GT_critical_point" / "interactive.json", {key(INTERACTIVE): 3})
    write(meta / "GT_critical_point" / "collision.json", {key(COLLISION): 12})
    write(meta / "GT_critical_point" / "obstacle.json", {key(OBSTACLE_S): 2})
    write(meta / "GT_critical_point" / "non-interactive.json", {key(NON_INTERACTIVE): [None]})
    write(meta / "behavior" / "interactive.json", {INTERACTIVE[1]: {INTERACTIVE[2]: [2, 4]}})
    write(meta / "behavior" / "obstacle.json", {OBSTACLE_S[1]: {OBSTACLE_S[2]: [1, 3]}})
    return root, meta


def scenario_dir(root, scenario):
    kind, basic, variant = scenario
    return root / kind / basic / "variant_scenario" / variant


@pytest.fixture
def riskbench(tmp_path):
    return make_riskbench(tmp_path)


def load(riskbench, scenario):
    root, meta = riskbench
    return load_riskbench_scenario(scenario_dir(root, scenario), scenario[0], meta)


def slot(td, actor_id):
    return td.get(keys.CLIP_ACTOR_ID)[0].tolist().index(actor_id)


# --- loading ---------------------------------------------------------------------------------------


def test_interactive_clip_schema_and_values(riskbench):
    td, ann = load(riskbench, INTERACTIVE)
    validate_clip(td, ann)
    assert td.batch_size == torch.Size([4])  # ego_data/00000005.json has no actors_data: not a frame
    assert td.get(keys.CLIP_FRAME).tolist() == [1, 2, 3, 4]
    # vehicles by id, pedestrians, obstacles; the ego and the traffic light are no slot
    assert td.get(keys.CLIP_ACTOR_ID)[0].tolist() == [TRUCK_ID, CAR_ID, WALKER_ID, PROP_ID]
    assert td.get(keys.CLIP_ACTOR_CATEGORY)[0].tolist() == [TRUCK, CAR, PEDESTRIAN, OBSTACLE]
    for key, trailing in REQUIRED_CLIP_KEYS.items():
        assert td.get(key).shape == (4, *(4 if s == "M" else s for s in trailing)), key

    car = slot(td, CAR_ID)
    # CARLA yaw 90° moving along +y_carla at 8 m/s: heading -π/2, velocity (0, -8), y negated.
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_HEADING)[:, car], torch.full((4,), -math.pi / 2))
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_VELOCITY)[:, car], torch.tensor([[0.0, -8.0]] * 4))
    expected_xy = torch.tensor([[10.0, -(5.0 + 0.4 * t)] for t in range(4)])
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_XY)[:, car], expected_xy)
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_LENGTH)[:, car], torch.full((4,), 4.0))
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_WIDTH)[:, car], torch.full((4,), 2.0))

    # the walker goes along (1, 1) in CARLA, i.e. (1, -1) here: heading -π/4 from control.direction
    walker_slot = slot(td, WALKER_ID)
    torch.testing.assert_close(
        td.get(keys.CLIP_ACTOR_HEADING)[:, walker_slot], torch.full((4,), -math.pi / 4)
    )
    v = 1.5 / math.sqrt(2)
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_VELOCITY)[0, walker_slot], torch.tensor([v, -v]))

    # the truck joins at frame 3; the prop is static and present throughout
    present = td.get(keys.CLIP_ACTOR_PRESENT)
    assert present[:, slot(td, TRUCK_ID)].tolist() == [False, False, True, True]
    assert present[:, slot(td, PROP_ID)].all() and present[:, car].all()
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_HEADING)[2, slot(td, TRUCK_ID)], torch.tensor(-math.pi))
    prop = slot(td, PROP_ID)
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_XY)[0, prop], torch.tensor([40.0, -2.0]))
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_LENGTH)[0, prop], torch.tensor(1.0))
    assert (td.get(keys.CLIP_ACTOR_VELOCITY)[:, prop] == 0).all()

    # ego: 10 m/s, longitudinal acceleration 1 m/s² (the lateral 0.5 is dropped), 10 deg/s clockwise
    torch.testing.assert_close(td.get(keys.CLIP_EGO_SPEED), torch.full((4,), 10.0))
    torch.testing.assert_close(td.get(keys.CLIP_EGO_ACCELERATION), torch.full((4,), 1.0))
    torch.testing.assert_close(td.get(keys.CLIP_EGO_YAW_RATE), torch.full((4,), -math.radians(10.0)))
    torch.testing.assert_close(td.get(keys.CLIP_EGO_XY)[:, 0], torch.tensor([0.0, 0.5, 1.0, 1.5]))
    torch.testing.assert_close(td.get(keys.CLIP_EGO_LENGTH), torch.full((4,), 4.8))

    # boxes: matched modulo 65536; frame 3 has none; ego / unknown ids are ignored and listed
    box, visible = td.get(keys.CLIP_ACTOR_BOX), td.get(keys.CLIP_ACTOR_BOX_VISIBLE)
    assert visible[:, car].tolist() == [True, True, False, False]
    assert box[0, car].tolist() == [10, 20, 30, 40] and box[1, car].tolist() == [11, 21, 31, 41]
    assert visible[0, walker_slot] and visible[3, slot(td, TRUCK_ID)]
    assert not visible[:, prop].any() and (box[2] == 0).all()
    assert ann.extra["unmatched_box_ids"] == [EGO, 9999]
    assert ann.extra["unpaired_frames"] == [5]


def test_annotations(riskbench):
    _, ann = load(riskbench, INTERACTIVE)
    assert ann.name == "10_t1-1_1_f_sl_ClearNoon_low_" and ann.scenario_type == "interactive"
    assert ann.risk_actor_ids == [CAR_ID] and ann.extra["gt_risk_ids"] == [1234]  # source id kept
    assert ann.behavior_window == [2, 4] and ann.event_interval == [2, 4] and ann.critical_frame == 3
    assert (ann.road_family, ann.layout_id, ann.split, ann.source, ann.fps) == (
        "carla",
        "10",
        "test",
        "riskbench",
        20,
    )

    td, ann = load(riskbench, COLLISION)
    assert td.get(keys.CLIP_FRAME).tolist() == [10, 11, 12]
    assert ann.risk_actor_ids == [77] and ann.event_interval == [12, 12] and ann.behavior_window is None
    assert ann.critical_frame == 12 and (ann.layout_id, ann.split) == ("3", "train")
    assert ann.extra["collision_actor_id"] == 77

    td, ann = load(riskbench, OBSTACLE_S)
    assert ann.risk_actor_ids == [CONE_A, CONE_B]
    assert ann.behavior_window == [1, 3] and ann.critical_frame == 2 and ann.split == "val"
    cone = slot(td, CONE_A)
    assert td.get(keys.CLIP_ACTOR_PRESENT).all() and (td.get(keys.CLIP_ACTOR_CATEGORY) == OBSTACLE).all()
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_XY)[1, cone], torch.tensor([15.0, -2.0]))
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_HEADING)[1, cone], torch.tensor(math.pi / 2))
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_LENGTH)[1, cone], torch.tensor(2.9))
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_WIDTH)[1, cone], torch.tensor(2.4))
    assert td.get(keys.CLIP_ACTOR_BOX_VISIBLE)[:, cone].tolist() == [False, True, False]

    td, ann = load(riskbench, NON_INTERACTIVE)
    assert ann.risk_actor_ids == [] and ann.critical_frame is None and ann.event_interval is None
    assert ann.split == "train" and not td.get(keys.CLIP_ACTOR_BOX_VISIBLE).any()
    # a walker without a direction or speed takes its nearest known heading (here the next frame's, +π/2)
    torch.testing.assert_close(
        td.get(keys.CLIP_ACTOR_HEADING)[:, slot(td, 43)], torch.full((2,), math.pi / 2)
    )


def test_obstacle_present_where_actors_data_lists_it(riskbench):
    # An obstacle that actors_data lists from frame 2 on is absent (zeros) at frame 1; a prop no
    # actors_data lists (the interactive scenario's) stays present throughout.
    root, _ = riskbench
    first = scenario_dir(root, OBSTACLE_S) / "actors_data" / "00000001.json"
    records = json.loads(first.read_text())
    del records[str(CONE_B)]
    records["obstacle_ids"].remove(CONE_B)
    write(first, records)
    td, _ = load(riskbench, OBSTACLE_S)
    cone_a, cone_b = slot(td, CONE_A), slot(td, CONE_B)
    present = td.get(keys.CLIP_ACTOR_PRESENT)
    assert present[:, cone_b].tolist() == [False, True, True] and present[:, cone_a].all()
    assert (td.get(keys.CLIP_ACTOR_XY)[0, cone_b] == 0).all() and float(
        td.get(keys.CLIP_ACTOR_LENGTH)[0, cone_b]
    ) == 0
    torch.testing.assert_close(td.get(keys.CLIP_ACTOR_XY)[1, cone_b], torch.tensor([16.0, -2.5]))
    assert (td.get(keys.CLIP_ACTOR_CATEGORY)[:, cone_b] == OBSTACLE).all()


def test_split_and_names():
    assert [
        riskbench_split(m) for m in ("10", "A6", "B3", "5", "1", "2", "3", "6", "7", "A1", "B7", "B8")
    ] == [
        "test",
        "test",
        "test",
        "val",
        "train",
        "train",
        "train",
        "train",
        "train",
        "train",
        "train",
        "train",
    ]
    assert riskbench_split("10_i-1_1_c_f_f_1_rl") == "test"
    with pytest.raises(ValueError):
        riskbench_split("")
    assert split_scenario_key("10_i-1_1_c_f_f_1_rl_ClearSunset_low_") == (
        "10_i-1_1_c_f_f_1_rl",
        "ClearSunset_low_",
    )
    assert carla_yaw_to_heading(-90.0) == pytest.approx(math.pi / 2)
    assert carla_yaw_to_heading(180.0) == pytest.approx(-math.pi)


def test_iter_with_split_and_type_filters(riskbench):
    root, meta = riskbench
    everything = list(iter_riskbench(root, meta))
    assert [a.scenario_type for _, a in everything] == list(keys.SCENARIO_TYPES)
    assert [a.name for _, a in iter_riskbench(root, meta, split="train")] == [
        "3_c-1_0_r_HardRainNoon_mid_",
        "A1_n-1_0_f_WetNoon_high_",
    ]
    assert [a.split for _, a in iter_riskbench(root, meta, split="test")] == ["test"]
    assert [a.name for _, a in iter_riskbench(root, meta, scenario_types=["obstacle"], split="val")] == [
        "5_o-1_0_sl_ClearSunset_low_"
    ]
    assert list(iter_riskbench(root, meta, scenario_types=["obstacle"], split="test")) == []
    with pytest.raises(ValueError):
        list(iter_riskbench(root, meta, split="training"))
    with pytest.raises(FileNotFoundError):
        list_riskbench_scenarios(root / "nowhere")


def test_convert_round_trip_and_resume(riskbench, tmp_path, capsys):
    root, meta = riskbench
    out = tmp_path / "out"
    summary = convert_riskbench(root, meta, out, progress=False)
    assert len(summary.written) == 4 and not summary.skipped_existing
    for td, ann in iter_riskbench(root, meta):
        path = out / "clips" / ann.scenario_type / ann.name
        assert path in summary.written
        loaded, loaded_ann = load_clip(path)
        assert loaded_ann == ann
        for key in REQUIRED_CLIP_KEYS:
            assert loaded.get(key).dtype == td.get(key).dtype and torch.equal(loaded.get(key), td.get(key)), (
                key
            )
    stamp = (
        (out / "clips" / "collision" / "3_c-1_0_r_HardRainNoon_mid_" / "annotation.json").stat().st_mtime_ns
    )
    again = convert_riskbench(root, meta, out, progress=True)  # tqdm bar (or plain lines) on stderr/stdout
    assert not again.written and sorted(again.skipped_existing) == sorted(summary.written)
    assert (
        out / "clips" / "collision" / "3_c-1_0_r_HardRainNoon_mid_" / "annotation.json"
    ).stat().st_mtime_ns == stamp
    capsys.readouterr()


# --- errors ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["bbox.json", "actor_attribute.json", "collision_frame.json"])
def test_missing_file_is_named(riskbench, name):
    root, meta = riskbench
    (scenario_dir(root, COLLISION) / name).unlink()
    with pytest.raises(FileNotFoundError, match=name):
        load(riskbench, COLLISION)


def test_missing_obstacle_info_and_frame_dirs(riskbench):
    root, _ = riskbench
    (scenario_dir(root, OBSTACLE_S) / "obstacle_info.json").unlink()
    with pytest.raises(FileNotFoundError, match="obstacle_info.json"):
        load(riskbench, OBSTACLE_S)
    for f in (scenario_dir(root, NON_INTERACTIVE) / "ego_data").iterdir():
        f.unlink()
    (scenario_dir(root, NON_INTERACTIVE) / "ego_data").rmdir()
    with pytest.raises(FileNotFoundError, match="ego_data"):
        load(riskbench, NON_INTERACTIVE)


def test_corrupt_json_is_named(riskbench):
    root, _ = riskbench
    bad = scenario_dir(root, INTERACTIVE) / "actors_data" / "00000002.json"
    bad.write_text('{"66770": {"type": ')
    with pytest.raises(CorruptClipError, match="00000002.json"):
        load(riskbench, INTERACTIVE)


def _drop_car_location(d):
    records = json.loads((d / "actors_data" / "00000003.json").read_text())
    del records[str(CAR_ID)]["location"]
    write(d / "actors_data" / "00000003.json", records)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (_drop_car_location, r"00000003.json.*location"),
        (lambda d: write(d / "bbox.json", {"00000001": {"1234": [1, 2, 3]}}), r"bbox.json.*x1, y1, x2, y2"),
        (lambda d: write(d / "bbox.json", {"00000001": {"1234": [30, 2, 10, 4]}}), r"bbox.json.*x2 < x1"),
        (lambda d: write(d / "actor_attribute.json", {"vehicle": {}}), r"actor_attribute.json.*ego_id"),
    ],
)
def test_inconsistent_records(riskbench, mutate, match):
    mutate(scenario_dir(riskbench[0], INTERACTIVE))
    with pytest.raises(CorruptClipError, match=match):
        load(riskbench, INTERACTIVE)


def test_non_consecutive_frames(riskbench):
    root, _ = riskbench
    (scenario_dir(root, INTERACTIVE) / "actors_data" / "00000002.json").unlink()
    with pytest.raises(CorruptClipError, match="not consecutive"):
        load(riskbench, INTERACTIVE)


def test_risk_actor_missing_names_the_scenario(riskbench):
    root, meta = riskbench
    write(meta / "GT_risk" / "collision.json", {"3_c-1_0_r_HardRainNoon_mid_": ["78"]})
    with pytest.raises(CorruptClipError, match=r"3_c-1_0_r_HardRainNoon_mid_.*risk actor 78.*not among"):
        load(riskbench, COLLISION)


def test_missing_metadata_entry(riskbench, tmp_path):
    root, meta = riskbench
    write(meta / "GT_risk" / "obstacle.json", {})
    with pytest.raises(MissingMetadataError, match="GT_risk"):
        load(riskbench, OBSTACLE_S)
    with pytest.warns(UserWarning, match="5_o-1_0_sl_ClearSunset_low_"):
        assert len(list(iter_riskbench(root, meta, on_missing_metadata="skip"))) == 3
    with pytest.warns(UserWarning):
        summary = convert_riskbench(root, meta, tmp_path / "out", on_missing_metadata="skip", progress=False)
    assert len(summary.written) == 3 and summary.skipped_missing_metadata == [scenario_dir(root, OBSTACLE_S)]
    (meta / "GT_critical_point" / "collision.json").unlink()
    with pytest.raises(FileNotFoundError, match="GT_critical_point"):
        load(riskbench, COLLISION)


def test_scenario_key_required_outside_the_layout(riskbench, tmp_path):
    root, meta = riskbench
    moved = tmp_path / "loose"
    scenario_dir(root, COLLISION).rename(moved)
    with pytest.raises(ValueError, match="scenario_key"):
        load_riskbench_scenario(moved, "collision", meta)
    _, ann = load_riskbench_scenario(
        moved, "collision", RiskBenchMetadata(meta), scenario_key="3_c-1_0_r_HardRainNoon_mid_"
    )
    assert ann.risk_actor_ids == [77]


# --- the real sample scenario -------------------------------------------------------------------------


def test_real_sample_scenario(tmp_path):
    sample = SHARED / "sample_scenario" / "obstacle"
    if not sample.is_dir():
        pytest.skip(f"{sample} not available")
    key = "10_sample_ClearNoon_low_"  # the source does not name the scenario
    first_cone = sorted(json.loads((sample / "obstacle_info.json").read_text()), key=int)[0]
    write(tmp_path / "GT_risk" / "obstacle.json", {key: [first_cone]})
    write(tmp_path / "GT_critical_point" / "obstacle.json", {key: 1})
    write(tmp_path / "behavior" / "obstacle.json", {"10_sample": {"ClearNoon_low_": [1, 1]}})

    td, ann = load_riskbench_scenario(sample, "obstacle", tmp_path, scenario_key=key)
    validate_clip(td, ann)
    assert td.batch_size == torch.Size([1]) and td.get(keys.CLIP_FRAME).tolist() == [1]
    category = td.get(keys.CLIP_ACTOR_CATEGORY)[0]
    # README counts: 11 vehicles (the ego among them), 19 pedestrians, 157 obstacles; 15 traffic lights left
    # out
    assert td.get(keys.CLIP_ACTOR_ID).shape == (1, 10 + 19 + 157)
    assert int((category == PEDESTRIAN).sum()) == 19 and int((category == OBSTACLE).sum()) == 157
    assert int((category == CAR).sum()) + int((category == TRUCK).sum()) == 8
    assert int((category == TRUCK).sum()) == 1  # the 10.3 m vehicle.mitsubishi.fusorosa
    # the Vespa and the Diamondback bike, by their blueprints' base_type
    assert int((category == MOTORCYCLE).sum()) == 1 and int((category == BICYCLE).sum()) == 1
    assert td.get(keys.CLIP_ACTOR_PRESENT).all()
    assert ann.risk_actor_ids == [int(first_cone)] and ann.split == "test" and ann.layout_id == "10"

    # every box of frame 1 whose id is an actor slot is there; the unknown id is listed
    boxes = json.loads((sample / "bbox.json").read_text())["00000001"]
    ids = td.get(keys.CLIP_ACTOR_ID)[0].tolist()
    known = {k: v for k, v in boxes.items() if int(k) in ids}
    assert len(known) == 7 and ann.extra["unmatched_box_ids"] == [5134]
    visible = td.get(keys.CLIP_ACTOR_BOX_VISIBLE)[0]
    assert int(visible.sum()) == len(known)
    for actor_id, value in known.items():
        assert td.get(keys.CLIP_ACTOR_BOX)[0, ids.index(int(actor_id))].tolist() == value

    # ego: CARLA yaw -92.89° → heading +1.621 rad; speed 4.98 m/s
    ego = json.loads((sample / "ego_data" / "00000001.json").read_text())
    assert float(td.get(keys.CLIP_EGO_HEADING)[0]) == pytest.approx(math.radians(92.88815307617188), abs=1e-5)
    assert float(td.get(keys.CLIP_EGO_SPEED)[0]) == pytest.approx(ego["speed"], rel=1e-6)
    assert float(td.get(keys.CLIP_EGO_XY)[0, 1]) == pytest.approx(-ego["location"]["y"], abs=1e-4)
    # two-wheelers have a zero extent in actor_attribute.json: their size comes from the corners
    ninja = ids.index(33820)
    assert float(td.get(keys.CLIP_ACTOR_LENGTH)[0, ninja]) == pytest.approx(2.356, abs=1e-3)
    # pedestrian 21174 carries a traffic light's trigger box as corners: its size falls back to the extent
    assert float(td.get(keys.CLIP_ACTOR_LENGTH)[0, ids.index(21174)]) == pytest.approx(0.3754, abs=1e-3)
