"""Planning-aware evaluation: the filtered-observation loop, IR / CR, the table and the CLI."""

import json
import math

import pytest

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.checkpoint import save_checkpoint
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.baselines import KalmanBaseline, RangeBaseline
from torchrl_riskworld.experiments.planning import (
    PlanningScenario,
    RiskWorldSelector,
    Run,
    baseline_selector,
    main,
    make_selectors,
    planning_table,
    run_episode,
    summarize,
)

pytest.importorskip("highway_env")

from torchrl_riskworld.data.scenarios.roads import Layout  # noqa: E402

TWO_LANES = Layout("highway", (("angle", 0), ("lanes", 2)))
LEADER_GAP = 30.0  # [m], centre to centre at the start


def braking_scene(script):
    """A scene built to require braking: the leader brakes from 25 m/s to a stop at 6 m/s² after 0.5 s.

    The ego keeps its lane (no lane changes); a distractor drives alongside in the other lane.
    """
    from torchrl_riskworld.data.scenarios.traffic import braking_leader

    lane = ("0", "1", 0)
    script.ego = script.vehicle(lane, 100.0, 25.0, target_speed=25.0, lane_change=False)
    script.risk.append(
        braking_leader(script, lane, 100.0 + LEADER_GAP, 25.0, target_speed=0.0, deceleration=6.0, trigger=10)
    )
    script.vehicle(("0", "1", 1), 104.0, 25.0, lane_change=False)


BRAKING = PlanningScenario(
    "braking", "interactive", TWO_LANES, scene_seed=0, place=braking_scene, num_frames=120
)


@pytest.fixture(scope="module")
def braking_runs():
    selectors = make_selectors(["full", "ground_truth", "blind", "range10"])
    return {
        method: {"interactive": [run_episode(BRAKING, selector)]} for method, selector in selectors.items()
    }


def test_full_row_has_ir_zero_exactly(braking_runs):
    summary = summarize(braking_runs)
    ir = summary["full"]["interactive"]["IR"]
    assert ir == 0.0 and math.copysign(1.0, ir) == 1.0  # 0.0, not -0.0
    assert summary["full"]["interactive"]["D"] == summary["full"]["interactive"]["D_full"] > 0


def test_ground_truth_is_no_worse_than_full(braking_runs):
    summary = summarize(braking_runs)
    assert summary["ground_truth"]["interactive"]["CR"] <= summary["full"]["interactive"]["CR"]
    # The risk actor is the only thing this ego must react to: the run is Full's, metre for metre.
    assert braking_runs["ground_truth"]["interactive"][0] == braking_runs["full"]["interactive"][0]


def test_blind_ego_hits_the_braking_leader(braking_runs):
    summary = summarize(braking_runs)
    full, blind = braking_runs["full"]["interactive"][0], braking_runs["blind"]["interactive"][0]
    assert not full.collided and full.distance > 1.0  # the IDM ego stops behind the leader
    assert blind.collided and blind.distance == 0.0 and blind.frames < BRAKING.num_frames
    assert summary["blind"]["interactive"]["CR"] >= summary["full"]["interactive"]["CR"]
    assert summary["blind"]["interactive"]["IR"] == 1.0  # D̄ = 0: IR = -(0 - D_full) / D_full
    # Range (10 m) notices the leader only 10 m out, too late at 25 m/s.
    assert summary["range10"]["interactive"]["CR"] == 1.0


def test_windowed_baselines_match_the_whole_recording():
    """The loop calls a baseline on its last few frames: the last frame's flags equal the whole clip's at
    t."""
    from torchrl_riskworld.data.scenarios.episode import open_scene

    script, sim = open_scene("interactive", TWO_LANES, 0, render=False, place=braking_scene, num_frames=60)
    try:
        sim.run(60)
        whole = sim.to_clip()
        for baseline in (KalmanBaseline(), RangeBaseline(10.0)):
            frames = baseline_selector(baseline).frames
            flags = baseline.flags(whole)
            ids = whole.get(keys.CLIP_ACTOR_ID)[0]
            for t in (0, 5, 30, 45, 60):
                window = sim.to_clip(first=max(0, t - frames + 1), last=t)
                last = baseline.flags(window)[-1]
                assert set(window.get(keys.CLIP_ACTOR_ID)[-1][last].tolist()) == set(ids[flags[t]].tolist())
        assert baseline_selector(KalmanBaseline()).frames == 20
    finally:
        sim.close()


def obstacle_scene(script):
    """An obstacle 60 m ahead in the ego's lane, the other lane empty; a trigger lets the ego change lanes.

    (As the obstacle recipes do: ``--ego-lane-changes off`` must hold against the script's triggers.)
    """
    ego = script.ego = script.vehicle(("0", "1", 0), 100.0, 20.0, target_speed=20.0, lane_change=False)
    script.risk.append(script.obstacle(("0", "1", 0), 160.0))
    script.when(lambda: True, lambda: setattr(ego, "enable_lane_change", True))


class LaneRecorder:
    """A selector that sees everything and records the ego's lane (the selector protocol: ``perceived``)."""

    def __init__(self):
        self.lanes = []

    def perceived(self, episode):
        self.lanes.append(episode.script.ego.lane_index[2])
        return None


def test_ego_lane_changes_switch():
    scenario = PlanningScenario("obstacle", "obstacle", TWO_LANES, 0, place=obstacle_scene, num_frames=160)
    passing, stopping = LaneRecorder(), LaneRecorder()
    passed = run_episode(scenario, passing)
    stopped = run_episode(scenario, stopping, ego_lane_changes=False)
    assert not passed.collided and not stopped.collided
    assert passing.lanes[0] == 0 and 1 in passing.lanes  # MOBIL moves the ego round the obstacle
    assert set(stopping.lanes) == {0}  # IDM only: it stops behind it
    assert stopped.min_gap > passed.min_gap


@pytest.fixture
def tiny_checkpoint(tmp_path):
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    path = tmp_path / "tiny.pt"
    save_checkpoint(
        path,
        model=make_riskworld(cfg),
        optimizer=None,
        config=cfg,
        epoch=0,
        step=0,
        best_metric=None,
        threshold=0.5,
        data_hash=None,
    )
    return path


def test_riskworld_selector_thresholds(tiny_checkpoint, braking_runs):
    selector = RiskWorldSelector.from_checkpoint(tiny_checkpoint)
    assert selector.history_len == 4 and selector.max_objects == 8
    # η above every score selects nothing: the blind run; η = 0 selects every candidate, and
    # everything this ego reacts to stays within the candidate radius: the full run.
    selector.threshold = 1.01
    assert run_episode(BRAKING, selector) == braking_runs["blind"]["interactive"][0]
    selector.threshold = 0.0
    assert run_episode(BRAKING, selector) == braking_runs["full"]["interactive"][0]


def test_world_feature_checkpoints_are_refused(tmp_path):
    cfg = RiskWorldConfig.tiny()
    path = tmp_path / "visual.pt"
    save_checkpoint(
        path,
        model=make_riskworld(cfg),
        optimizer=None,
        config=cfg,
        epoch=0,
        step=0,
        best_metric=None,
        threshold=0.5,
        data_hash=None,
    )
    with pytest.raises(ValueError, match="world"):
        RiskWorldSelector.from_checkpoint(path)


def test_perception_hooks():
    from highway_env.road.road import Road

    from torchrl_riskworld.data.scenarios.roads import (
        _scripted_regulated_road_class,
        driver_class,
        intersection_network,
    )

    road = Road(network=intersection_network(lane_width=4.0, turn_radius=9.0, speed_limit=12.0))
    cls = driver_class()
    ego = cls(road, road.network.get_lane(("o0", "ir0", 0)).position(90.0, 0.0), speed=10.0)
    crossing = cls(road, road.network.get_lane(("o1", "ir1", 0)).position(90.0, 0.0), speed=10.0)
    road.vehicles = [ego, crossing]
    assert ego.sees(crossing) and ego.sees(ego)
    # The regulated road: arm 1 has priority over arm 0, so the ego yields ... but only to what it sees.
    regulated = _scripted_regulated_road_class()(network=road.network)
    assert regulated.respect_priorities(ego, crossing) is ego
    ego.perceives = frozenset()
    assert not ego.sees(crossing) and ego.sees(ego)
    assert regulated.respect_priorities(ego, crossing) is None
    assert regulated.respect_priorities(crossing, ego) is None
    # act() hides the unseen from the driver's models only while it runs
    ego.act()
    assert road.vehicles == [ego, crossing]


def test_summarize_refuses_different_scenarios():
    runs = {
        "full": {"obstacle": [Run("a", False, 1.0, 1.0, 10)]},
        "blind": {"obstacle": [Run("b", True, 0, 0, 5)]},
    }
    with pytest.raises(ValueError, match="same"):
        summarize(runs)
    with pytest.raises(ValueError, match="reference"):
        summarize({"blind": runs["blind"]})


def test_table_layout(braking_runs):
    table = planning_table(summarize(braking_runs))
    lines = table.splitlines()
    assert (
        lines[0] == "| Method | Interactive IR ↓ | Interactive CR (%) ↓ | Obstacle IR ↓ | Obstacle CR (%) ↓ |"
    )
    assert lines[2] == "| Full observation | 0.00 | 0.0 | - | - |"
    assert lines[4] == "| No observation | 1.00 | 100.0 | - | - |"


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "--checkpoint" in out and "--scenarios" in out and "Influenced Ratio" in out


def test_cli_refuses_bad_input(tmp_path, capsys):
    for argv, message in (
        (["--out", str(tmp_path), "--methods", "riskworld"], "needs --checkpoint"),
        (["--out", str(tmp_path), "--checkpoint", str(tmp_path / "missing.pt")], "no such file"),
        (["--out", str(tmp_path), "--scenarios", "0"], ">= 1"),
    ):
        with pytest.raises(
            SystemExit
        ) as exit_info:  # as `python -m torchrl_riskworld.experiments.planning` runs it
            run_main(main, argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


@pytest.mark.slow
def test_cli_on_generated_test_scenarios(tmp_path, capsys):
    out = tmp_path / "planning"
    assert (
        main(
            [
                "--scenarios",
                "2",
                "--seed",
                "0",
                "--methods",
                "ground_truth",
                "blind",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    result = json.loads((out / "planning.json").read_text())
    assert set(result["runs"]) == {"full", "ground_truth", "blind"}  # Full is always run
    summary = result["summary"]
    for scenario_type in ("interactive", "obstacle"):
        assert [s["name"][-7:] for s in result["scenarios"][scenario_type]] == ["_clear_"] * 2
        # Full replays the scenes the generator accepted: no collision, IR 0 by construction.
        assert not any(run["collided"] for run in result["runs"]["full"][scenario_type])
        assert summary["full"][scenario_type]["IR"] == 0.0
        # The generator accepts only scenes with complete labels: the ground-truth risk actors are
        # all this ego has to react to, so its CR is no worse than Full's.
        assert summary["ground_truth"][scenario_type]["CR"] <= summary["full"][scenario_type]["CR"]
        assert summary["blind"][scenario_type]["CR"] >= summary["full"][scenario_type]["CR"]
    table = (out / "planning.md").read_text()
    assert "| Full observation | 0.00 | 0.0 | 0.00 | 0.0 |" in table
    assert "Full observation" in capsys.readouterr().out


def test_test_novel_scenes_replay_as_the_generator_accepted_them():
    from torchrl_riskworld.experiments.planning import evaluate_planning, make_selectors, planning_scenarios

    scenarios = {"interactive": planning_scenarios("interactive", 1, 0, split="test_novel")}
    assert scenarios["interactive"][0].novel
    runs = evaluate_planning(scenarios, make_selectors(["full"]))
    assert not runs["full"]["interactive"][0].collided  # Full replays the accepted held-out scene
    with pytest.raises(ValueError, match="split"):
        planning_scenarios("interactive", 1, 0, split="train")
