import math
import sys

import pytest
import torch

from torchrl_riskworld.modules.visual import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    ConvBackbone,
    VisualBackbone,
    VJEPA2Backbone,
    convert_native_vjepa2_state_dict,
    extract_features,
    make_backbone,
    pool_boxes,
    scene_and_object_features,
)


@pytest.fixture(autouse=True)
def _keep_the_global_rng():
    """Seeded tests here must not shift the random state other test files start from."""
    with torch.random.fork_rng():
        yield


# --- box pooling ----------------------------------------------------------------------------------


def _coverage(lo: float, hi: float, size: int) -> torch.Tensor:
    """Fraction of each pixel [u, u + 1] covered by [lo, hi]."""
    return torch.tensor([max(0.0, min(hi, u + 1) - max(lo, u)) for u in range(size)], dtype=torch.float64)


def _brute_force(grid: torch.Tensor, boxes: torch.Tensor, patch_size: int):
    """Upsample the grid to pixels (nearest) and average over each box's (fractional) pixels."""
    B, Hg, Wg, D = grid.shape
    pixels = grid.double().repeat_interleave(patch_size, 1).repeat_interleave(patch_size, 2)  # [B, H, W, D]
    H, W = Hg * patch_size, Wg * patch_size
    N = boxes.shape[1]
    features, visible = torch.zeros(B, N, D, dtype=torch.float64), torch.zeros(B, N, dtype=torch.bool)
    for b in range(B):
        for n in range(N):
            x1, y1, x2, y2 = boxes[b, n].tolist()
            if not all(math.isfinite(v) for v in (x1, y1, x2, y2)) or x2 < x1 or y2 < y1:
                continue
            weight = _coverage(y1, y2, H)[:, None] * _coverage(x1, x2, W)[None, :]  # [H, W]
            if weight.sum() > 0:
                features[b, n] = (weight[..., None] * pixels[b]).sum((0, 1)) / weight.sum()
                visible[b, n] = True
            elif 0 <= (x1 + x2) / 2 <= W and 0 <= (y1 + y2) / 2 <= H:
                row, col = min(int((y1 + y2) / 2), H - 1), min(int((x1 + x2) / 2), W - 1)
                features[b, n] = pixels[b, row, col]
                visible[b, n] = True
    return features, visible


NAN = float("nan")
# Image 32 px wide (4 cells of 8 px), 24 px high (3 cells).
BOXES = [
    [8.0, 0.0, 24.0, 16.0],  # cell-aligned: cells (0, 1), (0, 2), (1, 1), (1, 2)
    [3.5, 2.25, 20.75, 13.5],  # partial cells, fractional pixels
    [-10.0, -5.0, 12.5, 30.0],  # sticks out of the image
    [0.0, 0.0, 32.0, 24.0],  # the whole image
    [10.0, 4.0, 10.0, 20.0],  # zero width
    [31.9, 23.9, 31.9, 23.9],  # a point in the last cell
    [32.0, 24.0, 32.0, 24.0],  # a point on the far corner: still the last cell
    [0.0, 0.0, 0.0, 0.0],  # a point on the near corner
    [40.0, 0.0, 50.0, 10.0],  # right of the image
    [-20.0, -20.0, -1.0, -1.0],  # above-left of the image
    [-10.0, 5.0, 0.0, 10.0],  # touching the left edge only: no area, centre outside
    [20.0, 10.0, 5.0, 15.0],  # inverted
    [NAN, 0.0, 4.0, 4.0],  # not finite
]
EXPECTED_VISIBLE = [True] * 8 + [False] * 5


def test_pool_boxes_matches_the_per_pixel_average():
    torch.manual_seed(0)
    grid = torch.randn(2, 3, 4, 5)
    boxes = torch.tensor([BOXES, BOXES[::-1]])  # [2, 13, 4]: different boxes per batch element
    features, visible = pool_boxes(grid, boxes, patch_size=8)
    expected, expected_visible = _brute_force(grid, boxes, 8)
    assert features.shape == (2, len(BOXES), 5) and visible.shape == (2, len(BOXES))
    assert visible[0].tolist() == EXPECTED_VISIBLE and visible[1].tolist() == EXPECTED_VISIBLE[::-1]
    assert torch.equal(visible, expected_visible)
    torch.testing.assert_close(features.double(), expected, rtol=1e-5, atol=1e-6)
    assert (features[~visible] == 0).all()


def test_pool_boxes_exact_on_cells_and_integer_boxes():
    torch.manual_seed(1)
    grid = torch.randn(1, 3, 4, 2)
    aligned, _ = pool_boxes(grid, torch.tensor([[[8.0, 0.0, 24.0, 16.0], [0.0, 16.0, 8.0, 24.0]]]), 8)
    torch.testing.assert_close(aligned[0, 0], grid[0, 0:2, 1:3].mean((0, 1)))
    torch.testing.assert_close(aligned[0, 1], grid[0, 2, 0])
    # Integer boxes: a plain mean over the pixel slice of the upsampled grid.
    pixels = grid.repeat_interleave(8, 1).repeat_interleave(8, 2)[0]  # [24, 32, 2]
    boxes = torch.tensor([[[1, 2, 30, 9], [5, 5, 6, 23], [13, 0, 27, 24]]])
    features, visible = pool_boxes(grid, boxes, 8)
    assert visible.all()
    for n, (x1, y1, x2, y2) in enumerate(boxes[0].tolist()):
        torch.testing.assert_close(features[0, n], pixels[y1:y2, x1:x2].mean((0, 1)))


def test_pool_boxes_each_box_alone_and_gradients():
    torch.manual_seed(2)
    grid = torch.randn(2, 3, 4, 3, requires_grad=True)
    boxes = torch.tensor([BOXES, BOXES[::-1]])
    features, visible = pool_boxes(grid, boxes, 8)
    for b in range(2):
        for n in range(len(BOXES)):
            alone, alone_visible = pool_boxes(grid[b : b + 1], boxes[b : b + 1, n : n + 1], 8)
            torch.testing.assert_close(alone[0, 0], features[b, n])
            assert alone_visible.item() == visible[b, n].item()
    features.sum().backward()
    assert torch.isfinite(grid.grad).all()  # the NaN box reaches no gradient


def test_scene_and_object_features_use_all_tokens_and_the_final_slot():
    torch.manual_seed(3)
    tokens = torch.randn(2, 3, 2, 2, 4)
    boxes = torch.tensor([[[0.0, 0.0, 16.0, 16.0]], [[16.0, 16.0, 32.0, 32.0]]])
    scene, objects, visible = scene_and_object_features(tokens, boxes, patch_size=16)
    torch.testing.assert_close(scene, tokens.reshape(2, -1, 4).mean(1))
    torch.testing.assert_close(objects[:, 0], torch.stack([tokens[0, -1, 0, 0], tokens[1, -1, 1, 1]]))
    assert visible.all()
    with pytest.raises(AssertionError):
        scene_and_object_features(tokens[0], boxes, 16)


# --- conv backbone --------------------------------------------------------------------------------


def _white_square_clip(
    height: int, width: int, box: tuple[int, int, int, int], frames: int = 2
) -> torch.Tensor:
    """[1, K, 3, H, W] uint8: black frames with a white rectangle at box (x1, y1, x2, y2)."""
    video = torch.zeros(1, frames, 3, height, width, dtype=torch.uint8)
    x1, y1, x2, y2 = box
    video[..., y1:y2, x1:x2] = 255
    return video


def _check_boxes_follow_the_content(backbone, height: int, width: int, box: tuple[int, int, int, int]):
    """A white rectangle drawn at ``box`` in the frame lands inside the mapped box after preprocessing."""
    pixels = backbone.preprocess(_white_square_clip(height, width, box))[0, -1]  # [3, S, S]
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    unit = (pixels * std + mean).mean(0)  # [S, S] in [0, 1]
    assert unit.shape == (backbone.image_size, backbone.image_size)
    mapped = backbone.map_boxes(torch.tensor([list(box)], dtype=torch.float32), (height, width))
    x1, y1, x2, y2 = mapped[0].tolist()
    rows, cols = torch.arange(unit.shape[0]) + 0.5, torch.arange(unit.shape[1]) + 0.5  # pixel centres
    margin = 1.5  # the antialiasing kernel's reach

    def band(lo, hi, centres):
        return (centres > lo) & (centres < hi)

    inside = band(y1 + margin, y2 - margin, rows)[:, None] & band(x1 + margin, x2 - margin, cols)
    outside = ~(band(y1 - margin, y2 + margin, rows)[:, None] & band(x1 - margin, x2 + margin, cols))
    assert inside.sum() > 20 and outside.sum() > 20
    assert (unit[inside] > 0.99).all(), unit[inside].min()
    assert (unit[outside] < 0.01).all(), unit[outside].max()


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_conv_backbone_grid_shape(dtype):
    backbone = ConvBackbone(feature_dim=6, width=4, image_size=None)
    assert isinstance(backbone, VisualBackbone)
    video = torch.rand(2, 4, 3, 48, 64)
    video = (video * 255).to(torch.uint8) if dtype == torch.uint8 else video
    assert backbone(video).shape == (2, 2, 3, 4, 6)
    resized = ConvBackbone(feature_dim=6, width=4, image_size=32)
    assert resized(video).shape == (2, 2, 2, 2, 6)


def test_conv_backbone_uint8_equals_float():
    backbone = ConvBackbone(feature_dim=6, width=4, image_size=32).eval()
    video = torch.randint(0, 256, (1, 2, 3, 40, 60), dtype=torch.uint8)
    torch.testing.assert_close(backbone(video), backbone(video.float() / 255))


def test_conv_backbone_deterministic_and_batch_independent():
    torch.manual_seed(4)
    backbone = ConvBackbone(feature_dim=6, width=4, image_size=32).eval()
    video = torch.rand(3, 4, 3, 32, 32)
    out = backbone(video)
    torch.testing.assert_close(backbone(video), out, rtol=0, atol=0)
    torch.testing.assert_close(backbone(video[1:2]), out[1:2])
    # Tubelet 2: slot s averages the features of frames 2s and 2s + 1.
    swapped = video[:, [1, 0, 3, 2]]
    torch.testing.assert_close(backbone(swapped), out)


def test_conv_backbone_trainable_and_frozen():
    video = torch.rand(1, 2, 3, 32, 32)
    trainable = ConvBackbone(feature_dim=6, width=4, image_size=32)
    trainable(video).square().sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in trainable.parameters())
    assert trainable.train().training

    frozen = ConvBackbone(feature_dim=6, width=4, image_size=32, trainable=False)
    assert not any(p.requires_grad for p in frozen.parameters())
    assert not frozen.train().training
    assert not frozen(video).requires_grad
    assert trainable.freeze() is trainable and not trainable.training
    assert not any(p.requires_grad for p in trainable.parameters())


def test_conv_backbone_rejects_bad_inputs():
    backbone = ConvBackbone(feature_dim=6, width=4, image_size=None)
    with pytest.raises(AssertionError, match="tubelet"):
        backbone(torch.rand(1, 3, 3, 32, 32))
    with pytest.raises(AssertionError, match="multiple of 16"):
        backbone(torch.rand(1, 2, 3, 40, 32))
    with pytest.raises(TypeError, match="uint8"):
        backbone(torch.zeros(1, 2, 3, 32, 32, dtype=torch.int32))
    with pytest.raises(ValueError, match="multiple of 16"):
        ConvBackbone(image_size=40)


def test_conv_backbone_boxes_follow_the_content():
    backbone = ConvBackbone(feature_dim=6, width=4, image_size=32)
    _check_boxes_follow_the_content(backbone, height=40, width=60, box=(18, 8, 40, 30))


def test_extract_features_with_the_conv_backbone():
    backbone = make_backbone("conv", feature_dim=6, width=4, image_size=32).eval()
    video = torch.rand(2, 4, 3, 40, 60)
    # The second box lies in the part of the frame the centre crop removes.
    boxes = torch.tensor([[[18.0, 8.0, 40.0, 30.0], [0.0, 0.0, 8.0, 40.0]]]).expand(2, 2, 4)
    scene, objects, visible = extract_features(backbone, video, boxes)
    assert scene.shape == (2, 6) and objects.shape == (2, 2, 6)
    assert visible.tolist() == [[True, False], [True, False]]
    tokens = backbone(video)
    torch.testing.assert_close(scene, tokens.mean((1, 2, 3)))


def test_make_backbone_unknown_name():
    with pytest.raises(ValueError, match="conv"):
        make_backbone("resnet")


def test_vjepa2_without_transformers_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "transformers", None)  # makes `import transformers` raise
    with pytest.raises(ImportError, match=r"pip install 'torchrl_riskworld\[vision\]'"):
        VJEPA2Backbone.from_pretrained("facebook/vjepa2-vitl-fpc64-256")
    with pytest.raises(ImportError, match="vision"):
        make_backbone("vjepa2")
    with pytest.raises(ImportError, match="vision"):
        VJEPA2Backbone.from_native_checkpoint({"encoder": {}})


@pytest.mark.parametrize(
    "content, reason",
    [(b"", "EOFError"), (b"not a checkpoint at all", "torch.load"), (None, "holds a list, not a dict")],
)
def test_a_bad_native_vjepa2_file_is_one_error_naming_it(tmp_path, content, reason):
    # read before transformers is needed: the file's problem is reported whether or not it is installed
    path = tmp_path / "vitl.pt"
    if content is None:
        torch.save([1, 2], path)
    else:
        path.write_bytes(content)
    with pytest.raises(ValueError, match=rf"vitl.pt: not a (readable )?V-JEPA 2 checkpoint .*{reason}"):
        VJEPA2Backbone.from_native_checkpoint(path)
    with pytest.raises(FileNotFoundError):
        VJEPA2Backbone.from_native_checkpoint(tmp_path / "missing.pt")


# --- V-JEPA2 (needs transformers; tiny random configs, no download) ---------------------------------


@pytest.fixture
def transformers():
    return pytest.importorskip("transformers")


@pytest.fixture
def tiny_config(transformers):
    return transformers.VJEPA2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        mlp_ratio=2.0,
        crop_size=48,
        patch_size=16,
        tubelet_size=2,
        frames_per_clip=4,
        pred_hidden_size=16,
        pred_num_attention_heads=2,
        pred_num_hidden_layers=1,
        pred_num_mask_tokens=2,
    )


@pytest.fixture
def tiny_model(transformers, tiny_config):
    torch.manual_seed(0)
    return transformers.VJEPA2Model(tiny_config).eval()


def _clip(frames: int = 4, height: int = 60, width: int = 80, batch: int = 2) -> torch.Tensor:
    return torch.randint(
        0,
        256,
        (batch, frames, 3, height, width),
        generator=torch.Generator().manual_seed(0),
        dtype=torch.uint8,
    )


def test_vjepa2_grid_shape_and_from_pretrained_roundtrip(tiny_model, tmp_path):
    backbone = VJEPA2Backbone(tiny_model)
    assert isinstance(backbone, VisualBackbone)
    geometry = (backbone.patch_size, backbone.tubelet_size, backbone.feature_dim, backbone.image_size)
    assert geometry == (16, 2, 32, 48)
    video = _clip()
    tokens = backbone(video)
    assert tokens.shape == (2, 2, 3, 3, 32)
    tiny_model.save_pretrained(tmp_path)
    reloaded = VJEPA2Backbone.from_pretrained(tmp_path, local_files_only=True)
    torch.testing.assert_close(reloaded(video), tokens, rtol=0, atol=0)
    torch.testing.assert_close(make_backbone("vjepa2", path=str(tmp_path))(video), tokens, rtol=0, atol=0)


def test_vjepa2_matches_the_model_on_preprocessed_input(tiny_model):
    backbone = VJEPA2Backbone(tiny_model)
    pixels = backbone.preprocess(_clip())
    assert pixels.shape == (2, 4, 3, 48, 48)
    with torch.no_grad():
        hidden = tiny_model(pixel_values_videos=pixels, skip_predictor=True).last_hidden_state  # [2, 18, 32]
    torch.testing.assert_close(backbone.forward_preprocessed(pixels).reshape(2, 18, 32), hidden)


def _changed_cells(backbone, slot: int, row: int, col: int) -> torch.Tensor:
    """Perturb one input patch of one frame pair; return the change per output cell [T', H', W']."""
    p, k = backbone.patch_size, backbone.tubelet_size
    video = torch.rand(1, 4, 3, 48, 48, generator=torch.Generator().manual_seed(1))
    perturbed = video.clone()
    patch = perturbed[:, slot * k : (slot + 1) * k, :, row * p : (row + 1) * p, col * p : (col + 1) * p]
    patch.copy_(1.0 - patch)
    return (backbone(perturbed) - backbone(video)).abs().sum(-1)[0]


@pytest.mark.parametrize("cell", [(1, 2, 0), (0, 0, 2), (1, 1, 2)])
def test_vjepa2_token_layout_one_patch_probe(tiny_model, cell):
    # resize_scale=1 on 48x48 frames: no resize, no crop, so input patch (t, r, c) is exactly one tubelet.
    with torch.no_grad():
        for layer in tiny_model.encoder.layer:  # tokens can no longer mix: only the perturbed cell changes
            layer.attention.proj.weight.zero_()
            layer.attention.proj.bias.zero_()
    change = _changed_cells(VJEPA2Backbone(tiny_model, resize_scale=1.0), *cell)
    assert change.shape == (2, 3, 3)
    assert change[cell] > 1e-2
    others = change.clone()
    others[cell] = 0
    assert others.max() < 1e-5 * change[cell], others


@pytest.mark.parametrize("cell", [(1, 2, 0), (0, 0, 2)])
def test_vjepa2_one_patch_probe_with_attention(tiny_model, cell):
    change = _changed_cells(VJEPA2Backbone(tiny_model, resize_scale=1.0), *cell)
    assert torch.equal(torch.tensor(cell), torch.tensor(torch.unravel_index(change.argmax(), change.shape)))


def test_vjepa2_predictor_never_runs(tiny_model, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("the predictor ran")

    monkeypatch.setattr(tiny_model.predictor, "forward", boom)
    with pytest.raises(RuntimeError, match="predictor ran"):  # the patch works: the default call runs it
        tiny_model(pixel_values_videos=torch.zeros(1, 4, 3, 48, 48))
    assert VJEPA2Backbone(tiny_model)(_clip()).shape == (2, 2, 3, 3, 32)


def test_vjepa2_frozen_and_always_eval(tiny_model):
    tiny_model.train()
    backbone = VJEPA2Backbone(tiny_model)
    assert not any(p.requires_grad for p in backbone.parameters())
    assert not backbone.training and not any(m.training for m in backbone.modules())
    backbone.train()
    assert not backbone.training and not any(m.training for m in backbone.modules())
    video = torch.rand(1, 4, 3, 48, 48, requires_grad=True)
    assert not backbone(video).requires_grad


def test_vjepa2_boxes_follow_the_content(tiny_model):
    backbone = VJEPA2Backbone(tiny_model)
    # 60x80 -> shortest edge int(48 * 256 / 224) = 54 -> 54x72 -> centre crop 48x48 at (top 3, left 12).
    torch.testing.assert_close(
        backbone.map_boxes(torch.tensor([[0.0, 0.0, 80.0, 60.0]]), (60, 80)),
        torch.tensor([[-12.0, -3.0, 60.0, 51.0]]),
    )
    _check_boxes_follow_the_content(backbone, height=60, width=80, box=(30, 20, 54, 44))
    _check_boxes_follow_the_content(backbone, height=80, width=60, box=(20, 30, 44, 54))  # portrait


def test_vjepa2_rejects_bad_inputs(tiny_model):
    backbone = VJEPA2Backbone(tiny_model)
    with pytest.raises(AssertionError, match="tubelet"):
        backbone(torch.rand(1, 3, 3, 48, 48))
    with pytest.raises(AssertionError, match="48x48"):
        backbone.forward_preprocessed(torch.rand(1, 2, 3, 64, 64))
    with pytest.raises(TypeError, match="VJEPA2Model"):
        VJEPA2Backbone(torch.nn.Linear(2, 2))


def _fake_native_encoder(model) -> dict[str, torch.Tensor]:
    """The tiny model's encoder under the original repository's names (fused qkv, DDP prefix)."""
    sd = model.state_dict()
    native = {
        "patch_embed.proj.weight": sd["encoder.embeddings.patch_embeddings.proj.weight"],
        "patch_embed.proj.bias": sd["encoder.embeddings.patch_embeddings.proj.bias"],
        "norm.weight": sd["encoder.layernorm.weight"],
        "norm.bias": sd["encoder.layernorm.bias"],
        "pos_embed": torch.randn(1, 18, 32),  # unused: the encoder has RoPE
    }
    for i in range(model.config.num_hidden_layers):
        hf = f"encoder.layer.{i}."
        for param in ("weight", "bias"):
            native[f"blocks.{i}.attn.qkv.{param}"] = torch.cat(
                [sd[f"{hf}attention.{name}.{param}"] for name in ("query", "key", "value")]
            )
            native[f"blocks.{i}.attn.proj.{param}"] = sd[f"{hf}attention.proj.{param}"]
            for part in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                native[f"blocks.{i}.{part}.{param}"] = sd[f"{hf}{part}.{param}"]
    return {f"module.backbone.{key}": value.clone() for key, value in native.items()}


def test_vjepa2_native_checkpoint_conversion(transformers, tiny_model, tiny_config, tmp_path):
    expected = VJEPA2Backbone(tiny_model)(_clip())
    native = _fake_native_encoder(tiny_model)
    path = tmp_path / "vitl.pt"
    torch.save(
        {"target_encoder": native, "predictor": {"predictor_embed.weight": torch.zeros(1)}, "epoch": 3}, path
    )
    backbone = VJEPA2Backbone.from_native_checkpoint(path, tiny_config)
    torch.testing.assert_close(backbone(_clip()), expected, rtol=0, atol=0)
    from_dict = make_backbone("vjepa2", path=str(path), config=tiny_config.to_dict())
    torch.testing.assert_close(from_dict(_clip()), expected, rtol=0, atol=0)

    converted = convert_native_vjepa2_state_dict(native)
    assert "encoder.embeddings.position_embeddings" not in converted
    torch.testing.assert_close(
        converted["encoder.layer.1.attention.value.weight"],
        tiny_model.state_dict()["encoder.layer.1.attention.value.weight"],
    )
    with pytest.raises(KeyError, match="blocks.0.attn.rel_bias"):
        convert_native_vjepa2_state_dict({**native, "blocks.0.attn.rel_bias": torch.zeros(1)})
    with pytest.raises(KeyError, match="missing"):
        VJEPA2Backbone.from_native_checkpoint(
            {"encoder": native}, {**tiny_config.to_dict(), "num_hidden_layers": 3}
        )
    with pytest.raises(KeyError, match="no encoder"):
        VJEPA2Backbone.from_native_checkpoint({"predictor": {}}, tiny_config)


def test_visual_re_exports_the_backbone_modules_names():
    from torchrl_riskworld.modules import conv_backbone, video_input, visual, vjepa2

    for module in (conv_backbone, video_input, vjepa2):
        for name in set(module.__all__) & set(visual.__all__):
            assert getattr(visual, name) is getattr(module, name), name
    assert set(visual.__all__) <= set(dir(visual))
