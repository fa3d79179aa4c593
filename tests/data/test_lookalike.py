"""Look-alike families: matched before t_d, a gradual cue after it, labels from the cause, their plan."""

import hashlib
import json
import shutil
from collections import Counter

import numpy as np
import pytest
import torch

pytest.importorskip("highway_env")

from torchrl_riskworld import keys  # noqa: E402
from torchrl_riskworld.data.clip_format import load_clip  # noqa: E402
from torchrl_riskworld.data.dataset_check import check  # noqa: E402
from torchrl_riskworld.data.dataset_dir import IncompleteDatasetError, check_complete  # noqa: E402
from torchrl_riskworld.data.generate import run_generate  # noqa: E402
from torchrl_riskworld.data.generate_args import parse_args  # noqa: E402
from torchrl_riskworld.data.generation import (  # noqa: E402
    OutDirRefused,
    _job_name,
    generate,
    generation_units,
    plan,
    plan_of_manifest,
    shard_jobs,
    split_of_index,
)
from torchrl_riskworld.data.labels import DEFAULT_CAUSAL  # noqa: E402
from torchrl_riskworld.data.metadata import annotations  # noqa: E402
from torchrl_riskworld.data.scenarios import (  # noqa: E402
    interactive,
    lookalike,
    lookalike_obstacle,
    non_interactive,
)
from torchrl_riskworld.data.scenarios.benchmarks import (  # noqa: E402
    benchmark_types,
    manifest_road_families,
    planned_clips,
)
from torchrl_riskworld.data.scenarios.episode import ego_track, open_scene, recipes, replay  # noqa: E402
from torchrl_riskworld.data.scenarios.lookalike import (  # noqa: E402
    NEGATIVE,
    RISKY,
    ROAD_RECIPES,
    LookalikeParams,
    recipe,
)
from torchrl_riskworld.data.scenarios.roads import LAYOUTS, Layout  # noqa: E402
from torchrl_riskworld.data.scenarios.script import Decision, Rejected, Script  # noqa: E402
from torchrl_riskworld.data.scenarios.scripted_motion import Ramp  # noqa: E402
from torchrl_riskworld.data.scenarios.traffic import LANE_WIDTH  # noqa: E402

HIGHWAY = Layout("highway", (("angle", 0), ("lanes", 3)))  # x along the road, y across it
INTERSECTION = LAYOUTS["intersection"][0]
ROUNDABOUT = LAYOUTS["roundabout"][0]


def _run(layout, seed, branch, frames, *, novel=False, params=lookalike.DEFAULT_PARAMS):
    place = recipe(layout.family, branch, params)
    script, sim = open_scene(
        "interactive", layout, seed, render=False, place=place, num_frames=frames, novel=novel
    )
    try:
        sim.run(frames)
    finally:
        sim.close()
    return script, sim


def _risk_track(script, sim):
    """The risk actor's recorded (x, y, heading, vx, vy) per frame (None where it is not recorded)."""
    actor = sim.actor_id(script.risk[0])
    return [frame.actors[actor][:5] if actor in frame.actors else None for frame in sim.frames]


def _novel_seed(family, layout=INTERSECTION):
    # A seed whose test_novel scene on `layout` draws `family` (building a scene is cheap; no run).
    for seed in range(50):
        try:
            script, sim = open_scene(
                "interactive", layout, seed, render=False, novel=True, benchmark="lookalike"
            )
        except Rejected:  # the recipe refused this seed's timing
            continue
        sim.close()
        if script.family == family:
            return seed
    raise AssertionError(f"no test_novel scene drew {family}")


@pytest.mark.parametrize(
    ("layout", "family", "novel"),
    [
        (HIGHWAY, "cut_in_or_correct", False),
        (INTERSECTION, "left_turn_or_stop", False),
        (INTERSECTION, "pedestrian_steps_out_or_stops", True),
        (ROUNDABOUT, "enters_or_yields", False),
        (ROUNDABOUT, "enters_or_yields", True),
    ],
)
def test_the_branches_are_identical_up_to_t_d_and_part_after_it(layout, family, novel):
    seed = _novel_seed(family, layout) if novel else 3
    runs = {branch: _run(layout, seed, branch, 150, novel=novel) for branch in (RISKY, NEGATIVE)}
    (risky, risky_sim), (negative, negative_sim) = runs[RISKY], runs[NEGATIVE]
    assert risky.family == negative.family == family
    t_d = risky.decision.frame
    assert (negative.decision.frame, negative.decision.branch) == (t_d, NEGATIVE)
    assert risky.decision.branch == RISKY and risky.decision.ramp == negative.decision.ramp
    assert risky.onset == t_d  # the ego's reaction is looked for from the decision on
    # Both keep the same clip, drawn from t_d: where t_d sits in it tells nothing of the branch.
    first, last = risky.clip_window
    assert negative.clip_window == (first, last) and last - first + 1 == lookalike.CLIP_LENGTH
    low, high = lookalike.CLIP_CONTEXT
    assert low <= t_d - first <= high if first else t_d <= high  # clamped at the scene's first frame
    again, sim = open_scene(
        "interactive", layout, seed, render=False, place=recipe(layout.family, RISKY), novel=novel
    )
    sim.close()
    assert again.clip_window == (first, last)  # a replay of the seed keeps the same window
    # Every recorded actor and the ego, exactly, on every frame before t_d (same draws, same commands).
    for before in range(t_d):
        a, b = risky_sim.frames[before], negative_sim.frames[before]
        assert a.ego == b.ego and a.actors == b.actors, before
    # The risk actor's state parts after it.
    ramp = round(lookalike.DEFAULT_PARAMS.cue_ramp[1 if novel else 0][1] / 0.05)
    risky_track, negative_track = _risk_track(risky, risky_sim), _risk_track(negative, negative_sim)
    later = range(t_d, min(t_d + ramp + 20, 150))
    assert any(risky_track[f] != negative_track[f] for f in later)


def test_a_completed_and_a_corrected_cut_in_drift_apart_gradually():
    """Before t_d the neighbour drifts towards the ego's lane; after it the lateral speeds part over the
    cue's ramp, never in one step."""
    seed = 3
    (risky, risky_sim), (negative, negative_sim) = (_run(HIGHWAY, seed, b, 150) for b in (RISKY, NEGATIVE))
    t_d = risky.decision.frame
    lateral = {
        branch: np.array([row[4] if row else np.nan for row in _risk_track(script, sim)])
        for branch, (script, sim) in ((RISKY, (risky, risky_sim)), (NEGATIVE, (negative, negative_sim)))
    }
    toward = np.sign(lateral[RISKY][t_d - 1])
    assert abs(lateral[RISKY][t_d - 1]) > 0.15  # it already drifts towards the ego's lane at t_d
    gap = np.abs(lateral[RISKY] - lateral[NEGATIVE])
    assert gap[t_d] < 0.1  # no jump at the decision
    assert np.nanmax(gap[t_d : t_d + 40]) > 0.8  # but more than 0.8 m/s apart within 2 s
    for branch in (RISKY, NEGATIVE):
        steps = np.abs(np.diff(lateral[branch][t_d - 1 : t_d + 40]))
        assert np.nanmax(steps) < 0.2, branch  # per frame [m/s]: a ramp, not a step
    assert toward * lateral[RISKY][t_d + 30] > toward * lateral[RISKY][t_d - 1]  # it completes
    assert toward * lateral[NEGATIVE][t_d + 30] < 0  # it steers back


def test_a_cut_in_cue_leaves_the_present_open_then_commits_and_the_correction_is_not_followed():
    """Over the cue's ramp the neighbour's lateral speed changes by the cue only (at most 0.25 m/s each
    way), so across scenes the speeds both branches reach at the cue's end overlap; after it the branch
    commits (the cut-in crosses into the ego's lane, the correction returns to its lane centre or, begun
    beyond it away from the ego, holds its offset, so that once committed it moves towards the ego by no
    more than lane keeping's settling); the correcting twin never comes within a lane's half plus
    highway-env's 1 m margin of the ego's lane centre, where the ego would follow it."""
    reached = {RISKY: [], NEGATIVE: []}
    for seed in (3, 4, 5, 7, 8):
        runs = {branch: _run(HIGHWAY, seed, branch, 200) for branch in (RISKY, NEGATIVE)}
        decision = runs[RISKY][0].decision
        t_d, end = decision.frame, decision.cue_end
        across = {}  # the neighbour's recorded offset from the ego across the road (HIGHWAY: along y)
        for branch, (script, sim) in runs.items():
            rows = zip(_risk_track(script, sim), sim.frames, strict=True)
            across[branch] = np.array([row[1] - frame.ego[1] for row, frame in rows])
        toward = -np.sign(across[RISKY][t_d])  # the sign of a move towards the ego's lane centre
        speed = {branch: toward * np.diff(offset) / 0.05 for branch, offset in across.items()}
        for branch in (RISKY, NEGATIVE):
            reached[branch].append(float(speed[branch][end - 1]))
        parted = speed[RISKY][t_d - 1 : end] - speed[NEGATIVE][t_d - 1 : end]
        assert np.abs(parted).max() < 0.65, seed  # 2 x 0.25 m/s and the steering's lag
        assert np.abs(across[RISKY][end + 3 * lookalike.SETTLE]) < LANE_WIDTH / 2, seed  # in the ego's lane
        assert abs(abs(across[NEGATIVE][-1]) - LANE_WIDTH) < 0.6, seed  # on (or held near) its lane centre
        # Once committed, the correcting twin moves towards the ego's lane no more than lane keeping settles
        # (a correction begun beyond its lane centre holds its offset).
        after = across[NEGATIVE][end + lookalike.SETTLE :]
        assert (np.abs(after[0]) - np.abs(after)).max() < 0.3, seed
        near = LANE_WIDTH / 2 + lookalike.LANE_MARGIN
        assert np.abs(across[NEGATIVE]).min() > near, seed
    assert max(reached[NEGATIVE]) > min(reached[RISKY])  # the present speed does not tell the branch
    # Seed 6's correcting twin would come within 3 m of the ego's lane centre: the scene is drawn again, in
    # both branches (the check reads shared draws only).
    for branch in (RISKY, NEGATIVE):
        with pytest.raises(Rejected, match="correcting twin"):
            _run(HIGHWAY, 6, branch, 200)


def test_a_cue_eases_in_and_out_over_its_ramp():
    """The branch's command leaves the shared value with zero slope (minimum jerk): a tenth of the change
    after a quarter of the ramp, half at its middle, all at its end, and flat after it."""
    decision = Decision(onset=10, frame=30, ramp=20, branch=RISKY)
    shared = Ramp(((10, 0.0), (20, 0.4), (30, 0.4)))
    command = lookalike.eased(decision, shared, 1.4)
    assert command(29) == command(30) == pytest.approx(0.4)
    change = [(command(30 + k) - 0.4) / 1.0 for k in (5, 10, 20, 30)]
    assert change[0] < 0.12 and change[1] == pytest.approx(0.5, abs=0.02)
    assert change[2] == change[3] == pytest.approx(1.0)
    steps = np.diff([command(f) for f in range(30, 51)])
    assert steps[0] < steps[9] > steps[-1]  # slow, fast, slow


def test_the_branch_is_one_more_draw_and_follows_its_probability():
    always = LookalikeParams(risky_probability=1.0)
    never = LookalikeParams(risky_probability=0.0)
    for params, branch in ((always, RISKY), (never, NEGATIVE)):
        script, sim = open_scene(
            "interactive", INTERSECTION, 4, render=False, place=recipe("intersection", None, params)
        )
        sim.close()
        assert script.decision.branch == branch
    # A drawn branch gives the very scene of the same branch given: the draw is made either way.
    drawn, sim = open_scene("interactive", INTERSECTION, 4, render=False, place=recipe("intersection"))
    sim.close()
    given, sim2 = open_scene(
        "interactive", INTERSECTION, 4, render=False, place=recipe("intersection", drawn.decision.branch)
    )
    sim2.close()
    assert drawn.decision == given.decision
    assert [tuple(v.position) for v in drawn.road.vehicles] == [
        tuple(v.position) for v in given.road.vehicles
    ]
    with pytest.raises(ValueError, match="risky_probability"):
        LookalikeParams(risky_probability=1.5)


def test_ramp_interpolates_and_holds():
    ramp = Ramp(((10, 0.0), (20, 1.0))).then((40, -1.0))
    assert [ramp(f) for f in (0, 15, 20, 30, 50)] == [0.0, 0.5, 1.0, 0.0, -1.0]
    with pytest.raises(ValueError, match="increasing"):
        Ramp(((5, 0.0), (1, 1.0)))


def _annotate(module, branch, seed, frames, layout=INTERSECTION, novel=True):
    """Label a scene of one branch with a type's rule, from its own counterfactual replays (by default the
    held-out pedestrian family's intersection)."""
    place = recipe(layout.family, branch)
    script, sim = open_scene(
        "interactive", layout, seed, render=False, place=place, num_frames=frames, novel=novel
    )
    try:
        sim.run(script.run_frames)  # long enough to hold the clip's window, as in generation
    finally:
        sim.close()
    full = sim.to_clip()
    ids = [int(i) for i in full.get(("actors", "id"))[0].tolist()]
    risk_slots = [ids.index(sim.actor_id(obj)) for obj in script.risk]

    def counterfactual(**kwargs):
        return replay("interactive", layout, seed, place=place, num_frames=frames, novel=novel, **kwargs)

    return script, module.annotate(full, script, risk_slots, ego_track(sim), counterfactual, DEFAULT_CAUSAL)


@pytest.mark.parametrize(
    ("branch", "labelled", "refused", "why"),
    [
        (RISKY, interactive, non_interactive, "drives materially differently"),
        (NEGATIVE, non_interactive, interactive, "does not change the ego's behaviour"),
    ],
)
@pytest.mark.parametrize("road", ["intersection", "roundabout"])
def test_labels_follow_the_cause_not_the_branch_name(branch, labelled, refused, why, road):
    """The risky branch is an interactive scene (the ego reacts after t_d), its negative twin a
    non-interactive one; each fails the other type's rule, as the replays decide (a pedestrian that steps
    out or stops; a car that enters the ring or yields)."""
    if road == "intersection":
        seed, scene = _novel_seed("pedestrian_steps_out_or_stops"), {}
    else:
        seed, scene = 2, {"layout": ROUNDABOUT, "novel": False}
    script, event = _annotate(labelled, branch, seed, 160, **scene)
    assert event.window == script.clip_window  # the clip is the one drawn from t_d, in either branch
    if branch == RISKY:
        a, b = event.interval
        assert event.risk_objects == script.risk and script.decision.frame <= a < b  # it reacts after t_d
    else:
        assert event.interval is None and event.risk_objects == []
    with pytest.raises(Rejected, match=why):
        _annotate(refused, branch, seed, 160, **scene)


def test_a_risky_scene_whose_reaction_falls_after_the_clip_is_redrawn(monkeypatch):
    # A window ending 10-30 frames after t_d, before the ego reacts to the car entering the ring.
    monkeypatch.setattr(lookalike, "CLIP_LENGTH", 70)
    with pytest.raises(Rejected, match="strongest reaction falls after the clip's end"):
        _annotate(interactive, RISKY, 2, 160, layout=ROUNDABOUT, novel=False)


def test_a_car_entering_the_roundabout_cuts_in_ahead_of_the_ego_and_a_yielding_one_stops_off_the_ring():
    """Both slow on the approach up to t_d; the entering car is on the ring before the ego reaches the
    merge point, the yielding one stops at its yield line, more than 4 m off the ring's centre line, and
    its speed eases to zero over the cue (no jump at t_d)."""
    seed, frames = 3, 180
    runs = {branch: _run(ROUNDABOUT, seed, branch, frames) for branch in (RISKY, NEGATIVE)}
    radius = ROUNDABOUT.param("radius")
    tracks = {branch: _risk_track(*run) for branch, run in runs.items()}
    t_d = runs[RISKY][0].decision.frame
    speed = {
        branch: np.array([np.hypot(r[3], r[4]) if r else np.nan for r in t]) for branch, t in tracks.items()
    }
    first = int(np.flatnonzero(~np.isnan(speed[RISKY]))[0])  # recorded once within 50 m of the ego
    assert first <= t_d - 5 and speed[RISKY][t_d - 1] < speed[RISKY][first]  # slowing before t_d
    stopped = tracks[NEGATIVE][-1]
    assert speed[NEGATIVE][-1] < 0.05
    assert np.hypot(stopped[0], stopped[1]) - radius > 4.0  # at its yield line, off the ring
    steps = np.abs(np.diff(speed[NEGATIVE][t_d - 1 : t_d + 40]))
    assert np.nanmax(steps) < 0.5  # per frame [m/s]: a stop eased in, not a step
    entered = [r is not None and abs(np.hypot(r[0], r[1]) - radius) < 1.0 for r in tracks[RISKY]]
    assert any(entered[t_d:]) and not any(entered[:t_d])  # on the ring only after its decision
    script, sim = runs[RISKY]
    first_on_ring = entered.index(True)
    ego = np.array(sim.frames[first_on_ring].ego[:2])
    lane = script.road.network.get_lane(("ex", "ee", 0))
    merge = np.array(lane.position(lane.length, 0.0)) * (1.0, -1.0)  # recorded with y up, highway-env's down
    assert np.linalg.norm(ego - merge) > 5.0  # the ego has not reached the merge point yet


def test_the_held_out_family_is_drawn_only_for_test_novel():
    for table in (lookalike.HIGHWAY_FAMILIES, lookalike.INTERSECTION_FAMILIES, lookalike.ROUNDABOUT_FAMILIES):
        assert not lookalike.HELD_OUT & set(table)
    assert lookalike.HELD_OUT <= set(lookalike.INTERSECTION_NOVEL)
    # and its ranges: t_d comes 0.8-1.6 s after the onset and the cue ramps over 0.5-1.5 s in training
    # scenes, 0.5-0.8 s and 1.5-2.0 s in test_novel ones
    for novel, (delay, ramp) in ((False, ((0.8, 1.6), (0.5, 1.5))), (True, ((0.5, 0.8), (1.5, 2.0)))):
        for seed in range(20):
            script = Script(INTERSECTION, np.random.default_rng(seed), 10, place=lambda s: None, novel=novel)
            decision = lookalike.decide(script, lookalike.DEFAULT_PARAMS, None)
            assert delay[0] - 0.05 <= (decision.frame - decision.onset) * 0.05 <= delay[1] + 0.05
            assert ramp[0] - 0.05 <= decision.ramp * 0.05 <= ramp[1] + 0.05


#: Fingerprints of default scenes and of the default plan, taken before the look-alike benchmark existed:
#: its clips must not change for a given seed.
DEFAULT_SCENES = {
    ("interactive", "highway", 7): "7f022c4678424683",
    ("non-interactive", "intersection", 3): "372ca2628d24e23b",
    ("collision", "roundabout", 5): "5e9709217e5ad9fd",
    ("obstacle", "merge", 2): "2bd094b8c034c905",
}
DEFAULT_PLAN_10_SEED_0 = "e0b3b9ed38934828"


def _fingerprint(scenario_type, layout, seed):
    script, sim = open_scene(scenario_type, layout, seed, render=False)
    try:
        state = [
            script.family,
            script.onset,
            sorted(script.triggers),
            round(float(script.ego.perception_range), 6),
        ]
        for v in [*script.road.vehicles, *script.road.objects]:
            values = (*v.position, v.heading, getattr(v, "speed", 0.0), v.LENGTH)
            state.append([type(v).__name__, *[round(float(x), 6) for x in values]])
        state.append(float(script.rng.random()))
    finally:
        sim.close()
    return hashlib.sha256(json.dumps(state).encode()).hexdigest()[:16]


@pytest.mark.parametrize(("scenario_type", "family", "seed"), list(DEFAULT_SCENES))
def test_a_default_scene_is_unchanged(scenario_type, family, seed):
    assert (
        _fingerprint(scenario_type, LAYOUTS[family][0], seed) == DEFAULT_SCENES[scenario_type, family, seed]
    )


def test_the_default_plan_is_unchanged_and_the_lookalike_plan_holds_its_types():
    rows = [
        (j.scenario_type, j.index, j.family, j.layout_index, j.seed, j.split, _job_name(j))
        for j in plan(10, 0)
    ]
    assert hashlib.sha256(repr(rows).encode()).hexdigest()[:16] == DEFAULT_PLAN_10_SEED_0
    jobs = plan(10, 0, "lookalike")
    counts = Counter(j.scenario_type for j in jobs)
    assert counts == {"interactive": 10, "obstacle": 10, "non-interactive": 20}  # a negative twin each
    assert {j.family for j in jobs} == {"highway", "intersection", "roundabout"}
    assert {j.family for j in jobs if j.scenario_type == "obstacle"} == {"highway"}
    assert all(j.benchmark == "lookalike" and j.split == split_of_index(j.pair[1]) for j in jobs)
    assert len({_job_name(j) for j in jobs}) == 40
    # Paired: a pair's two clips share their scene's seed, layout and split; no two pairs share one.
    units = generation_units(jobs)
    assert [len(unit) for unit in units] == [2] * 20
    for risky, negative in units:
        assert risky.scenario_type == risky.pair[0] and negative.scenario_type == "non-interactive"
        assert risky.pair_seed == negative.pair_seed is not None and risky.seed != negative.seed
        assert (risky.family, risky.layout_index, risky.split) == (
            negative.family,
            negative.layout_index,
            negative.split,
        )
    assert len({j.pair_seed for j in jobs}) == 20
    assert all(j.pair_seed is None for j in plan(10, 0))
    assert all(j.pair_seed is None for j in plan(10, 0, "lookalike", paired=False))
    with pytest.raises(ValueError, match="does not pair"):
        plan(2, 0, paired=True)
    # A shard never splits a pair, and the shards' union is the plan.
    shards = [shard_jobs(jobs, (i, 3)) for i in (1, 2, 3)]
    assert sorted(map(repr, (j for shard in shards for j in shard))) == sorted(map(repr, jobs))
    for shard in shards:
        assert all(sum(j.pair == job.pair for j in shard) == 2 for job in shard)
    # A set of the plan before the obstacle family (its manifest records no types): the same interactive
    # pairs, clip for clip.
    earlier = plan(10, 0, "lookalike", types=("interactive", "non-interactive"))
    assert {repr(j) for j in earlier} == {repr(j) for j in jobs if j.pair[0] == "interactive"}
    assert set(recipes("obstacle", "lookalike")) == {"highway"}
    assert set(recipes("interactive", "lookalike")) == {"highway", "intersection", "roundabout"}
    with pytest.raises(ValueError, match="no collision clips"):
        recipes("collision", "lookalike")
    with pytest.raises(ValueError, match="unknown benchmark"):
        plan(2, 0, "bogus")


def test_a_set_is_planned_with_the_road_families_its_manifest_records():
    """A look-alike set written before the roundabout family joined (its manifest records no road
    families) is checked against its own two-family plan; a new one records its three."""
    assert manifest_road_families({"benchmark": "lookalike"}) == ("highway", "intersection")
    assert manifest_road_families({"benchmark": "lookalike", "road_families": ["roundabout"]}) == (
        "roundabout",
    )
    assert manifest_road_families({"clips_per_type": 3}) is None  # a default set: the default plan
    earlier = plan(6, 0, "lookalike", manifest_road_families({"benchmark": "lookalike"}))
    assert {j.family for j in earlier} == {"highway", "intersection"}
    # The same clips as the two-family plan always gave, clip for clip.
    two = [(j.scenario_type, j.index, j.family, j.seed) for j in earlier]
    assert two == [
        (j.scenario_type, j.index, j.family, j.seed)
        for j in plan(6, 0, "lookalike", ("highway", "intersection"))
    ]
    for bad in ("roundabout", [], [1]):
        with pytest.raises(ValueError, match="road_families"):
            manifest_road_families({"benchmark": "lookalike", "road_families": bad})


def test_resuming_a_set_of_the_earlier_plan_is_refused_and_says_why(tmp_path):
    earlier = {"clips_per_type": 4, "seed": 0, "render": False, "lead": 0, "benchmark": "lookalike"}
    earlier["generator"] = "torchrl_riskworld.data.generate"
    (tmp_path / "manifest.json").write_text(json.dumps(earlier))
    (tmp_path / "clips").mkdir()
    with pytest.raises(
        OutDirRefused, match=r"earlier road families \(highway, intersection; this version plans"
    ):
        generate(tmp_path, 4, seed=0, workers=1, render=False, progress=False, benchmark="lookalike")


def test_resuming_an_unpaired_set_is_refused_and_says_why(tmp_path):
    earlier = {"clips_per_type": 4, "seed": 0, "render": False, "lead": 0, "benchmark": "lookalike"}
    earlier |= {"generator": "torchrl_riskworld.data.generate", "road_families": list(ROAD_RECIPES)}
    (tmp_path / "manifest.json").write_text(json.dumps(earlier))
    (tmp_path / "clips").mkdir()
    with pytest.raises(OutDirRefused, match=r"planned with unpaired clips \(this version draws"):
        generate(tmp_path, 4, seed=0, workers=1, render=False, progress=False, benchmark="lookalike")
    # Its own plan, unpaired, is what --check compares it with.
    assert all(job.pair_seed is None for job in plan_of_manifest(earlier))
    assert all(job.pair_seed is not None for job in plan_of_manifest(earlier | {"pairs": True}))
    with pytest.raises(ValueError, match="pairs"):
        plan_of_manifest(earlier | {"pairs": "yes"})


def test_resuming_a_set_of_the_two_type_plan_is_refused_and_it_reads_as_that_plan(tmp_path):
    earlier = {"clips_per_type": 4, "seed": 0, "render": False, "lead": 0, "benchmark": "lookalike"}
    earlier |= {"generator": "torchrl_riskworld.data.generate", "road_families": list(ROAD_RECIPES)}
    earlier |= {"pairs": True}  # written before the obstacle family: no types
    (tmp_path / "manifest.json").write_text(json.dumps(earlier))
    (tmp_path / "clips").mkdir()
    with pytest.raises(OutDirRefused, match=r"over its earlier types \(interactive, non-interactive; this"):
        generate(tmp_path, 4, seed=0, workers=1, render=False, progress=False, benchmark="lookalike")
    assert {job.scenario_type for job in plan_of_manifest(earlier)} == {"interactive", "non-interactive"}
    assert (
        planned_clips(earlier) == 8
        and planned_clips(earlier | {"types": list(benchmark_types("lookalike"))}) == 16
    )
    with pytest.raises(ValueError, match="types"):
        plan_of_manifest(earlier | {"types": ["collision"]})


def test_an_unfinished_lookalike_set_names_its_benchmark(tmp_path):
    manifest = {"clips_per_type": 4, "seed": 0, "render": False, "lead": 0, "benchmark": "lookalike"}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(IncompleteDatasetError, match=r"0 of 8 clips.*--no-render --benchmark lookalike"):
        check_complete(tmp_path)


def test_the_benchmark_option():
    assert parse_args(["--out", "x"]).benchmark == "default"
    assert parse_args(["--out", "x", "--benchmark", "lookalike"]).benchmark == "lookalike"
    with pytest.raises(SystemExit) as exit_:
        parse_args(["--out", "x", "--benchmark", "bogus"])
    assert exit_.value.code == 2
    with pytest.raises(ValueError, match="--benchmark goes with --out"):
        run_generate(parse_args(["--check", "x", "--benchmark", "lookalike"]))


def _same_before(a, b, rows):
    """Clips ``a`` and ``b`` hold the same ego and the same actors (by id), every recorded and perceived
    value, on their first ``rows`` frames; an actor only one of them holds is absent there."""
    assert rows > 0 and a.batch_size == b.batch_size
    for key in (keys.CLIP_EGO_XY, keys.CLIP_EGO_HEADING, keys.CLIP_EGO_SPEED):
        assert torch.equal(a.get(key)[:rows], b.get(key)[:rows]), key
    ids = [clip.get(keys.CLIP_ACTOR_ID)[0].tolist() for clip in (a, b)]
    for actor in set(ids[0]) | set(ids[1]):
        held = [(clip, i.index(actor)) for clip, i in zip((a, b), ids, strict=True) if actor in i]
        if len(held) == 1:
            clip, slot = held[0]
            assert not clip.get(keys.CLIP_ACTOR_PRESENT)[:rows, slot].any(), actor
            continue
        for key in (
            keys.CLIP_ACTOR_PRESENT,
            keys.CLIP_ACTOR_XY,
            keys.CLIP_ACTOR_HEADING,
            keys.CLIP_ACTOR_VELOCITY,
            keys.CLIP_ACTOR_DETECTED,
            keys.CLIP_ACTOR_OBSERVED_XY,
            keys.CLIP_ACTOR_OBSERVED_VELOCITY,
        ):
            (x, i), (y, j) = held
            assert torch.equal(x.get(key)[:rows, i], y.get(key)[:rows, j]), (actor, key)


@pytest.mark.slow
def test_a_generated_lookalike_set(tmp_path):
    """One clip per risky type and its negative twin: each holds its family, branch and decision frame, the
    twins are the same up to t_d, and the set passes --check."""
    out = tmp_path / "lookalike"
    counts = generate(out, 1, seed=0, workers=1, render=False, progress=False, benchmark="lookalike")
    assert counts == {"skipped": 0, "written": 4}
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["benchmark"] == "lookalike" and manifest["pairs"] is True
    assert manifest["road_families"] == ["highway", "intersection", "roundabout"]
    assert manifest["types"] == ["interactive", "obstacle", "non-interactive"]
    assert check(out) == []
    by_name = {a.name: a for a in annotations(out)}
    risky = {a.scenario_type: a for a in by_name.values() if a.scenario_type != "non-interactive"}
    assert set(risky) == {"interactive", "obstacle"} and len(by_name) == 4
    families = {"interactive": lookalike.HIGHWAY_FAMILIES, "obstacle": {lookalike_obstacle.FAMILY: 1.0}}
    for scenario_type, annotation in risky.items():
        negative = by_name[annotation.extra["pair"]]
        assert negative.scenario_type == "non-interactive" and negative.extra["pair"] == annotation.name
        for clip_annotation, branch in ((annotation, RISKY), (negative, NEGATIVE)):
            clip, _ = load_clip(out / "clips" / clip_annotation.scenario_type / clip_annotation.name)
            extra = clip_annotation.extra
            assert extra["branch"] == branch and extra["benchmark"] == "lookalike"
            assert extra["family"] in families[scenario_type]  # clip 0: test split, a highway
            assert 1 <= extra["decision_frame"] <= extra["cue_end_frame"] <= clip.batch_size[0]
            # t_d lies CLIP_CONTEXT frames into the clip (fewer where t_d comes earlier into the scene).
            assert 31 <= extra["decision_frame"] <= lookalike.CLIP_CONTEXT[1] + 1
            assert clip.batch_size[0] == lookalike.CLIP_LENGTH
            # The decision actor is recorded in both branches.
            row = extra["decision_frame"] - 1
            present = clip.get(keys.CLIP_ACTOR_PRESENT)[row]
            assert extra["decision_actor"] in clip.get(keys.CLIP_ACTOR_ID)[row][present].tolist()
        # The risky clip's decision actor is its risk actor, labelled from t_d on; the twins are one scene's
        # two branches: the same up to t_d, camera detections included.
        assert annotation.extra["decision_actor"] == annotation.risk_actor_ids[0]
        assert annotation.extra["decision_frame"] <= annotation.event_interval[0]
        assert annotation.extra["scene_seed"] == negative.extra["scene_seed"]
        assert annotation.layout_id == negative.layout_id
        assert annotation.extra["decision_frame"] == negative.extra["decision_frame"]
        clips = [load_clip(out / "clips" / a.scenario_type / a.name)[0] for a in (annotation, negative)]
        _same_before(*clips, annotation.extra["decision_frame"] - 1)
    # A pair missing one clip is generated whole again, and the clip written is the one it had.
    negative = by_name[risky["obstacle"].extra["pair"]]
    path = out / "clips" / "non-interactive" / negative.name
    written = {f.relative_to(path): f.read_bytes() for f in path.rglob("*") if f.is_file()}
    shutil.rmtree(path)
    counts = generate(out, 1, seed=0, workers=1, render=False, progress=False, benchmark="lookalike")
    assert counts == {"skipped": 3, "written": 1}
    assert {f.relative_to(path): f.read_bytes() for f in path.rglob("*") if f.is_file()} == written
    with pytest.raises(OutDirRefused, match="benchmark"):  # the default benchmark does not mix in
        generate(out, 1, seed=0, workers=1, render=False, progress=False)


def test_the_check_reports_twins_that_are_not_one_scenes_two_branches():
    from torchrl_riskworld.data.clip_annotation import ClipAnnotation
    from torchrl_riskworld.data.dataset_check import _check_pairs

    def clip(name, pair, branch, **changes):
        extra = {"pair": pair, "branch": branch, "scene_seed": 7, "decision_frame": 50, "family": "f"}
        risky = branch == "risky"
        return ClipAnnotation(
            name=name,
            scenario_type="interactive" if risky else "non-interactive",
            risk_actor_ids=[3] if risky else [],
            event_interval=[50, 90] if risky else None,
            layout_id="L",
            split="test",
            extra={**extra, **changes},
        )

    good = {"a": clip("a", "b", "risky"), "b": clip("b", "a", "negative")}
    assert _check_pairs(good) == []
    assert _check_pairs({"a": good["a"]}) == []  # a missing twin: the plan check reports it
    # One-way: b names a, but a names a clip that is not there.
    (one_way,) = _check_pairs({"a": clip("a", "c", "risky"), "b": good["b"]})
    assert "b / a" in one_way and "it names another clip" in one_way
    bad = {"a": good["a"], "b": clip("b", "a", "negative", decision_frame=51, scene_seed=8)}
    (problem,) = _check_pairs(bad)
    assert "a / b" in problem and "scene_seed, decision_frame" in problem
    assert "branch" in _check_pairs({"a": good["a"], "b": clip("b", "a", "risky")})[0]


def test_a_pair_whose_second_clip_fails_to_save_reports_each_clip_once(tmp_path, monkeypatch):
    """One result per clip to write: the saved one ``ok``, the other ``error`` (the parent counts them)."""
    import queue

    from torchrl_riskworld.data import generation

    risky, negative = generation_units(plan(1, 0, "lookalike"))[0]
    made = {
        job.scenario_type: (None, type("A", (), {"name": _job_name(job), "split": None})())
        for job in (risky, negative)
    }
    saved = []

    def save(directory, clip, annotation):
        if saved:
            raise OSError("disk full")
        saved.append(directory)

    monkeypatch.setattr(generation, "_generate_unit", lambda unit, render, lead: made)
    monkeypatch.setattr(generation, "save_clip", save)
    monkeypatch.setattr(generation, "_die_with_parent", lambda: None)
    monkeypatch.setattr(generation.signal, "signal", lambda *args: None)
    monkeypatch.setattr(generation.torch, "set_num_threads", lambda n: None)
    results = queue.Queue()
    generation._run_jobs([([risky, negative], [risky, negative])], str(tmp_path), False, results)
    reported = [results.get_nowait() for _ in range(results.qsize())]
    assert [(status, kind) for status, kind, *_ in reported] == [
        ("ok", "interactive"),
        ("error", "non-interactive"),
    ]
    assert "disk full" in reported[1][2]
