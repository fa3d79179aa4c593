"""Look-alike families: matched before t_d, a gradual cue after it, labels from the cause, their plan."""

import hashlib
import json

import numpy as np
import pytest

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
    plan,
    split_of_index,
)
from torchrl_riskworld.data.labels import DEFAULT_CAUSAL  # noqa: E402
from torchrl_riskworld.data.metadata import annotations  # noqa: E402
from torchrl_riskworld.data.scenarios import interactive, lookalike, non_interactive  # noqa: E402
from torchrl_riskworld.data.scenarios.episode import ego_track, open_scene, recipes, replay  # noqa: E402
from torchrl_riskworld.data.scenarios.lookalike import NEGATIVE, RISKY, LookalikeParams, recipe  # noqa: E402
from torchrl_riskworld.data.scenarios.roads import LAYOUTS, Layout  # noqa: E402
from torchrl_riskworld.data.scenarios.script import Decision, Rejected, Script  # noqa: E402
from torchrl_riskworld.data.scenarios.scripted_motion import Ramp  # noqa: E402

HIGHWAY = Layout("highway", (("angle", 0), ("lanes", 3)))  # x along the road, y across it
INTERSECTION = LAYOUTS["intersection"][0]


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


def _novel_seed(family):
    # A seed whose test_novel intersection scene draws `family` (building a scene is cheap; no run).
    for seed in range(50):
        try:
            script, sim = open_scene(
                "interactive", INTERSECTION, seed, render=False, novel=True, benchmark="lookalike"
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
    ],
)
def test_the_branches_are_identical_up_to_t_d_and_part_after_it(layout, family, novel):
    seed = _novel_seed(family) if novel else 3
    runs = {branch: _run(layout, seed, branch, 150, novel=novel) for branch in (RISKY, NEGATIVE)}
    (risky, risky_sim), (negative, negative_sim) = runs[RISKY], runs[NEGATIVE]
    assert risky.family == negative.family == family
    t_d = risky.decision.frame
    assert (negative.decision.frame, negative.decision.branch) == (t_d, NEGATIVE)
    assert risky.decision.branch == RISKY and risky.decision.ramp == negative.decision.ramp
    assert risky.onset == t_d  # the ego's reaction is looked for from the decision on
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


def _annotate(module, branch, seed, frames):
    """Label a pedestrian scene of one branch with a type's rule, from its own counterfactual replays."""
    place = recipe("intersection", branch)
    script, sim = open_scene(
        "interactive", INTERSECTION, seed, render=False, place=place, num_frames=frames, novel=True
    )
    try:
        sim.run(frames)
    finally:
        sim.close()
    full = sim.to_clip()
    ids = [int(i) for i in full.get(("actors", "id"))[0].tolist()]
    risk_slots = [ids.index(sim.actor_id(obj)) for obj in script.risk]

    def counterfactual(**kwargs):
        return replay("interactive", INTERSECTION, seed, place=place, num_frames=frames, novel=True, **kwargs)

    return script, module.annotate(full, script, risk_slots, ego_track(sim), counterfactual, DEFAULT_CAUSAL)


@pytest.mark.parametrize(
    ("branch", "labelled", "refused", "why"),
    [
        (RISKY, interactive, non_interactive, "drives materially differently"),
        (NEGATIVE, non_interactive, interactive, "does not change the ego's behaviour"),
    ],
)
def test_labels_follow_the_cause_not_the_branch_name(branch, labelled, refused, why):
    """The risky branch is an interactive scene (the ego reacts after t_d), its negative twin a
    non-interactive one; each fails the other type's rule, as the replays decide."""
    seed = _novel_seed("pedestrian_steps_out_or_stops")
    script, event = _annotate(labelled, branch, seed, 140)
    if branch == RISKY:
        a, b = event.interval
        assert event.risk_objects == script.risk and script.decision.frame <= a < b  # it reacts after t_d
    else:
        assert event.interval is None and event.risk_objects == []
    with pytest.raises(Rejected, match=why):
        _annotate(refused, branch, seed, 140)


def test_the_held_out_family_is_drawn_only_for_test_novel():
    for table in (lookalike.HIGHWAY_FAMILIES, lookalike.INTERSECTION_FAMILIES):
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
    assert {j.scenario_type for j in jobs} == {"interactive", "non-interactive"} and len(jobs) == 20
    assert {j.family for j in jobs} == {"highway", "intersection", "roundabout"}
    assert all(j.benchmark == "lookalike" and j.split == split_of_index(j.index) for j in jobs)
    assert len({_job_name(j) for j in jobs}) == 20
    assert set(recipes("interactive", "lookalike")) == {"highway", "intersection", "roundabout"}
    with pytest.raises(ValueError, match="no collision clips"):
        recipes("collision", "lookalike")
    with pytest.raises(ValueError, match="unknown benchmark"):
        plan(2, 0, "bogus")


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


@pytest.mark.slow
def test_a_generated_lookalike_set(tmp_path):
    """One clip per type: each holds its family, branch and decision frame, and the set passes --check."""
    out = tmp_path / "lookalike"
    counts = generate(out, 1, seed=0, workers=1, render=False, progress=False, benchmark="lookalike")
    assert counts == {"skipped": 0, "written": 2}
    assert json.loads((out / "manifest.json").read_text())["benchmark"] == "lookalike"
    assert check(out) == []
    found = {a.scenario_type: a for a in annotations(out)}
    assert set(found) == {"interactive", "non-interactive"}
    for scenario_type, branch in lookalike.BRANCH_OF_TYPE.items():
        annotation = found[scenario_type]
        clip, _ = load_clip(out / "clips" / scenario_type / annotation.name)
        assert annotation.extra["branch"] == branch and annotation.extra["benchmark"] == "lookalike"
        assert annotation.extra["family"] in lookalike.HIGHWAY_FAMILIES  # clip 0: test split, a highway
        assert 1 <= annotation.extra["decision_frame"] <= annotation.extra["cue_end_frame"]
        assert annotation.extra["cue_end_frame"] <= clip.batch_size[0]
        # The decision actor is recorded in both branches, and is the risk actor of the risky one.
        row = annotation.extra["decision_frame"] - 1
        present = clip.get(keys.CLIP_ACTOR_PRESENT)[row]
        assert annotation.extra["decision_actor"] in clip.get(keys.CLIP_ACTOR_ID)[row][present].tolist()
    assert found["interactive"].extra["decision_actor"] == found["interactive"].risk_actor_ids[0]
    a, _ = found["interactive"].event_interval
    assert found["interactive"].extra["decision_frame"] <= a
    with pytest.raises(OutDirRefused, match="benchmark"):  # the default benchmark does not mix in
        generate(out, 1, seed=0, workers=1, render=False, progress=False)
