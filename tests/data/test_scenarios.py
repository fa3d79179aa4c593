"""Scene recipes and the label-completeness check: the ego reacts to the labelled actors only."""

import pytest

pytest.importorskip("highway_env")

from torchrl_riskworld.data.scenarios.episode import labelled_only_collision, open_scene  # noqa: E402
from torchrl_riskworld.data.scenarios.roads import LAYOUTS, Layout  # noqa: E402

TWO_LANES = Layout("highway", (("angle", 0), ("lanes", 2)))
FOUR_LANES = Layout("highway", (("angle", 0), ("lanes", 4)))


def slow_leader_scene(label_leader: bool):
    """The ego closes on a leader 20 m/s slower; a vehicle cruises in the other lane.

    The labels name the leader (complete) or the vehicle beside (the leader is unlabelled).
    """

    def place(script):
        script.ego = script.vehicle(("0", "1", 0), 100.0, 25.0, target_speed=25.0, lane_change=False)
        leader = script.vehicle(("0", "1", 0), 160.0, 5.0, target_speed=5.0, lane_change=False)
        beside = script.vehicle(("0", "1", 1), 90.0, 25.0, lane_change=False)
        script.risk.append(leader if label_leader else beside)

    return place


def test_an_unlabelled_leader_makes_the_labels_incomplete():
    hazard = labelled_only_collision("interactive", TWO_LANES, 0, place=slow_leader_scene(False), num_frames=160)
    assert hazard is not None and "hits" in hazard and "lane ('0', '1', 0)" in hazard


def test_labels_that_name_the_leader_are_complete():
    assert labelled_only_collision("interactive", TWO_LANES, 0, place=slow_leader_scene(True), num_frames=160) is None


def _vehicles_ahead_in_lane(script, lane_index, since):
    return [v for v in script.road.vehicles if v is not script.ego and v.lane_index == lane_index
            and v.lane.local_coordinates(v.position)[0] > since]  # fmt: skip


def _open(scenario_type, layout, seed):
    script, sim = open_scene(scenario_type, layout, seed, render=False)
    sim.close()
    return script


def test_highway_cut_in_leaves_the_ego_lane_empty_ahead():
    """No distractor ahead in the ego's lane: even far ahead, IDM would slow the ego for it."""
    cut_ins = 0
    for seed in range(12):
        script = _open("interactive", FOUR_LANES, seed)
        ego, (actor,) = script.ego, script.risk
        if actor.lane_index == ego.lane_index:  # the braking-leader recipe
            continue
        cut_ins += 1
        ego_s = ego.lane.local_coordinates(ego.position)[0]
        assert _vehicles_ahead_in_lane(script, ego.lane_index, ego_s) == []
    assert cut_ins >= 3


def test_merge_ego_yields_in_its_lane():
    for seed in range(4):
        assert not _open("interactive", LAYOUTS["merge"][0], seed).ego.enable_lane_change


def test_highway_obstacle_ego_stops_or_has_a_free_lane_to_pass():
    """Either the ego keeps its lane (it stops), or a lane beside it is empty from behind it to the end."""
    variants = set()
    for seed in range(12):
        script = _open("obstacle", FOUR_LANES, seed)
        ego = script.ego
        if not ego.enable_lane_change:
            variants.add("stop")
            continue
        variants.add("pass")
        ego_s = ego.lane.local_coordinates(ego.position)[0]
        _, _, index = ego.lane_index
        neighbours = [("0", "1", i) for i in (index - 1, index + 1) if 0 <= i < 4]
        assert any(_vehicles_ahead_in_lane(script, lane, ego_s - 28.0) == [] for lane in neighbours)
    assert variants == {"stop", "pass"}
