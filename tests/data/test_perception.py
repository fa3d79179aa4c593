"""The front camera: field of view, occlusion and noise in closed form; what consumers perceive."""

import math

import pytest
import torch

from tests.data.hand_clips import hand_clip, static
from torchrl_riskworld import keys
from torchrl_riskworld.data.perception import (
    CameraConfig,
    camera_perception,
    in_field_of_view,
    occluded,
    perceived,
)
from torchrl_riskworld.data.windows import build_windows
from torchrl_riskworld.geometry import box_corners, segment_hits_box

EXACT = CameraConfig(position_noise=(0.0, 0.0), velocity_noise=0.0, drop_probability=0.0)


def test_field_of_view_edges():
    at = [[math.cos(math.radians(a)), math.sin(math.radians(a))] for a in (0.0, 59.0, -59.0, 61.0, 179.0)]
    assert in_field_of_view(torch.tensor(at) * 20.0, 120.0).tolist() == [True, True, True, False, False]
    assert in_field_of_view(torch.tensor([[-5.0, 0.0]]), 120.0).tolist() == [False]


def test_segment_crossing_a_box():
    z = torch.zeros(())
    truck = box_corners(torch.tensor([10.0, 0.0]), z, 4 + z, 2 + z)  # x in [8, 12], y in [-1, 1]
    o = torch.zeros(2)
    ends = torch.tensor([[20.0, 0.0], [20.0, 3.0], [20.0, 1.9], [9.0, 0.5], [10.0, 5.0]])
    # straight through; passing above (y = 1.5 at x = 10); through the corner region (y = 0.95 at x = 10);
    # ending inside the box; a steep line that stays left of it (x = 2 at y = 1).
    assert segment_hits_box(o.expand(5, 2), ends, truck.expand(5, 4, 2)).tolist() == [
        True,
        False,
        True,
        True,
        False,
    ]


def _scene(actors, lengths, widths):
    """One frame: the ego at the origin heading +x (4 m long: the camera at x = 2), actors at rest."""
    clip = hand_clip([0.0], [static(x, y, 1) for x, y in actors])
    clip.set(keys.CLIP_ACTOR_LENGTH, torch.tensor([lengths]))
    clip.set(keys.CLIP_ACTOR_WIDTH, torch.tensor([widths]))
    return clip


def test_a_truck_hides_the_car_behind_it():
    # camera at (2, 0); truck x in [10, 14], y in [-1.25, 1.25]: its shadow at x = 30 is |y| < 2.7 wide.
    clip = _scene(
        [(12.0, 0.0), (30.0, 0.0), (30.0, 5.0), (-10.0, 0.0), (70.0, 0.0)],
        [4.0, 4.5, 4.5, 4.5, 4.5],
        [2.5, 1.9, 1.9, 1.9, 1.9],
    )
    detected = camera_perception(clip, EXACT)[keys.CLIP_ACTOR_DETECTED][0]
    # truck seen; car behind it hidden; car beside the shadow seen; behind the ego out of view; beyond 50 m.
    assert detected.tolist() == [True, False, True, False, False]


def test_occlusion_needs_every_sight_line_blocked():
    # A car half behind a small box: its left corners are visible, so it is not wholly occluded.
    camera = torch.zeros(1, 2)
    xy = torch.tensor([[[20.0, 0.0], [10.0, -1.0]]])
    heading = torch.zeros(1, 2)
    corners = box_corners(xy, heading, torch.tensor([[4.5, 1.0]]), torch.tensor([[1.9, 1.0]]))
    points = torch.cat((xy.unsqueeze(2), corners), dim=2)
    assert occluded(camera, points, corners, torch.ones(1, 2, dtype=torch.bool)).tolist() == [[False, False]]


def test_noise_and_drops_follow_the_config():
    T = 400
    clip = hand_clip([0.0] * T, [static(30.0, 0.0, T)])
    config = CameraConfig(position_noise=(0.1, 0.01), velocity_noise=0.5, drop_probability=0.25)
    seen = camera_perception(clip, config, generator=torch.Generator().manual_seed(0))
    detected = seen[keys.CLIP_ACTOR_DETECTED][:, 0]
    assert 0.68 < detected.float().mean().item() < 0.82  # 75 % kept
    error = seen[keys.CLIP_ACTOR_OBSERVED_XY][detected, 0] - torch.tensor([30.0, 0.0])
    assert error.std().item() == pytest.approx(0.1 + 0.01 * 30.0, rel=0.15)  # σ = a + b · distance
    assert seen[keys.CLIP_ACTOR_OBSERVED_VELOCITY][detected, 0].std().item() == pytest.approx(0.5, rel=0.15)
    assert (seen[keys.CLIP_ACTOR_OBSERVED_XY][~detected] == 0).all()


def test_perceived_reads_the_detections_or_the_ground_truth():
    clip = _scene([(12.0, 0.0), (30.0, 0.0)], [4.0, 4.5], [2.5, 1.9])
    mask, xy, _ = perceived(clip)
    assert mask.tolist() == [[True, True]] and torch.equal(
        xy, clip.get(keys.CLIP_ACTOR_XY)
    )  # no detections stored
    clip.update(camera_perception(clip, EXACT))
    assert perceived(clip)[0].tolist() == [[True, False]]
    assert perceived(clip, "oracle")[0].tolist() == [[True, True]]
    with pytest.raises(ValueError, match="perception"):
        perceived(clip, "lidar")


def test_windows_take_candidates_and_history_from_the_camera_but_targets_from_the_ground_truth():
    K, H, T = 2, 2, 4
    clip = hand_clip([0.0] * T, [static(12.0, 0.0, T), static(30.0, 0.0, T)])
    clip.set(keys.CLIP_ACTOR_LENGTH, torch.tensor([[4.0, 4.5]] * T))
    clip.set(keys.CLIP_ACTOR_WIDTH, torch.tensor([[2.5, 1.9]] * T))
    clip.update(camera_perception(clip, EXACT))  # the car at 30 m is hidden by the truck
    clip.get(keys.CLIP_ACTOR_OBSERVED_XY)[:, 0, 1] = 0.5  # the camera sees the truck 0.5 m to the left
    frames = _frames(clip, K, H)
    camera = build_windows(frames, history_len=K, horizon=H, max_objects=2, curve_decay=1.0)
    oracle = build_windows(
        frames, history_len=K, horizon=H, max_objects=2, curve_decay=1.0, perception="oracle"
    )
    assert camera.get(keys.OBJECT_MASK).tolist() == [[True, False]]
    assert oracle.get(keys.OBJECT_MASK).tolist() == [[True, True]]
    assert camera.get(keys.OBJECT_STATE)[0, 0, 1].item() == pytest.approx(0.5)  # observed y
    assert oracle.get(keys.OBJECT_STATE)[0, 0, 1].item() == pytest.approx(0.0)
    torch.testing.assert_close(
        camera.get(keys.TARGET_XY)[0, 0], torch.tensor([[12.0, 0.0]] * H)
    )  # ground truth


def _frames(clip, K, H):
    # The [1, K+H] frames of a ClipDataset row anchored at frame K-1 (bookkeeping of data.frame_storage).
    from torchrl_riskworld.data.clip_format import ClipAnnotation
    from torchrl_riskworld.data.frame_storage import _frame_items

    items = _frame_items(
        clip, ClipAnnotation(name="c", scenario_type="non-interactive"), clip=0, start=0, slots=2
    )
    return items[: K + H].unsqueeze(0)


def test_with_a_seed_an_actors_detections_do_not_depend_on_the_other_actors():
    """Drawn per actor (a look-alike pair's branches share an actor's noise though one sees more actors)."""
    T = 50
    config = CameraConfig(position_noise=(0.1, 0.01), velocity_noise=0.5, drop_probability=0.25)

    def clip_of(ids_xy):
        clip = hand_clip([0.0] * T, [static(x, y, T) for _, (x, y) in ids_xy])
        clip.set(keys.CLIP_ACTOR_ID, torch.tensor([[i for i, _ in ids_xy]] * T))
        return clip

    alone = camera_perception(clip_of([(7, (30.0, 0.0))]), config, seed=3)
    crowded = camera_perception(
        clip_of([(4, (20.0, 6.0)), (7, (30.0, 0.0)), (9, (25.0, -6.0))]), config, seed=3
    )
    for key in alone:
        assert torch.equal(alone[key][:, 0], crowded[key][:, 1]), key
    assert not torch.equal(
        crowded[keys.CLIP_ACTOR_OBSERVED_XY][:, 0], crowded[keys.CLIP_ACTOR_OBSERVED_XY][:, 2]
    )
    other = camera_perception(clip_of([(7, (30.0, 0.0))]), config, seed=4)
    assert not torch.equal(alone[keys.CLIP_ACTOR_OBSERVED_XY], other[keys.CLIP_ACTOR_OBSERVED_XY])
    assert camera_perception(clip_of([]), config, seed=3)[keys.CLIP_ACTOR_DETECTED].shape == (T, 0)
    with pytest.raises(ValueError, match="not both"):
        camera_perception(clip_of([(7, (30.0, 0.0))]), config, seed=3, generator=torch.Generator())
