"""The obstacle look-alike family: matched before t_d, a car stalled in the lane or stopped off it after,
labels from the cause."""

import numpy as np
import pytest

pytest.importorskip("highway_env")

from torchrl_riskworld.data.labels import DEFAULT_CAUSAL  # noqa: E402
from torchrl_riskworld.data.scenarios import lookalike_obstacle, non_interactive, obstacle  # noqa: E402
from torchrl_riskworld.data.scenarios.episode import ego_track, open_scene, replay  # noqa: E402
from torchrl_riskworld.data.scenarios.lookalike import NEGATIVE, RISKY  # noqa: E402
from torchrl_riskworld.data.scenarios.roads import layouts_in  # noqa: E402
from torchrl_riskworld.data.scenarios.script import Rejected  # noqa: E402
from torchrl_riskworld.data.scenarios.traffic import LANE_WIDTH  # noqa: E402

LAYOUT = layouts_in("highway", "train")[0]
SEED = 1


def _run(branch, *, novel=False, seed=SEED):
    place = lookalike_obstacle.recipe("highway", branch)
    script, sim = open_scene("obstacle", LAYOUT, seed, render=False, place=place, novel=novel)
    try:
        sim.run(script.run_frames)
    finally:
        sim.close()
    return script, sim, place


def _lateral(script, position):
    """The offset of a point from the centre of the ego's lane, positive towards the shoulder [m]."""
    lane = script.road.network.get_lane(script.ego.lane_index)
    return float(lane.local_coordinates(np.asarray(position))[1])


@pytest.mark.parametrize("novel", [False, True])
def test_the_branches_are_identical_up_to_t_d_and_the_car_stalls_in_the_lane_or_stops_off_it(novel):
    (risky, risky_sim, _), (negative, negative_sim, _) = (_run(b, novel=novel) for b in (RISKY, NEGATIVE))
    assert risky.family == negative.family == lookalike_obstacle.FAMILY
    t_d = risky.decision.frame
    assert negative.decision.frame == t_d and risky.clip_window == negative.clip_window
    for before in range(t_d + 1):  # the speed set at t_d is walked from t_d + 1
        a, b = risky_sim.frames[before], negative_sim.frames[before]
        assert a.ego == b.ego and a.actors == b.actors, before
    car_id = risky_sim.actor_id(risky.risk[0])
    assert any(
        risky_sim.frames[f].actors.get(car_id) != negative_sim.frames[f].actors.get(car_id)
        for f in range(t_d, t_d + risky.decision.ramp + 1)
    )
    # Where each car ends, standing: the stalled one's centre inside the lane, the other's box off it.
    half = LANE_WIDTH / 2
    stalled, stopped = risky.risk[0], negative.risk[0]
    assert stalled.speed == stopped.speed == 0.0
    assert _lateral(risky, stalled.position) < half
    angle = abs(stopped.heading - negative.road.network.get_lane(negative.ego.lane_index).heading_at(0.0))
    reach = stopped.LENGTH / 2 * np.sin(angle) + stopped.WIDTH / 2 * np.cos(angle)
    assert _lateral(negative, stopped.position) - reach > half


@pytest.mark.parametrize(
    ("branch", "labelled", "refused", "why"),
    [
        (RISKY, obstacle, non_interactive, "drives materially differently|an ego perceiving nothing hits"),
        (NEGATIVE, non_interactive, obstacle, "does not change the ego's behaviour"),
    ],
)
def test_labels_follow_the_cause(branch, labelled, refused, why):
    """The stalled car is an obstacle the ego reacts to after t_d, in the window drawn from t_d; the car that
    stops on the shoulder changes nothing; each fails the other type's rule, as the replays decide."""
    script, sim, place = _run(branch)
    full = sim.to_clip()
    ids = [int(i) for i in full.get(("actors", "id"))[0].tolist()]
    slots = [ids.index(sim.actor_id(obj)) for obj in script.risk]

    def annotate(module):
        kind = "obstacle" if module is obstacle else "non-interactive"

        def counterfactual(**kwargs):
            return replay(kind, LAYOUT, SEED, place=place, **kwargs)

        return module.annotate(full, script, slots, ego_track(sim), counterfactual, DEFAULT_CAUSAL)

    event = annotate(labelled)
    assert event.window == script.clip_window  # the clip drawn from t_d, in either branch
    if branch == RISKY:
        assert event.risk_objects == script.risk and event.interval[0] > script.decision.frame
    else:
        assert event.interval is None and event.risk_objects == []
    with pytest.raises(Rejected, match=why):
        annotate(refused)


def _speeds(script, sim):
    # The car's recorded speed per frame (NaN where it is outside the recording radius).
    car_id = sim.actor_id(script.risk[0])
    row = (np.nan,) * 5
    return np.array([np.hypot(*frame.actors.get(car_id, row)[3:5]) for frame in sim.frames])


def test_over_the_cue_the_car_changes_speed_by_the_cue_only_then_commits():
    """Over the cue's ramp the car speeds up or slows down by 0.6–1.0 m/s, small against the spread of the
    speeds both branches roll at before t_d (1.2–3.0 m/s), so the present frame leaves the branch open; then
    it commits (speeds up further, or comes to rest) over SETTLE frames."""
    (risky, risky_sim, _), (negative, negative_sim, _) = (_run(b) for b in (RISKY, NEGATIVE))
    decision = risky.decision
    pulling, stopping = _speeds(risky, risky_sim), _speeds(negative, negative_sim)
    rolling = pulling[decision.frame]
    assert 1.2 <= rolling <= 3.0 and stopping[decision.frame] == rolling
    ramp = slice(decision.frame, decision.cue_end + 1)
    assert np.all(np.abs(pulling[ramp] - rolling) <= 1.0 + 1e-6)
    assert np.all(np.abs(stopping[ramp] - rolling) <= 1.0 + 1e-6)
    end = decision.cue_end + 1  # the speed set at the cue's end, walked from the next frame
    assert pulling[end] - rolling >= 0.6 - 1e-6 and rolling - stopping[end] >= 0.6 - 1e-6
    settled = decision.cue_end + lookalike_obstacle.SETTLE + 1
    assert pulling[settled] - rolling >= 1.6 and stopping[settled] == 0.0


@pytest.mark.parametrize("novel", [False, True])
def test_the_camera_records_the_car_a_second_before_t_d(novel):
    """The ego is slow enough, and near enough, that the car is within the recording radius (the camera's
    range) from SEEN_BEFORE frames before t_d on: there is a history to read."""
    checked = 0
    for seed in range(4):
        try:
            script, sim, _ = _run(RISKY, novel=novel, seed=seed)
        except Rejected as rejected:  # a scene placed too far is redrawn by the generator
            assert "beyond the camera's range" in str(rejected)
            continue
        car_id = sim.actor_id(script.risk[0])
        first = script.decision.frame - lookalike_obstacle.SEEN_BEFORE
        assert all(car_id in frame.actors for frame in sim.frames[first : script.decision.frame + 1]), seed
        checked += 1
    assert checked >= 3


def test_a_car_that_reaches_its_stall_point_stands_still():
    """Once the pulling car has reached its stall point it stands: no later command gives it a speed, so a
    frame it does not move from is recorded at speed 0 (seed 1 of the held-out ranges stalls before its
    commitment's last command)."""
    script, sim, _ = _run(RISKY, novel=True)
    car_id = sim.actor_id(script.risk[0])
    rows = [frame.actors.get(car_id) for frame in sim.frames]
    standing = [
        f
        for f in range(script.decision.frame, len(rows) - 1)
        if rows[f]
        and rows[f + 1]
        and np.hypot(rows[f + 1][0] - rows[f][0], rows[f + 1][1] - rows[f][1]) < 1e-9
    ]
    assert standing  # it stalls within the recording
    assert all(np.hypot(*rows[f][3:5]) == 0.0 for f in standing)
