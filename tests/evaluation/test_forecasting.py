"""Forecasting metrics, baselines, bootstrap and rows (evaluation.forecasting and its two helper modules)."""

import math

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.evaluation.forecast_baselines import (
    KalmanSettings,
    constant_velocity,
    constant_velocity_given_ego_future,
    kalman_track,
    zero_motion,
)
from torchrl_riskworld.evaluation.forecast_metrics import (
    bootstrap_weights,
    clip_bootstrap,
    displacement_errors,
    min_distance_error,
    sampled_errors,
    time_to_risk_errors,
    true_time_to_risk,
)
from torchrl_riskworld.evaluation.forecasting import (
    METHODS,
    ForecastRows,
    TrainStatistics,
    collect_rows,
    fit_train_statistics,
    metric_names,
    score_forecasts,
)
from torchrl_riskworld.evaluation.predict import NonFiniteScoreError
from torchrl_riskworld.evaluation.tables import forecast_tables
from torchrl_riskworld.testing import make_dummy_dataset, randomize_residual

DT = 0.05
ALL = torch.ones(1, 6, dtype=torch.bool)


def along_x(errors):
    # one row whose prediction is `errors[k]` metres ahead of the truth at step k + 1
    errors = torch.as_tensor(errors, dtype=torch.float32)
    target = torch.randn(1, len(errors), 2, generator=torch.Generator().manual_seed(0))
    return target + torch.stack((errors, torch.zeros_like(errors)), -1)[None], target


# --- displacement errors: closed forms and row rules -------------------------------------------------------


def test_a_constant_offset_of_one_metre_gives_ade_and_fde_of_one():
    pred, target = along_x([1.0] * 6)
    ade, fde = displacement_errors(pred, target, ALL, (1, 3, 6))
    assert ade[0].tolist() == pytest.approx([1.0, 1.0, 1.0]) and fde[0].tolist() == pytest.approx([1.0] * 3)


def test_a_linearly_growing_error_gives_ade_its_mean_and_fde_its_last_value():
    pred, target = along_x([0.5 * k for k in range(1, 7)])  # 0.5 m per step
    ade, fde = displacement_errors(pred, target, ALL, (1, 4, 6))
    assert ade[0].tolist() == pytest.approx([0.5, 0.5 * 2.5, 0.5 * 3.5])  # mean of 1..T is (T + 1) / 2
    assert fde[0].tolist() == pytest.approx([0.5, 2.0, 3.0])


def test_a_horizon_counts_only_rows_logged_there_fde_or_all_the_way_ade():
    pred, target = along_x([1.0] * 6)
    pred, target = pred.expand(3, 6, 2), target.expand(3, 6, 2)
    mask = torch.tensor(
        [
            [True] * 6,  # logged throughout
            [True, False, True, True, True, True],  # a gap at step 2: ADE from 2 on does not count, FDE does
            [True, True, True, False, False, False],  # the clip ends after step 3
        ]
    )
    ade, fde = displacement_errors(pred, target, mask, (1, 3, 6))
    counted_ade, counted_fde = ~ade.isnan(), ~fde.isnan()
    assert counted_ade.tolist() == [[True, True, True], [True, False, False], [True, True, False]]
    assert counted_fde.tolist() == [[True, True, True], [True, True, True], [True, True, False]]
    with pytest.raises(ValueError, match="steps must lie in 1..H"):
        displacement_errors(pred, target, mask, (7,))


def test_garbage_under_the_mask_is_never_read():
    pred, target = along_x([1.0] * 6)
    pred[0, 3:] = math.nan
    mask = torch.tensor([[True, True, True, False, False, False]])
    ade, fde = displacement_errors(pred, target, mask, (3,))
    assert ade.item() == pytest.approx(1.0) and fde.item() == pytest.approx(1.0)


# --- the baselines on tracks they model exactly ------------------------------------------------------------


def test_constant_velocity_on_an_exactly_constant_velocity_track_has_zero_error():
    xy, v = torch.tensor([[20.0, -3.0]]), torch.tensor([[-8.0, 1.5]])
    k = torch.arange(1, 61, dtype=torch.float32)
    target = xy[:, None] + (k * DT)[None, :, None] * v[:, None]  # [1, 60, 2]
    ade, fde = displacement_errors(
        constant_velocity(xy, v, horizon=60, dt=DT), target, ALL.new_ones(1, 60), (1, 60)
    )
    assert ade.abs().max() < 1e-5 and fde.abs().max() < 1e-5
    held = zero_motion(xy, horizon=60)
    assert displacement_errors(held, target, ALL.new_ones(1, 60), (60,))[1].item() == pytest.approx(
        float(v.norm()) * 3.0, rel=1e-5
    )


def test_zero_ego_actions_give_the_constant_velocity_track():
    xy, v = torch.tensor([[20.0, -3.0], [5.0, 4.0]]), torch.tensor([[-8.0, 1.5], [2.0, 0.0]])
    given = constant_velocity_given_ego_future(xy, v, torch.tensor([10.0, 3.0]), torch.zeros(2, 40, 2), dt=DT)
    assert torch.allclose(given, constant_velocity(xy, v, horizon=40, dt=DT), atol=1e-5)


def _track(order_coefficients, times):
    # positions p0 + v t + a t² / 2 at `times` [s]: [T, 2]
    p0, v, a = (torch.tensor(c, dtype=torch.float64) for c in order_coefficients)
    t = times.to(torch.float64)[:, None]
    return p0 + v * t + 0.5 * a * t * t


def test_the_cv_kalman_extrapolates_a_noise_free_constant_velocity_history():
    K, H = 16, 60
    times = torch.arange(-(K - 1), H + 1) * DT  # history frames then future steps, t = 0 at the last frame
    track = _track(([30.0, 2.0], [-12.0, 0.8], [0.0, 0.0]), times)
    history, future = track[:K].float()[None], track[K:].float()[None]
    mask = torch.ones(1, K, dtype=torch.bool)
    mask[0, [0, 5, 6, 11]] = False  # unobserved frames are predictions only
    settings = KalmanSettings(order=2, process_noise=1.0, initial_std=(20.0,), measurement_noise=(1e-3, 0.0))
    predicted = kalman_track(history, mask, horizon=H, dt=DT, settings=settings)
    assert (predicted - future).norm(dim=-1).max() < 0.02  # 3 s ahead
    # with the camera's documented noise (0.05 + 0.01 d m) it still extrapolates a clean track closely
    default = kalman_track(history, mask, horizon=H, dt=DT, settings=KalmanSettings())
    assert (default - future).norm(dim=-1).max() < 0.3


def test_the_ca_kalman_is_exact_on_an_exactly_constant_acceleration_track():
    K, H = 16, 60
    times = torch.arange(-(K - 1), H + 1) * DT
    track = _track(([15.0, -1.0], [-5.0, 0.5], [-3.0, 0.6]), times)
    history, future = track[:K].float()[None], track[K:].float()[None]
    mask = torch.ones(1, K, dtype=torch.bool)
    settings = KalmanSettings(
        order=3, process_noise=1.0, initial_std=(20.0, 10.0), measurement_noise=(1e-4, 0.0)
    )
    predicted = kalman_track(history, mask, horizon=H, dt=DT, settings=settings)
    assert (predicted - future).norm(dim=-1).max() < 0.02
    # the constant-velocity filter cannot follow it: ½ a t² is 14 m at 3 s
    cv = kalman_track(history, mask, horizon=H, dt=DT, settings=KalmanSettings(measurement_noise=(1e-4, 0.0)))
    assert (cv - future).norm(dim=-1)[0, -1] > 5.0


def test_a_track_never_observed_gets_nan_and_one_frame_gives_zero_motion():
    history = torch.tensor([[[1.0, 2.0], [3.0, 4.0]], [[0.0, 0.0], [5.0, 6.0]]])
    mask = torch.tensor([[False, False], [False, True]])
    out = kalman_track(history, mask, horizon=3, dt=DT, settings=KalmanSettings())
    assert out[0].isnan().all() and torch.allclose(out[1], torch.tensor([5.0, 6.0]).expand(3, 2))
    with pytest.raises(ValueError, match="initial_std needs 2 values"):
        KalmanSettings(order=3, initial_std=(1.0,))


# --- minimum distance, time-to-risk, sampled forecasts ----------------------------------------------------


def test_min_distance_error_over_the_logged_steps():
    pred = torch.tensor([[10.0, 4.0, 6.0], [3.0, 3.0, 3.0], [1.0, 1.0, 1.0]])
    target = torch.tensor([[9.0, 7.0, 0.5], [5.0, 2.0, 8.0], [0.0, 0.0, 0.0]])
    mask = torch.tensor([[True, True, False], [True, True, True], [False, False, False]])
    error = min_distance_error(pred, target, mask)
    assert error[:2].tolist() == pytest.approx([3.0, 1.0]) and error[2].isnan()


def test_time_to_risk_truth_and_errors():
    curve = torch.tensor(
        [[0.0, 0.4, 0.7, 1.0], [0.0, 0.0, 0.0, 0.0], [0.1, 0.2, 0.0, 0.0], [0.0, 0.0, 0.9, 0.0]]
    )
    mask = torch.tensor([[True] * 4, [True] * 4, [True, True, False, False], [True, True, False, True]])
    truth = true_time_to_risk(curve, mask, threshold=0.5, dt=0.5)
    assert truth[0].item() == pytest.approx(1.5) and truth[1:].isnan().all()  # row 3 crosses unlogged
    pred = torch.tensor([1.0, 0.5, 2.0, math.nan])
    out = time_to_risk_errors(pred, truth, mask)
    assert out["abs_error"][0].item() == pytest.approx(0.5) and out["abs_error"][1:].isnan().all()
    assert out["crossed_when_true"][0].item() == 1.0 and out["crossed_when_true"][1:].isnan().all()
    # only a whole logged future says the truth does not cross: rows 2 and 3 end early or have a gap
    assert out["crossed_when_false"][1].item() == 1.0 and out["crossed_when_false"][[0, 2, 3]].isnan().all()


def test_sampled_forecasts_that_include_the_truth():
    target = torch.randn(5, 4, 2, generator=torch.Generator().manual_seed(1))
    mask = torch.ones(5, 4, dtype=torch.bool)
    offsets = torch.tensor([[3.0, 0.0], [0.0, 0.0], [-1.0, 2.0], [0.5, -4.0]])  # sample 1 is the truth
    samples = target[None] + offsets[:, None, None, :]  # [S, P, H, 2]
    out = sampled_errors(samples, target, mask, (1, 4))
    assert out["min_fde"].abs().max() < 1e-6 and out["min_ade"].abs().max() < 1e-6
    assert (out["miss"] == 0).all() and (out["coverage"] == 1).all()
    far = sampled_errors(target[None] + 3.0, target, mask, (4,))
    assert far["min_fde"][:, 0].tolist() == pytest.approx([3 * math.sqrt(2)] * 5) and (far["miss"] == 1).all()
    assert (far["coverage"] == 0).all()


def test_the_samples_nll_is_the_gaussian_one_with_the_floor():
    target = torch.zeros(1, 1, 2)
    samples = torch.tensor([[1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [-1.0, 1.0]]).view(4, 1, 1, 2)  # cov = I
    out = sampled_errors(samples, target, torch.ones(1, 1, dtype=torch.bool), (1,), std_floor=0.0)
    assert out["nll"].item() == pytest.approx(math.log(2 * math.pi))  # truth at the mean, Σ = I
    one = sampled_errors(samples[:1], target, torch.ones(1, 1, dtype=torch.bool), (1,), std_floor=0.5)
    # a single sample: Σ is the floor alone, 0.25 I; the truth is (1, 1) away
    assert one["nll"].item() == pytest.approx(
        0.5 * 2 / 0.25 + 0.5 * math.log(0.25**2) + math.log(2 * math.pi)
    )


def test_rows_outside_a_horizon_are_nan_in_every_sampled_metric():
    target = torch.zeros(2, 3, 2)
    mask = torch.tensor([[True, True, True], [True, False, False]])
    out = sampled_errors(torch.stack([target, target + 1]), target, mask, (3,))
    assert all(value[1].isnan().all() and not value[0].isnan().any() for value in out.values())


# --- the bootstrap over whole clips ------------------------------------------------------------------------


def test_identical_clips_give_a_zero_width_interval():
    clip = torch.arange(10).repeat_interleave(3)  # 10 clips of 3 rows, the same values in each
    values = torch.tensor([1.0, 2.0, 6.0]).repeat(10).unsqueeze(-1)
    out = clip_bootstrap(values, clip, bootstrap_weights(10, 500, seed=3))
    assert out["value"].item() == pytest.approx(3.0) and out["rows"].item() == 30
    assert out["low"].item() == pytest.approx(3.0) and out["high"].item() == pytest.approx(3.0)


def test_two_clips_give_the_known_percentile_interval_and_rows_of_a_clip_move_together():
    # clip 0: one row of 0; clip 1: three rows of 1. Resampled means: 0 (both draws clip 0, p = 1/4), 0.75
    # (p = 1/2), 1 (p = 1/4): the 2.5 and 97.5 % points are 0 and 1, and the point mean is 0.75.
    values = torch.tensor([[0.0], [1.0], [1.0], [1.0]])
    out = clip_bootstrap(values, torch.tensor([0, 1, 1, 1]), bootstrap_weights(2, 2000, seed=0))
    assert out["value"].item() == pytest.approx(0.75)
    assert out["low"].item() == 0.0 and out["high"].item() == 1.0
    weights = bootstrap_weights(2, 2000, seed=0)
    means = (weights[:, 1] * 3) / (weights[:, 0] + weights[:, 1] * 3)
    assert set(means.unique().tolist()) == {0.0, 0.75, 1.0}
    assert torch.equal(weights, bootstrap_weights(2, 2000, seed=0))  # a fixed seed


def test_nan_rows_do_not_count_and_a_paired_difference_has_its_own_interval():
    generator = torch.Generator().manual_seed(0)
    clip = torch.arange(20).repeat_interleave(5)
    model = torch.rand(20, generator=generator).repeat_interleave(5) * 10  # varies a lot between clips
    baseline = model - 1.0  # exactly 1 m better on every row
    weights = bootstrap_weights(20, 1000, seed=0)
    alone = clip_bootstrap(model[:, None], clip, weights)
    paired = clip_bootstrap((model - baseline)[:, None], clip, weights)
    assert alone["high"].item() - alone["low"].item() > 1.0  # the model's own interval is wide
    assert paired["low"].item() == pytest.approx(1.0) and paired["high"].item() == pytest.approx(1.0)
    with_nan = torch.cat((model[:, None], torch.full((100, 1), math.nan)), dim=1)
    out = clip_bootstrap(with_nan, clip, weights)
    assert out["rows"].tolist() == [100, 0] and math.isnan(out["value"][1]) and math.isnan(out["low"][1])


# --- scoring hand-built rows -----------------------------------------------------------------------------


def hand_rows(num_clips=4, per_clip=3, H=40):
    # Every actor moves at exactly constant velocity; the "model" is constant velocity off by 1 m in x.
    P = num_clips * per_clip
    generator = torch.Generator().manual_seed(0)
    xy = torch.randn(P, 2, generator=generator) * 10
    velocity = torch.randn(P, 2, generator=generator) * 3
    k = torch.arange(-15, H + 1, dtype=torch.float32) * DT  # 16 history frames, then the future
    track = xy[:, None] + k[None, :, None] * velocity[:, None]  # [P, 16 + H, 2]
    target = track[:, 16:]
    pred = target + torch.tensor([1.0, 0.0])
    curve = torch.zeros(P, H)
    curve[0, 10:] = 1.0  # row 0 crosses at step 11
    return ForecastRows(
        pred_xy=pred,
        pred_dist=pred.norm(dim=-1),
        pred_min_dist=pred.norm(dim=-1).amin(-1),
        pred_ttr=torch.full((P,), math.nan).index_fill_(0, torch.tensor([0]), 0.5),
        target_xy=target,
        target_dist=target.norm(dim=-1),
        future_mask=torch.ones(P, H, dtype=torch.bool),
        target_curve=curve,
        xy=xy,
        velocity=velocity,
        history_xy=track[:, :16],
        history_mask=torch.ones(P, 16, dtype=torch.bool),
        ego_speed=torch.full((P,), 10.0),
        ego_action=torch.zeros(P, H, 2),
        clip=torch.arange(num_clips).repeat_interleave(per_clip),
        frame=torch.zeros(P, dtype=torch.int64),
        scenario_type=torch.arange(num_clips).repeat_interleave(per_clip) % 4,
        risk_actor=torch.arange(P) % per_clip == 0,
    )


def test_every_method_scored_on_the_same_rows_per_subset():
    rows = hand_rows()
    train = TrainStatistics(mean_xy=rows.target_xy.mean(0), counts=torch.full((40,), len(rows)))
    result = score_forecasts(
        rows, steps=(1, 20, 40), dt=DT, ttr_threshold=0.5, train=train, num_clips=4, resamples=200
    )
    subsets = result["subsets"]
    assert list(subsets) == ["all", "risk_actors", "others", *keys.SCENARIO_TYPES]
    assert (
        subsets["all"]["rows"] == 12
        and subsets["risk_actors"]["rows"] == 4
        and subsets["others"]["rows"] == 8
    )
    methods = subsets["all"]["methods"]
    assert list(methods) == list(METHODS) and list(methods["cv"]) == metric_names((1, 20, 40))
    for name in metric_names((1, 20, 40))[:-1]:
        assert methods["riskworld"][name]["value"] == pytest.approx(1.0, abs=1e-5)
        assert methods["cv"][name]["value"] == pytest.approx(0.0, abs=1e-4)
        assert methods["cv_ego_future"][name]["value"] == pytest.approx(0.0, abs=1e-4)  # zero ego actions
        assert methods["riskworld"][name]["rows"] == methods["zero_motion"][name]["rows"] == 12
        difference = subsets["all"]["differences"]["riskworld-cv"][name]
        assert difference["low"] == pytest.approx(1.0, abs=1e-4) and difference["high"] == pytest.approx(
            1.0, abs=1e-4
        )
    assert methods["cv_kalman"]["fde@40"]["value"] < 0.05  # noise-free histories
    ttr = subsets["all"]["ttr"]
    assert (
        ttr["abs_error"]["value"] == pytest.approx(0.05, abs=1e-6) and ttr["abs_error"]["rows"] == 1
    )  # 0.55 s
    assert ttr["crossed_when_true"]["value"] == 1.0 and ttr["crossed_when_false"]["value"] == 0.0
    assert subsets["interactive"]["rows"] == 3 and subsets["interactive"]["clips"] == 1


# --- collecting rows from a model over a split -------------------------------------------------------------


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dummy_dataset(tmp_path_factory.mktemp("forecasting") / "data", num_frames=24)


def _split(data, cfg, split="test"):
    return ClipDataset.from_config(data, cfg, split=split, progress=False)


def test_rows_are_the_valid_candidates_with_the_models_decodes(data):
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    torch.manual_seed(0)
    model = randomize_residual(make_riskworld(cfg))  # decodes that read the (sampled) rollout
    dataset = _split(data, cfg)
    state = torch.random.get_rng_state()
    rows = collect_rows(model, dataset, steps=(1, 8), batch_size=32, num_samples=2, seed=5)
    assert torch.equal(
        state, torch.random.get_rng_state()
    )  # the samples' seed leaves torch's generator alone
    windows = dataset.windows(torch.arange(dataset.num_frames))
    mask = windows.get(keys.OBJECT_MASK)
    assert len(rows) == int(mask.sum()) and rows.pred_xy.shape == (len(rows), cfg.horizon, 2)
    with torch.no_grad():
        expected = model.eval()(
            windows.exclude(keys.TARGET, keys.WINDOW, keys.SCENARIO_TYPE, keys.EGO_FUTURE_ACTION)
        )
    assert torch.allclose(rows.pred_xy, expected.get(keys.PRED_XY)[mask], atol=1e-5)
    assert torch.equal(rows.xy, windows.get(keys.OBJECT_STATE)[mask][:, :2])
    # the risk actor is the annotated id (slot 0 of make_dummy_clip), never on a non-interactive clip
    ids = windows.get(keys.OBJECT_ID)[mask]
    risk = torch.tensor(
        [
            dataset.annotations[c].risk_actor_ids[:1] == [i]
            for c, i in zip(rows.clip.tolist(), ids.tolist(), strict=True)
        ]
    )
    assert torch.equal(rows.risk_actor, risk) and rows.risk_actor.any()
    assert not rows.risk_actor[rows.scenario_type == keys.SCENARIO_TYPES.index("non-interactive")].any()
    assert set(rows.sampled) == {"min_ade", "min_fde", "miss", "coverage", "nll"}
    assert rows.sampled["min_fde"].shape == (len(rows), 2)
    deterministic = displacement_errors(rows.pred_xy, rows.target_xy, rows.future_mask, (1, 8))[1]
    assert not torch.allclose(rows.sampled["min_fde"].nan_to_num(), deterministic.nan_to_num())  # z sampled
    again = collect_rows(model, dataset, steps=(1, 8), batch_size=7)  # other batches, the same rows
    assert torch.allclose(again.pred_xy, rows.pred_xy, atol=1e-5)


def test_ids_are_compared_modulo_65536(data):
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    dataset = _split(data, cfg)
    for annotation in dataset.annotations:
        annotation.risk_actor_ids = [i + 65536 for i in annotation.risk_actor_ids]
    rows = collect_rows(make_riskworld(cfg), dataset, steps=(1,), batch_size=32)
    assert rows.risk_actor.any()


class _Broken(TensorDictModuleBase):
    # a model whose decoded positions are NaN
    def __init__(self, model):
        super().__init__()
        self.model, self.in_keys, self.out_keys = model, model.in_keys, model.out_keys

    def forward(self, td):
        td = self.model(td)
        td.set(keys.PRED_XY, torch.full_like(td.get(keys.PRED_XY), math.nan))
        return td


def test_a_nan_in_the_decoded_positions_stops_with_the_clip_named(data):
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    broken = _Broken(make_riskworld(cfg)).train()
    with pytest.raises(NonFiniteScoreError, match=r"non-finite positions or distances at \['dummy-\d+"):
        collect_rows(broken, _split(data, cfg), steps=(1,), batch_size=32)
    assert broken.training  # its mode is given back


def test_an_action_conditioned_model_is_given_the_logged_actions(data):
    cfg = RiskWorldConfig.tiny(use_world_features=False, action_dim=2)
    model = make_riskworld(cfg)
    assert keys.EGO_FUTURE_ACTION in model.in_keys
    rows = collect_rows(model, _split(data, cfg), steps=(1,), batch_size=32)
    assert len(rows) > 0


def test_the_train_statistics_are_the_train_targets_mean_and_a_grid_choice(data):
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    dataset = _split(data, cfg, "train")
    grid = (KalmanSettings(process_noise=0.1), KalmanSettings(process_noise=10.0))
    stats = fit_train_statistics(
        dataset, dt=DT, batch_size=9, cv_grid=grid, ca_grid=(KalmanSettings(3, 1.0, (20.0, 1.0)),)
    )
    windows = dataset.windows(torch.arange(dataset.num_frames))
    mask = windows.get(keys.OBJECT_MASK)
    target, logged = windows.get(keys.TARGET_XY)[mask], windows.get(keys.FUTURE_MASK)[mask]
    expected = (target * logged.unsqueeze(-1)).sum(0) / logged.sum(0).unsqueeze(-1)
    assert torch.allclose(stats.mean_xy, expected, atol=1e-4) and torch.equal(stats.counts, logged.sum(0))
    assert stats.cv_kalman in grid and len(stats.search["cv_kalman"]) == 2
    assert stats.to_dict()["cv_kalman"]["chosen_on"] == "train"


def test_the_tables_render_every_section():
    rows = hand_rows()
    train = TrainStatistics(mean_xy=rows.target_xy.mean(0), counts=torch.full((40,), len(rows)))
    scores = score_forecasts(
        rows, steps=(1, 20, 40), dt=DT, ttr_threshold=0.5, train=train, num_clips=4, resamples=50
    )
    result = {
        "frame_dt": DT,
        "steps": [1, 20, 40],
        "methods": [[name, name.upper()] for name in METHODS],
        "num_samples": 0,
        "bootstrap": {"resamples": 50, "level": 0.95},
        "logged_actions": True,
        "splits": {"test": scores},
    }
    text = forecast_tables(result)
    assert text.startswith("The model is action-conditioned") and "### test\n" in text
    assert "| Method | First step (0.05 s) | ADE 1 s | FDE 1 s | ADE 2 s | FDE 2 s | Min-dist error |" in text
    assert "| RISKWORLD | 1.00 [1.00, 1.00] |" in text and "| RISKWORLD − CV | 1.00 [1.00, 1.00] |" in text
    assert (
        "Interactive FDE 1 s | Interactive FDE 2 s" in text
        and "| Risk actors | 1 | 0.05 [0.05, 0.05] |" in text
    )
    assert "sampled rollouts" not in text
