import math

import pytest
import torch
from PIL import Image

from tests.evaluation.rendered_clips import rendered_dummy_dataset
from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.checkpoint import model_from_checkpoint
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.clip_format import ClipAnnotation, find_clips, load_frames
from torchrl_riskworld.data.features import cache_clip_features
from torchrl_riskworld.evaluation import visualize
from torchrl_riskworld.evaluation.predict import predict_clips
from torchrl_riskworld.experiments.visualize import (
    FUTURE_SIZE,
    ClipScores,
    animation_frames,
    find_clip,
    fit_pixel_map,
    panel_clips,
    road_window,
    score_clip,
    score_curves,
    view_size,
)
from torchrl_riskworld.testing import make_dummy_clip

INTERACTIVE = "dummy-8_00000_s8_clear_"  # the first test clip of make_dummy_dataset (interactive)


@pytest.fixture(scope="module")
def scored(rendered_dataset, trained_checkpoint):
    model, cfg, eta = model_from_checkpoint(trained_checkpoint)
    directory = find_clip(rendered_dataset, INTERACTIVE)
    return score_clip(
        model,
        directory,
        history_len=cfg.history_len,
        max_objects=cfg.max_objects,
        threshold=eta,
        batch_size=16,
    )


def _hand_scores(score, mask, ids, critical=5, first=1):
    T, N = score.shape
    annotation = ClipAnnotation(
        name="hand",
        scenario_type="collision",
        risk_actor_ids=[7],
        event_interval=[critical] * 2,
        critical_frame=critical,
    )
    return ClipScores(
        directory=None,
        annotation=annotation,
        frame=torch.arange(T) + first,
        mask=mask,
        ids=ids,
        box=torch.zeros(T, N, 4),
        state_xy=torch.zeros(T, N, 2),
        score=score,
        pred_xy=torch.zeros(T, N, 1, 2),
        threshold=0.5,
    )


def test_score_curves_closed_form():
    score = torch.tensor([[0.2, 0.9], [0.6, 0.3], [0.0, 0.0], [0.4, 0.1]])
    mask = torch.tensor([[True, True], [True, True], [False, False], [False, True]])
    ids = torch.tensor([[7, 8], [8, 7], [-1, -1], [-1, 7]])
    scores = _hand_scores(score, mask, ids, critical=3)
    scores.annotation.fps = 1  # 1 frame per second: -3 s .. +1 s is the whole clip [1, 4]
    curves = score_curves(scores)
    assert curves["frame"] == [1, 2, 3, 4] and curves["offset_s"] == [-2.0, -1.0, 0.0, 1.0]
    assert curves["source"][:2] == pytest.approx([0.2, 0.3]) and math.isnan(curves["source"][2])
    assert curves["source"][3] == pytest.approx(0.1)
    assert curves["maximum"][:2] == pytest.approx([0.9, 0.6]) and math.isnan(curves["maximum"][2])
    assert curves["maximum"][3] == pytest.approx(0.1)  # padding (0.4) does not count
    # 20 fps: -3 s .. +1 s around frame 3 clips to the clip's 4 frames.
    scores.annotation.fps = 20
    assert score_curves(scores)["frame"] == [1, 2, 3, 4]
    assert [t for t in animation_frames(scores, stride=2)] == [0, 2]


def test_pixel_map_recovers_the_dummy_view():
    clip, _ = make_dummy_clip(num_frames=20, num_actors=6, generator=torch.Generator().manual_seed(0))
    pixel_map = fit_pixel_map(clip, image_size=(256, 256))
    # make_dummy_clip draws u = 128 + 2.5 dx, v = 128 + 2.5 dy.
    torch.testing.assert_close(
        pixel_map, torch.tensor([[2.5, 0.0], [0.0, 2.5], [128.0, 128.0]]), atol=1e-3, rtol=0
    )
    box = clip.get(keys.CLIP_ACTOR_BOX)
    clip.set(
        keys.CLIP_ACTOR_BOX, box + torch.rand(box.shape, generator=torch.Generator().manual_seed(1)) * 60
    )
    with pytest.raises(ValueError, match="not a top-down"):
        fit_pixel_map(clip, image_size=(256, 256))


@pytest.mark.slow
def test_scores_are_the_causal_predictions(scored, rendered_dataset, trained_checkpoint):
    # The view's scores are those of the evaluation: same windows, same model, frame by frame.
    model, cfg, _ = model_from_checkpoint(trained_checkpoint)
    dataset = ClipDataset.from_config(rendered_dataset, cfg, split="test", progress=False)
    expected = predict_clips(model, dataset)["interactive"][INTERACTIVE]
    for t, frame in enumerate(scored.frame.tolist()):
        for n in scored.mask[t].nonzero().squeeze(-1).tolist():
            assert float(scored.score[t, n]) == pytest.approx(
                expected[frame][str(int(scored.ids[t, n]))], abs=1e-6
            )


@pytest.mark.slow
def test_animation_panel_and_future(scored, rendered_dataset, tmp_path):
    dpi = 40
    gif = visualize.write_animation(scored, tmp_path / "clip.gif", stride=3, dpi=dpi)
    with Image.open(gif) as image:
        assert image.n_frames == len(animation_frames(scored, stride=3)) > 1
        frames = load_frames(scored.directory)
        width, height = view_size(road_window(frames[animation_frames(scored, stride=3)]))
        assert image.size == pytest.approx((width * dpi, height * dpi), abs=1)  # whole pixels
    panel_dirs = panel_clips(rendered_dataset, "test")
    assert [d.parent.name for d in panel_dirs] == ["interactive", "obstacle", "collision"]
    panel = visualize.write_panel([scored, scored, scored], tmp_path / "panel.png", dpi=dpi)
    with Image.open(panel) as image:
        width, height = view_size(road_window(frames[visualize.display_index(scored)].unsqueeze(0)))
        assert image.size == pytest.approx((3 * width * dpi, height * dpi), abs=1)
    future = visualize.write_future(scored, tmp_path / "future.png", t=10, top_k=2, dpi=dpi)
    with Image.open(future) as image:
        assert image.size == (round(FUTURE_SIZE[0] * dpi), round(FUTURE_SIZE[1] * dpi))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "clip.gif",
        "future.png",
        "panel.png",
    ]  # no temporaries


@pytest.mark.slow
def test_cli(rendered_dataset, trained_checkpoint, tmp_path, capsys):
    common = [
        "--checkpoint",
        str(trained_checkpoint),
        "--data",
        str(rendered_dataset),
        "--dpi",
        "30",
        "--no-progress",
    ]
    assert visualize.main([*common, "--panel", "--out", str(tmp_path / "panel.png")]) == 0
    assert (
        visualize.main(
            [
                *common,
                "--clip",
                INTERACTIVE,
                "--future",
                "--frame",
                "12",
                "--out",
                str(tmp_path / "future.png"),
            ]
        )
        == 0
    )
    assert (
        visualize.main([*common, "--clip", INTERACTIVE, "--stride", "8", "--out", str(tmp_path / "c.gif")])
        == 0
    )
    assert {p.name for p in tmp_path.iterdir()} == {"panel.png", "future.png", "c.gif"}
    assert "wrote" in capsys.readouterr().out


def test_cli_refuses_bad_input(rendered_dataset, tmp_path, capsys):
    checkpoint = tmp_path / "best.pt"
    checkpoint.write_bytes(b"")
    common = ["--checkpoint", str(checkpoint), "--data", str(rendered_dataset)]
    cases = [
        ([*common, "--clip", INTERACTIVE, "--out", str(tmp_path / "x.png")], "gif"),
        ([*common, "--panel", "--out", str(tmp_path / "x.gif")], ".png"),
        ([*common, "--out", str(tmp_path / "x.gif")], "exactly one --clip"),
        ([*common, "--clip", "no-such-clip", "--out", str(tmp_path / "x.gif")], "no clip named"),
        (
            [
                "--checkpoint",
                str(tmp_path / "missing.pt"),
                "--data",
                str(rendered_dataset),
                "--clip",
                INTERACTIVE,
                "--out",
                str(tmp_path / "x.gif"),
            ],
            "no such checkpoint",
        ),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit):  # as `python -m torchrl_riskworld.experiments.visualize` runs it
            run_main(visualize.main, argv)
        assert message in capsys.readouterr().err, message


def test_world_features_come_from_the_clip_cache(tmp_path):
    # A model that reads world features sees, in a view, the features the evaluation's windows carry.
    def extract(video, boxes):  # a fake backbone: cheap features that differ per frame and per slot
        B, M = boxes.shape[:2]
        scene = video.float().mean(dim=(1, 2, 3, 4)).unsqueeze(-1).expand(B, 6) / 255
        return scene, boxes.float().repeat(1, 1, 2)[..., :6] / 256, torch.ones(B, M, dtype=torch.bool)

    data = rendered_dummy_dataset(tmp_path / "data")
    cfg = RiskWorldConfig.tiny(visual_dim=6)
    for directory, _ in find_clips(data, "test"):
        cache_clip_features(directory, extract, tag="fake", history_len=cfg.history_len)
    torch.manual_seed(0)
    model = make_riskworld(cfg)
    scores = score_clip(
        model,
        find_clip(data, INTERACTIVE),
        history_len=cfg.history_len,
        max_objects=cfg.max_objects,
        threshold=0.5,
        features="fake",
    )
    dataset = ClipDataset.from_config(data, cfg, split="test", features="fake", progress=False)
    expected = predict_clips(model, dataset)["interactive"][INTERACTIVE]
    for t, frame in enumerate(scores.frame.tolist()):
        for n in scores.mask[t].nonzero().squeeze(-1).tolist():
            assert float(scores.score[t, n]) == pytest.approx(
                expected[frame][str(int(scores.ids[t, n]))], abs=1e-6
            )


def test_an_existing_output_is_refused_without_force(tmp_path, capsys):
    # Refused before the checkpoint or the data is read; with --force the command goes on (to the checkpoint).
    out = tmp_path / "clip.gif"
    out.write_bytes(b"an earlier animation")
    checkpoint = tmp_path / "best.pt"
    checkpoint.write_bytes(b"")
    argv = [
        "--checkpoint",
        str(checkpoint),
        "--data",
        str(tmp_path),
        "--clip",
        INTERACTIVE,
        "--out",
        str(out),
    ]
    with pytest.raises(SystemExit) as exited:
        run_main(visualize.main, argv, prog="visualize")
    assert exited.value.code == 2
    assert (
        capsys.readouterr().err
        == f"visualize: error: --out {out} exists: pass --force to replace what is there\n"
    )
    assert out.read_bytes() == b"an earlier animation"
    with pytest.raises(SystemExit):
        run_main(visualize.main, [*argv, "--force"], prog="visualize")
    assert ": no clips (expected" in capsys.readouterr().err  # past the guard: the data check speaks
