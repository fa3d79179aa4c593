"""Scene recipes and the label-completeness check: the ego reacts to the labelled actors only."""

import numpy as np
import pytest

pytest.importorskip("highway_env")

from torchrl_riskworld.data.labels import DEFAULT_CAUSAL, reaction_window  # noqa: E402
from torchrl_riskworld.data.scenarios.causal import confirm_cause, confirm_no_other_cause  # noqa: E402
from torchrl_riskworld.data.scenarios.episode import (  # noqa: E402
    SCENARIO_MODULES,
    ego_track,
    labelled_only_collision,
    open_scene,
    replay,
)
from torchrl_riskworld.data.scenarios.roads import LAYOUTS, Layout  # noqa: E402
from torchrl_riskworld.data.scenarios.script import Rejected  # noqa: E402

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
    hazard = labelled_only_collision(
        "interactive", TWO_LANES, 0, place=slow_leader_scene(False), num_frames=160
    )
    assert hazard is not None and "hits" in hazard and "lane ('0', '1', 0)" in hazard


def test_labels_that_name_the_leader_are_complete():
    assert (
        labelled_only_collision("interactive", TWO_LANES, 0, place=slow_leader_scene(True), num_frames=160)
        is None
    )


def _vehicles_ahead_in_lane(script, lane_index, since):
    return [
        v
        for v in script.road.vehicles
        if v is not script.ego
        and v.lane_index == lane_index
        and v.lane.local_coordinates(v.position)[0] > since
    ]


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


def test_highway_obstacle_ego_stops_or_passes_through_an_empty_lane():
    """The ego keeps its lane until it is close; then either it stops, or a wholly empty lane beside it lets
    it pass."""
    variants = set()
    for seed in range(12):
        script, sim = open_scene("obstacle", FOUR_LANES, seed, render=False)
        try:
            ego = script.ego
            assert not ego.enable_lane_change
            if not script.conditions:
                variants.add("stop")
                continue
            _, _, index = ego.lane_index
            neighbours = [("0", "1", i) for i in (index - 1, index + 1) if 0 <= i < 4]
            assert any(_vehicles_ahead_in_lane(script, lane, -1e9) == [] for lane in neighbours)
            lane, obstacle = ego.lane_index, script.risk[0]
            gaps = []  # ego-obstacle distance on every frame the ego is bound for another lane [m]

            def watch(frame, ego=ego, lane=lane, obstacle=obstacle, gaps=gaps):
                if ego.target_lane_index != lane:
                    gaps.append(float(np.linalg.norm(obstacle.position - ego.position)))

            sim.callbacks.append(watch)
            sim.run(script.num_frames)
            # It heads for another lane only once it is within 50 m of the obstacle (its driver may
            # still prefer to stop, e.g. when partly blocking cones reach into the free lane).
            assert not gaps or gaps[0] <= 52.0
            passed = float(np.dot(ego.position - obstacle.position, ego.direction)) > 0
            assert passed == bool(gaps)
            variants.add("pass" if passed else "stop")
        finally:
            sim.close()
    assert variants == {"stop", "pass"}


def test_script_when_fires_once_at_the_first_frame_its_condition_holds():
    from torchrl_riskworld.data.scenarios.script import Script

    script = Script(TWO_LANES, np.random.default_rng(0), 10, place=lambda s: None)
    state, fired = {"ready": False}, []
    script.when(lambda: state["ready"], lambda: fired.append(frame))
    for frame in range(6):
        state["ready"] = frame >= 3
        script.on_frame(frame)
    assert fired == [3] and script.conditions == []


@pytest.mark.parametrize("scenario_type", ["interactive", "collision", "obstacle", "non-interactive"])
def test_held_out_families_are_drawn_only_for_test_novel(scenario_type):
    module = SCENARIO_MODULES[scenario_type]
    tables = {name: value for name, value in vars(module).items() if name.endswith("_FAMILIES")}
    novel = {name: value for name, value in vars(module).items() if name.endswith("_NOVEL")}
    for table in tables.values():
        assert not module.HELD_OUT & set(table)
    assert module.HELD_OUT <= {family for table in novel.values() for family in table}


def test_a_novel_scene_draws_its_held_out_ranges():
    # The interactive highway ego drives 22-28 m/s in training scenes and 28-32 m/s in test_novel ones.
    speeds = {}
    for novel in (False, True):
        script, sim = open_scene("interactive", LAYOUTS["highway"][0], 7, render=False, novel=novel)
        speeds[novel] = float(script.ego.speed)
        sim.close()
    assert 22.0 <= speeds[False] <= 28.0 and 28.0 <= speeds[True] <= 32.0


def _factual(place, num_frames=160):
    script, sim = open_scene("interactive", TWO_LANES, 0, render=False, place=place, num_frames=num_frames)
    sim.run(num_frames)
    sim.close()
    return ego_track(sim)


def _replay(place, num_frames=160):
    return lambda **kwargs: replay("interactive", TWO_LANES, 0, place=place, num_frames=num_frames, **kwargs)


def test_counterfactual_confirms_the_leader_as_the_cause():
    place = slow_leader_scene(True)
    factual = _factual(place)
    counterfactual = confirm_cause(factual, _replay(place), DEFAULT_CAUSAL)
    # Hidden, the leader is a ghost: the ego keeps 25 m/s; seen, it brakes towards 5 m/s.
    assert counterfactual.speed.min() > 24.0 and factual.speed[-1] < 10.0
    a, b = reaction_window(factual, counterfactual)
    assert 0 <= a < b < 160
    confirm_no_other_cause(factual, _replay(place), DEFAULT_CAUSAL, perceive="risk", until=159)


def test_counterfactual_rejects_a_label_that_names_a_bystander():
    place = slow_leader_scene(False)  # the labels name the vehicle beside, not the leader
    factual = _factual(place)
    with pytest.raises(Rejected, match="does not change the ego's behaviour"):
        confirm_cause(factual, _replay(place), DEFAULT_CAUSAL)
    with pytest.raises(Rejected, match="incomplete labels"):
        confirm_no_other_cause(factual, _replay(place), DEFAULT_CAUSAL, perceive="risk", until=159)
