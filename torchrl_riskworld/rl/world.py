"""The world-frame rows a live env observation carries, to and from the clip format.

:func:`world_rows` reads ``keys.WORLD_EGO`` [8] / ``keys.WORLD_OBJECTS`` [N, 8] of a frame out of a clip;
:func:`clip_from_world` turns a history of such frames back into a clip with stable actor slots, which
:func:`~torchrl_riskworld.data.windows.observation_windows` reads. The two are inverse on the candidates
(``docs/rl.md``).

Examples:
    >>> import torch
    >>> ego = torch.tensor([[0.0, 0, 0, 20, 0, 0, 4.5, 2], [1.0, 0, 0, 20, 0, 0, 4.5, 2]])  # [T=2, 8]
    >>> objects = torch.zeros(2, 3, 8)
    >>> objects[:, 0, 0] = torch.tensor([30.0, 31.0])  # actor 7, 30 m ahead, moving 1 m per frame
    >>> ids = torch.tensor([[7, -1, -1], [7, -1, -1]])
    >>> clip = clip_from_world(ego, objects, ids)
    >>> clip["actors", "id"][0].tolist(), clip["actors", "xy"][:, 0, 0].tolist()
    ([7], [30.0, 31.0])
    >>> ego_t, objects_t = world_rows(clip, 1, ids[1])
    >>> torch.equal(objects_t, objects[1]), torch.equal(ego_t, ego[1])
    (True, True)
"""

from __future__ import annotations

import math
from collections import deque

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import clip_from_rows
from torchrl_riskworld.data.windows import observation_windows

EGO_DIM = len(keys.WORLD_EGO_FIELDS)
OBJECT_DIM = len(keys.WORLD_OBJECT_FIELDS)
_EGO_KEYS = (
    keys.CLIP_EGO_XY,
    keys.CLIP_EGO_HEADING,
    keys.CLIP_EGO_SPEED,
    keys.CLIP_EGO_ACCELERATION,
    keys.CLIP_EGO_YAW_RATE,
    keys.CLIP_EGO_LENGTH,
    keys.CLIP_EGO_WIDTH,
)
_ACTOR_KEYS = (
    keys.CLIP_ACTOR_XY,
    keys.CLIP_ACTOR_HEADING,
    keys.CLIP_ACTOR_VELOCITY,
    keys.CLIP_ACTOR_LENGTH,
    keys.CLIP_ACTOR_WIDTH,
    keys.CLIP_ACTOR_CATEGORY,
)


def world_rows(clip: TensorDictBase, frame_index: int, ids: Tensor) -> tuple[Tensor, Tensor]:
    """The ego and the actors ``ids`` at one frame of a clip, as ``keys.WORLD_*`` rows.

    Args:
        clip: a clip in the on-disk format (:mod:`torchrl_riskworld.data.clip_format`).
        frame_index: 0-based frame.
        ids: actor ids, -1 for an empty slot; every other id must be present at that frame.

    Shapes:
        ids: [N]. Returns ``(ego, objects)``: [8] and [N, 8], zeros in empty slots.
    """
    (N,) = ids.shape
    ego = torch.cat([clip.get(key)[frame_index].float().reshape(-1) for key in _EGO_KEYS])  # [8]
    slots = clip.get(keys.CLIP_ACTOR_ID)[frame_index]  # [M]
    present = clip.get(keys.CLIP_ACTOR_PRESENT)[frame_index]  # [M]
    match = (
        (ids.unsqueeze(-1) == slots.unsqueeze(0)) & present.unsqueeze(0) & (ids >= 0).unsqueeze(-1)
    )  # [N, M]
    missing = (ids >= 0) & ~match.any(-1)
    if missing.any():
        raise ValueError(f"actors {ids[missing].tolist()} are not present at frame {frame_index} of the clip")
    if slots.numel() == 0:  # nobody recorded at all: every slot is empty
        return ego, torch.zeros(N, OBJECT_DIM)
    slot = match.float().argmax(-1)  # [N], meaningless where ids < 0
    rows = torch.cat([clip.get(key)[frame_index][slot].float().reshape(N, -1) for key in _ACTOR_KEYS], dim=-1)
    return ego, rows.masked_fill(~(ids >= 0).unsqueeze(-1), 0.0)  # [N, 8]


def clip_from_world(ego: Tensor, objects: Tensor, ids: Tensor) -> TensorDict:
    """A clip (stable actor slots) from T frames of ``keys.WORLD_*`` rows in per-frame slots.

    Actor slots are the ids seen in any frame, sorted; at least one slot (id -1, never present)
    so that a history without any actor is still a valid clip. Boxes are zero and invisible (a
    live env without a renderer has none); frames are numbered from 1.

    Args:
        ego: ``keys.WORLD_EGO`` rows.
        objects: ``keys.WORLD_OBJECTS`` rows.
        ids: their actor ids, -1 for empty slots.

    Shapes:
        ego: [T, 8]; objects: [T, N, 8]; ids: [T, N]. Returns a TensorDict of batch size [T] with M
        actor slots, M = max(1, number of distinct ids).
    """
    T, N = ids.shape
    if ego.shape != (T, EGO_DIM) or objects.shape != (T, N, OBJECT_DIM):
        raise ValueError(
            f"ego {tuple(ego.shape)} / objects {tuple(objects.shape)} do not fit ids {tuple(ids.shape)}: "
            f"expected ({T}, {EGO_DIM}) / ({T}, {N}, {OBJECT_DIM})"
        )
    valid = ids >= 0  # [T, N]
    seen = torch.unique(ids[valid])  # [M'] sorted
    M = max(1, seen.numel())
    actor_id = torch.full((M,), -1, dtype=torch.int64, device=ids.device)
    actor_id[: seen.numel()] = seen
    t, n = valid.nonzero(as_tuple=True)
    slot = torch.searchsorted(seen, ids[t, n])
    present = torch.zeros(T, M, dtype=torch.bool, device=ids.device)
    present[t, slot] = True
    values = objects.new_zeros(T, M, OBJECT_DIM)
    values[t, slot] = objects[t, n].to(values.dtype)
    return clip_from_rows(torch.arange(1, T + 1, device=ids.device), ego, actor_id, present, values)


class FrameHistory:
    """The last K frames of one env, as world-frame rows, and the model's inputs at the newest.

    Args:
        history_len: K.

    Examples:
        >>> import torch
        >>> from torchrl_riskworld import keys
        >>> history = FrameHistory(history_len=2)
        >>> ego = torch.tensor([0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 5.0, 2.0])  # x, y, heading, speed, ...
        >>> car = torch.tensor([[12.0, 0.0, 0.0, 8.0, 0.0, 5.0, 2.0, 0.0]])  # keys.WORLD_OBJECT_FIELDS
        >>> for _ in range(3):
        ...     history.append(ego, car, torch.tensor([7]))
        >>> window = history.window(max_objects=4)
        >>> len(history), window[keys.OBJECT_MASK].tolist(), window[keys.OBJECT_HISTORY_MASK][0, 0].tolist()
        (2, [[True, False, False, False]], [True, True])
    """

    def __init__(self, history_len: int):
        if history_len < 1:
            raise ValueError(f"history_len must be >= 1, got {history_len}")
        self.history_len = history_len
        self._frames: deque = deque(maxlen=history_len)

    def __len__(self) -> int:
        return len(self._frames)

    def clear(self) -> None:
        self._frames.clear()

    def append(self, ego: Tensor, objects: Tensor, ids: Tensor) -> None:
        """One frame: ``keys.WORLD_EGO`` [8], ``keys.WORLD_OBJECTS`` [N, 8], ``keys.OBJECT_ID`` [N]."""
        self._frames.append((ego, objects, ids))

    def window(self, max_objects: int) -> TensorDict:
        """Model inputs at the newest frame, batch size [1]: the env chose the candidates (no radius
        here), of which the nearest ``max_objects`` are kept."""
        if not self._frames:
            raise ValueError("FrameHistory is empty: append a frame first")
        clip = clip_from_world(*(torch.stack(parts) for parts in zip(*self._frames, strict=True)))
        return observation_windows(
            clip, history_len=self.history_len, max_objects=max_objects, radius=math.inf
        )
