import json
import sys
from dataclasses import replace

import pytest
import torch

from tests.data.hand_clips import hand_clip, static
from tests.evaluation.rule_clips import closing, rule_dataset, with_camera
from torchrl_riskworld import keys
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.clip_format import save_clip
from torchrl_riskworld.data.generate import write_metadata
from torchrl_riskworld.evaluation import baselines
from torchrl_riskworld.evaluation.baselines import (
    KalmanBaseline,
    RandomBaseline,
    RangeBaseline,
    default_methods,
    flags_to_predictions,
    kalman_filter_window,
    left_out_note,
    main,
    predict,
    score,
)
from torchrl_riskworld.evaluation.rules import FutureReference, TTCRule
from torchrl_riskworld.testing import make_dummy_clip


def moving(x0, y0, vx, vy, T, dt=0.05, present=None):
    t = torch.arange(T, dtype=torch.float32) * dt
    xy = torch.stack((x0 + vx * t, y0 + vy * t), -1)
    return (xy, torch.tensor([[vx, vy]] * T), torch.ones(T, dtype=torch.bool) if present is None else present)


def test_range_flags_the_nearest_within_radius():
    clip = hand_clip([0.0, 0.0], [static(8.0, 0.0, 2), static(6.0, 4.0, 2), static(30.0, 0.0, 2)])
    # Nearest: the car at (6, 4), 7.2 m away.
    assert RangeBaseline(10.0).flags(clip).tolist() == [[False, True, False]] * 2
    assert not RangeBaseline(5.0).flags(clip).any()


def test_predictions_list_only_present_actors():
    absent = (torch.tensor([[5.0, 0.0], [5.0, 0.0]]), torch.zeros(2, 2), torch.tensor([False, True]))
    clip = hand_clip([0.0, 0.0], [absent, static(20.0, 0.0, 2)])
    predictions = flags_to_predictions(clip, RangeBaseline(10.0).flags(clip))
    assert predictions == {1: {"1": False}, 2: {"0": True, "1": False}}


def test_baselines_list_only_perceived_actors_and_all_present_ones_with_oracle():
    T = 4
    # Actor 0 is detected in the first two frames only, actor 1 in every frame; both are present throughout.
    clip = hand_clip([0.0] * T, [closing(12.0, -5.0, T), closing(30.0, -5.0, T, y=3.0)])
    detected = torch.tensor([[True, True]] * 2 + [[False, True]] * 2)
    with_camera(clip, detected)
    methods = [RandomBaseline(), RangeBaseline(10.0), KalmanBaseline(), TTCRule(), FutureReference()]
    for method in methods:
        listed = flags_to_predictions(clip, method.flags(clip, None), method.perception)
        assert [sorted(actors) for actors in listed.values()] == [["0", "1"]] * 2 + [["1"]] * 2, method.name
    for method in methods:
        oracle = replace(method, perception="oracle")
        listed = flags_to_predictions(clip, oracle.flags(clip, None), oracle.perception)
        assert all(sorted(actors) == ["0", "1"] for actors in listed.values()) and oracle.name.endswith(
            "[oracle]"
        )


def test_range_reads_the_detected_positions():
    # The camera sees actor 0 at 3 m (noise) where it truly is 30 m away: Range (5m) flags it under "camera"
    # only.
    clip = hand_clip([0.0], [static(30.0, 0.0, 1)])
    with_camera(clip, torch.tensor([[True]]), observed_xy=torch.tensor([[[3.0, 0.0]]]))
    assert RangeBaseline(5.0).flags(clip).tolist() == [[True]]
    assert RangeBaseline(5.0, perception="oracle").flags(clip).tolist() == [[False]]


def test_random_flags_one_actor_within_35m_reproducibly():
    T = 50
    clip = hand_clip([0.0] * T, [static(10.0, 0.0, T), static(20.0, 4.0, T), static(60.0, 0.0, T)])
    flags = RandomBaseline().flags(clip)
    assert (flags.sum(1) == 1).all() and not flags[:, 2].any()
    assert flags[:, 0].any() and flags[:, 1].any()
    assert torch.equal(flags, RandomBaseline().flags(clip))
    far = hand_clip([0.0], [static(40.0, 0.0, 1)])
    assert not RandomBaseline().flags(far).any()


def test_kalman_filter_recovers_constant_velocity():
    T = 20
    xy, _, present = moving(3.0, -2.0, 12.0, 1.5, T)
    pos, vel = kalman_filter_window(xy.unsqueeze(1), present.unsqueeze(1), 0.05)
    torch.testing.assert_close(vel[0], torch.tensor([12.0, 1.5]), atol=0.3, rtol=0)
    torch.testing.assert_close(pos[0], xy[-1], atol=0.1, rtol=0)
    never, _ = kalman_filter_window(xy.unsqueeze(1), torch.zeros(T, 1, dtype=torch.bool), 0.05)
    assert torch.isnan(never).all()


def test_kalman_flags_a_collision_course_not_a_passing_car():
    T = 40
    ego_x = [10.0 * 0.05 * t for t in range(T)]  # the ego at 10 m/s
    stopped_ahead = static(25.0, 0.0, T)  # reached in ~2 s: flagged once within 1.5 s
    passing = moving(-20.0, 4.0, 25.0, 0.0, T)  # overtakes in the next lane
    clip = hand_clip(ego_x, [stopped_ahead, passing])
    flags = KalmanBaseline().flags(clip)
    assert not flags[:, 1].any()
    assert not flags[:10, 0].any() and flags[-10:, 0].all()


def test_baselines_are_causal():
    clip, annotation = make_dummy_clip(
        num_frames=60, num_actors=6, generator=torch.Generator().manual_seed(1)
    )
    t = 30
    changed = clip.clone()
    for key in (keys.CLIP_ACTOR_XY, keys.CLIP_EGO_XY, keys.CLIP_ACTOR_VELOCITY):
        value = changed.get(key)
        value[t + 1 :] = torch.randn_like(value[t + 1 :]) * 30
    for baseline in (RangeBaseline(10.0), RandomBaseline(), KalmanBaseline(), TTCRule()):
        assert torch.equal(
            baseline.flags(clip, annotation)[: t + 1], baseline.flags(changed, annotation)[: t + 1]
        )


@pytest.fixture
def tiny_dataset(tmp_path):
    for index, scenario_type in enumerate(keys.SCENARIO_TYPES * 2):
        clip, annotation = make_dummy_clip(
            num_frames=40,
            num_actors=5,
            scenario_type=scenario_type,
            generator=torch.Generator().manual_seed(index),
            name=f"dummy-{index}_00000_s{index}_clear_",
        )
        annotation.split = "test" if index < 4 else "train"
        save_clip(tmp_path / "clips" / scenario_type / annotation.name, clip, annotation)
    write_metadata(tmp_path)
    return tmp_path


def test_predict_and_score(tiny_dataset):
    predictions = predict(RangeBaseline(10.0), tiny_dataset, split="test")
    assert all(len(scenarios) == 1 for scenarios in predictions.values())
    results = score(predictions, tiny_dataset)
    assert set(results) == {*keys.SCENARIO_TYPES, "all"}
    assert results["all"]["TP"] == sum(results[t]["TP"] for t in keys.SCENARIO_TYPES)
    assert 0.0 <= results["non-interactive"]["FA"] <= 1.0


def test_cli(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["--data", str(tiny_dataset), "--methods", "range10", "kalman", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert (
        "### test" in table
        and "test_novel" not in table
        and "| Range (10m) |" in table
        and "| Kalman |" in table
    )
    metrics = json.loads((out / "metrics.json").read_text())["splits"]
    assert set(metrics) == {"test"} and set(metrics["test"]) == {"Range (10m)", "Kalman"}
    assert json.loads((out / "test" / "kalman" / "collision.json").read_text())


def test_cli_fitted_rows_print_and_store_their_parameters(tmp_path, capsys):
    data = rule_dataset(tmp_path / "data")
    assert main(["--data", str(data), "--methods", "ttc", "future", "--out", str(tmp_path / "out")]) == 0
    table = capsys.readouterr().out
    assert "| TTC rule |" in table and "| Future-aware reference (reads the logged future) |" in table
    assert "- TTC rule: tau = 3.25 (chosen on val, where All F1 = 100.0 %)" in table
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())["splits"]["test"]
    assert metrics["TTC rule"]["parameters"]["tau"] == 3.25 and metrics["TTC rule"]["perception"] == "camera"
    assert metrics["TTC rule"]["all"]["f1"] == pytest.approx(0.5, abs=1e-4)  # rule_clips: TP 1, FP 2, FN 0


def test_cli_errors_are_one_line_and_exit_2(tiny_dataset, tmp_path, capsys):
    # No dataset; no clip in the split; no val split to fit the TTC rule on.
    for argv in (
        ["--data", str(tmp_path / "nowhere")],
        ["--data", str(tiny_dataset), "--split", "val"],
        ["--data", str(tiny_dataset), "--methods", "ttc"],
    ):
        with pytest.raises(
            SystemExit
        ) as exited:  # as `python -m torchrl_riskworld.evaluation.baselines` runs it
            run_main(main, argv, prog="baselines")
        err = capsys.readouterr().err
        assert exited.value.code == 2 and err.startswith("baselines: error: ") and err.count("\n") == 1, err


def test_without_scikit_learn_the_default_rows_leave_the_probes_out_and_say_so_last(
    monkeypatch, tmp_path, capsys
):
    monkeypatch.setitem(sys.modules, "sklearn", None)  # as if it were not installed
    assert "probe" not in default_methods() and left_out_note().startswith(
        "note: scikit-learn is not installed"
    )
    data = rule_dataset(tmp_path / "data")
    monkeypatch.setattr(baselines, "default_methods", lambda: ["ttc"])  # a quick default, the same note
    assert main(["--data", str(data), "--out", str(tmp_path / "out")]) == 0
    assert capsys.readouterr().err.splitlines()[-1] == left_out_note()


def test_earlier_baseline_results_are_not_replaced_without_force(tiny_dataset, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    with pytest.raises(FileExistsError, match="pass force=True"):
        main(["--data", str(tmp_path / "nowhere"), "--methods", "range10", "--out", str(out)])
    assert main(["--data", str(tiny_dataset), "--methods", "range10", "--out", str(out), "--force"]) == 0
    assert json.loads((out / "metrics.json").read_text())["splits"]
