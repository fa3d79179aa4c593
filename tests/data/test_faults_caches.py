"""Feature caches hold finite values: refused when read with digests or without, never written with NaN.

A digest proves that a cache's bytes are those written, not that they are numbers; so finiteness is its
own check, on every read and before every write (a backbone that diverges, a float16 cast that overflows).
The conv backbone's weights file (``--model``) is read with the checkpoint's checks.
"""

import math
import warnings

import numpy as np
import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.cache_backbones import _backbone_extractor
from torchrl_riskworld.data.clip_format import save_clip
from torchrl_riskworld.data.features import (
    OBJECTS_FILE,
    SCENE_FILE,
    CorruptFeatureCacheError,
    cache_clip_features,
    feature_dir,
    load_features,
)
from torchrl_riskworld.data.integrity import DIGEST_FILE, MissingDigestsWarning, write_digests
from torchrl_riskworld.modules.visual import make_backbone
from torchrl_riskworld.testing import make_dummy_clip


@pytest.fixture
def clip_dir(tmp_path):
    td, annotation = make_dummy_clip(num_frames=6, num_actors=2)
    td.set(keys.CLIP_RGB, torch.zeros(6, 8, 8, 3, dtype=torch.uint8))
    return save_clip(tmp_path / "clips" / "interactive" / annotation.name, td, annotation)


def _extractor(value: float):
    def extract(video, boxes):
        B, M = boxes.shape[:2]
        return torch.full((B, 3), value), torch.full((B, M, 3), value), torch.ones(B, M, dtype=torch.bool)

    return extract


def _poison(directory, name, value, *, digests: bool):
    # A stored value replaced by NaN/inf; the digests rewritten to match (digests=True) or removed.
    path = directory / name
    array = np.load(path)
    array.flat[1] = value
    np.save(path, array)
    (directory / DIGEST_FILE).unlink()
    if digests:
        write_digests(directory)


@pytest.mark.parametrize("digests", [True, False], ids=["with digests", "without digests"])
@pytest.mark.parametrize("name, value", [(SCENE_FILE, math.nan), (OBJECTS_FILE, math.inf)])
def test_a_cache_holding_nan_or_inf_is_refused_with_or_without_digests(clip_dir, name, value, digests):
    cache_clip_features(clip_dir, _extractor(1.0), tag="t", history_len=2)
    load_features(clip_dir, "t")  # the clean cache loads
    directory = feature_dir(clip_dir, "t")
    _poison(directory, name, value, digests=digests)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MissingDigestsWarning)
        with pytest.raises(
            CorruptFeatureCacheError,
            match=rf"{directory / name}: 1 of \d+ values are not finite \(NaN or inf\)",
        ):
            load_features(clip_dir, "t")


@pytest.mark.parametrize(
    "value, fp16, match",
    [
        (math.nan, False, r"are NaN or inf; not cached"),
        (1e6, True, r"are NaN or inf after the cast to float16 \(values beyond ±65504\?\); not cached"),
    ],
)
def test_features_that_are_not_finite_are_not_written(clip_dir, value, fp16, match):
    with pytest.raises(ValueError, match=rf"{clip_dir}: \d+ feature values of backbone 't' {match}"):
        cache_clip_features(clip_dir, _extractor(value), tag="t", history_len=2, fp16=fp16)
    assert not feature_dir(clip_dir, "t").exists()
    assert not list(feature_dir(clip_dir, "t").parent.glob(".t.tmp-*"))  # no temporary left either


def test_conv_backbone_weights_are_read_as_checked_as_a_checkpoint(tmp_path):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=rf"^{empty}: backbone state dict is empty \(0 bytes\)"):
        _backbone_extractor("conv", str(empty))
    state = make_backbone("conv", trainable=False).state_dict()
    name = next(name for name, value in state.items() if value.is_floating_point())
    state[name] = torch.full_like(state[name], math.nan)
    poisoned = tmp_path / "nan.pt"
    torch.save(state, poisoned)
    with pytest.raises(
        ValueError, match=rf"^{poisoned}: non-finite weights \(NaN or inf\) in {name}; refused"
    ):
        _backbone_extractor("conv", str(poisoned))
