import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation, validate_clip
from torchrl_riskworld.data.windows import observation_windows
from torchrl_riskworld.rl.world import FrameHistory, clip_from_world, world_rows


def frames(T=5, N=3, generator=None):
    g = torch.Generator().manual_seed(0) if generator is None else generator
    ego = torch.randn(T, 8, generator=g)
    objects = torch.randn(T, N, 8, generator=g)
    ego[:, 6:8] = (
        ego[:, 6:8].abs() + 1.0
    )  # lengths and widths are sizes (validate_clip refuses negative ones)
    objects[..., 5:7] = objects[..., 5:7].abs() + 0.5
    objects[..., 7] = torch.randint(0, len(keys.OBJECT_CATEGORIES), (T, N), generator=g).float()
    # actors enter and leave; slots are per frame (actor 4 moves from slot 2 to slot 0)
    ids = torch.tensor([[4, -1, 2], [2, -1, 4], [-1, -1, -1], [9, 2, -1], [4, 9, 2]])[:T, :N]
    objects[ids < 0] = 0.0
    return ego, objects, ids


def test_clip_slots_are_the_sorted_ids_and_rows_round_trip():
    ego, objects, ids = frames()
    clip = clip_from_world(ego, objects, ids)
    assert clip.get(keys.CLIP_ACTOR_ID)[0].tolist() == [2, 4, 9]
    assert clip.get(keys.CLIP_ACTOR_PRESENT).tolist() == [
        [True, True, False],
        [True, True, False],
        [False, False, False],
        [True, False, True],
        [True, True, True],
    ]
    assert clip.get(keys.CLIP_FRAME).tolist() == [1, 2, 3, 4, 5]
    for t in range(5):
        ego_t, objects_t = world_rows(clip, t, ids[t])
        torch.testing.assert_close(ego_t, ego[t])
        torch.testing.assert_close(objects_t, objects[t])


def test_the_clip_is_valid_and_observation_windows_read_it():
    ego, objects, ids = frames()
    clip = clip_from_world(ego, objects, ids)
    validate_clip(clip, ClipAnnotation(name="live", scenario_type="non-interactive"), where="world clip")
    window = observation_windows(clip, history_len=3, max_objects=4, radius=1e9)
    # frame 4 (0-based) sees actors 2, 4, 9; actor 9 was absent at frame 2 and seen at frame 3
    assert sorted(window.get(keys.OBJECT_ID)[0, :3].tolist()) == [2, 4, 9]
    slot_9 = window.get(keys.OBJECT_ID)[0].tolist().index(9)
    assert window.get(keys.OBJECT_HISTORY_MASK)[0, slot_9].tolist() == [False, True, True]


def test_an_empty_history_still_makes_a_clip():
    T, N = 2, 3
    clip = clip_from_world(torch.zeros(T, 8), torch.zeros(T, N, 8), torch.full((T, N), -1))
    assert (
        clip.get(keys.CLIP_ACTOR_ID).tolist() == [[-1], [-1]] and not clip.get(keys.CLIP_ACTOR_PRESENT).any()
    )
    window = observation_windows(clip, history_len=2, max_objects=N)
    assert not window.get(keys.OBJECT_MASK).any() and (window.get(keys.OBJECT_ID) == -1).all()


def test_a_frame_without_any_actor_slot():
    ego, objects, ids = frames(T=1, N=3)
    full = clip_from_world(ego, objects, torch.full((1, 3), -1))
    clip = full.exclude(keys.ACTORS)
    for key, value in full.get(keys.ACTORS).items():  # a clip with M = 0
        clip.set((keys.ACTORS, key), value[:, :0])
    world_ego, world_objects = world_rows(clip, 0, torch.full((3,), -1))
    torch.testing.assert_close(world_ego, ego[0].float())
    assert world_objects.shape == (3, len(keys.WORLD_OBJECT_FIELDS)) and (world_objects == 0).all()
    window = observation_windows(clip, history_len=2, max_objects=3)
    assert not window.get(keys.OBJECT_MASK).any()


def test_errors_name_the_problem():
    ego, objects, ids = frames()
    clip = clip_from_world(ego, objects, ids)
    with pytest.raises(ValueError, match=r"actors \[9\] are not present at frame 0"):
        world_rows(clip, 0, torch.tensor([9, -1, -1]))
    with pytest.raises(ValueError, match="do not fit ids"):
        clip_from_world(ego[:, :7], objects, ids)


def test_frame_history_is_the_window_of_the_last_k_frames():
    history = FrameHistory(history_len=3)
    for t in range(5):  # the ego drives +x at 20 m/s, actor 7 is 10 m ahead at 15 m/s
        ego = torch.tensor([1.0 * t, 0.0, 0.0, 20.0, 0.0, 0.0, 4.5, 2.0])
        objects = torch.zeros(2, 8)
        objects[0] = torch.tensor([10.0 + 0.75 * t, 0.0, 0.0, 15.0, 0.0, 4.5, 2.0, 0.0])
        history.append(ego, objects, torch.tensor([7, -1]))
        window = history.window(max_objects=2)
        assert window.batch_size == (1,)
        assert window[keys.OBJECT_HISTORY_MASK][0, 0].tolist() == [False] * (2 - min(t, 2)) + [True] * (
            min(t, 2) + 1
        )
    assert window[keys.OBJECT_ID].tolist() == [[7, -1]]
    torch.testing.assert_close(window[keys.OBJECT_STATE][0, 0, :4], torch.tensor([9.0, 0.0, -5.0, 0.0]))
    # the three frames are t = 2, 3, 4: the gap closes by 0.25 m per frame
    torch.testing.assert_close(window[keys.OBJECT_HISTORY][0, 0, :, 0], torch.tensor([9.5, 9.25, 9.0]))
    assert len(history) == 3
    history.clear()
    with pytest.raises(ValueError, match="empty"):
        history.window(max_objects=2)
