"""One clip on disk: a memory-mapped TensorDict of its frames plus a JSON annotation.

A clip directory holds the TensorDict written by ``TensorDict.memmap`` (keys ``keys.CLIP_*``,
batch size [T]), ``annotation.json`` (:class:`ClipAnnotation`) and, for rendered clips, the RGB
frames in ``frames.npz`` (``keys.CLIP_RGB`` [T, Hpx, Wpx, 3] uint8, compressed: top-down
renderings shrink ~400×, where a memory map would hold 17 MB per clip). :func:`save_clip`
writes everything into a temporary sibling directory and renames it into place, so a reader
never sees a partial clip; :func:`load_clip` and :func:`load_frames` validate what they read
and name the offending file on any error.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_riskworld import keys
from torchrl_riskworld.data.safe_io import as_key, load_array, load_memmap

CLIPS_DIR = "clips"  # a dataset holds its clips in DIR/clips/{type}/{name}/
SPLIT_FILE = "split.json"  # and its split in DIR/split.json
ANNOTATION_FILE = "annotation.json"
#: A dataset's splits: by map (train / val / test, as RiskBench splits by town) and ``test_novel``, on the
#: test maps with manoeuvre families and parameter ranges that no other split has.
SPLITS = ("train", "val", "test", "test_novel")
#: The splits every results table reports.
TEST_SPLITS = ("test", "test_novel")
FRAMES_FILE = "frames.npz"

#: Clip keys every clip must hold, with their trailing shape after [T] (M = actor slots).
REQUIRED_CLIP_KEYS: dict[tuple[str, ...] | str, tuple[str | int, ...]] = {
    keys.CLIP_FRAME: (),
    keys.CLIP_EGO_XY: (2,),
    keys.CLIP_EGO_HEADING: (),
    keys.CLIP_EGO_SPEED: (),
    keys.CLIP_EGO_ACCELERATION: (),
    keys.CLIP_EGO_YAW_RATE: (),
    keys.CLIP_EGO_LENGTH: (),
    keys.CLIP_EGO_WIDTH: (),
    keys.CLIP_ACTOR_ID: ("M",),
    keys.CLIP_ACTOR_PRESENT: ("M",),
    keys.CLIP_ACTOR_XY: ("M", 2),
    keys.CLIP_ACTOR_HEADING: ("M",),
    keys.CLIP_ACTOR_VELOCITY: ("M", 2),
    keys.CLIP_ACTOR_LENGTH: ("M",),
    keys.CLIP_ACTOR_WIDTH: ("M",),
    keys.CLIP_ACTOR_CATEGORY: ("M",),
    keys.CLIP_ACTOR_BOX: ("M", 4),
    keys.CLIP_ACTOR_BOX_VISIBLE: ("M",),
}
#: Perception keys (:mod:`~torchrl_riskworld.data.perception`): a clip holds all of them or none.
OPTIONAL_CLIP_KEYS: dict[tuple[str, ...] | str, tuple[str | int, ...]] = {
    keys.CLIP_ACTOR_DETECTED: ("M",),
    keys.CLIP_ACTOR_OBSERVED_XY: ("M", 2),
    keys.CLIP_ACTOR_OBSERVED_VELOCITY: ("M", 2),
}
#: Every key a clip's memory map may hold; anything else on disk is refused (``load_clip``).
CLIP_SCHEMA = (*REQUIRED_CLIP_KEYS, *OPTIONAL_CLIP_KEYS)
_BOOL_KEYS = (keys.CLIP_ACTOR_PRESENT, keys.CLIP_ACTOR_BOX_VISIBLE)
_INT_KEYS = (keys.CLIP_FRAME, keys.CLIP_ACTOR_ID, keys.CLIP_ACTOR_CATEGORY)


class CorruptClipError(ValueError):
    """A clip on disk is unreadable or inconsistent; the message names the file."""


@dataclass
class ClipAnnotation:
    """What a clip is about, in RiskBench's terms.

    Attributes:
        name: scenario key, unique in a dataset (RiskBench style ``<basic>_<variant>``).
        scenario_type: one of ``keys.SCENARIO_TYPES``.
        risk_actor_ids: annotated risk actors, the first one is the one the metrics use
            (empty for non-interactive; obstacle clips may list several).
        event_interval: [a, b] frames of the event (a = b for a collision's impact), or None.
        behavior_window: [start, end] inclusive frames in which the risk actor counts as positive
            for interactive and obstacle clips (RiskBench's ``behavior``); None otherwise.
        critical_frame: the frame RiskBench's PIC is anchored at, or None (non-interactive).
        road_family: e.g. ``"highway"``, ``"merge"``, ``"intersection"``, ``"roundabout"``.
        layout_id: road family + geometry parameters; the unit of the train/val/test split.
        split: one of :data:`SPLITS` (None until assigned).
        seed: generator seed of the clip, if generated.
        fps: frames per second.
        source: ``"highway-env"`` or ``"riskbench"``.
        extra: anything else worth keeping (free-form, JSON-serialisable).
    """

    name: str
    scenario_type: str
    risk_actor_ids: list[int] = field(default_factory=list)
    event_interval: list[int] | None = None
    behavior_window: list[int] | None = None
    critical_frame: int | None = None
    road_family: str = ""
    layout_id: str = ""
    split: str | None = None
    seed: int | None = None
    fps: int = 20
    source: str = "highway-env"
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scenario_type not in keys.SCENARIO_TYPES:
            raise ValueError(f"scenario_type must be one of {keys.SCENARIO_TYPES}, got {self.scenario_type!r}")
        has_risk = self.scenario_type != "non-interactive"
        if has_risk and not self.risk_actor_ids:
            raise ValueError(f"{self.name}: a {self.scenario_type} clip needs at least one risk actor")
        if not has_risk and self.risk_actor_ids:
            raise ValueError(f"{self.name}: a non-interactive clip has no risk actor")
        for name in ("event_interval", "behavior_window"):
            interval = getattr(self, name)
            if interval is not None and (len(interval) != 2 or interval[0] > interval[1]):
                raise ValueError(f"{self.name}: {name} must be [start, end] with start <= end, got {interval}")
        if self.split is not None and self.split not in SPLITS:
            raise ValueError(f"{self.name}: split must be one of {SPLITS}, got {self.split!r}")

    @property
    def type_index(self) -> int:
        """Index of the scenario type in ``keys.SCENARIO_TYPES`` (the ``scenario_type`` key's value)."""
        return keys.SCENARIO_TYPES.index(self.scenario_type)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict) -> ClipAnnotation:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown annotation fields {sorted(unknown)}")
        return cls(**values)


def clip_from_rows(
    frame: torch.Tensor,
    ego: torch.Tensor,
    actor_id: torch.Tensor,
    present: torch.Tensor,
    actors: torch.Tensor,
    box: torch.Tensor | None = None,
    box_visible: torch.Tensor | None = None,
) -> TensorDict:
    """A clip TensorDict from per-frame rows in the recorders' field order.

    The one place the clip keys are filled from rows: the simulator's recorder
    (:meth:`~torchrl_riskworld.data.scenarios.simulation.Simulation.to_clip`) and the live
    histories of :mod:`torchrl_riskworld.rl.world` both use it.

    Args:
        frame: frame numbers.
        ego: ``x, y`` [m], ``heading`` [rad], ``speed`` [m/s], ``acceleration`` [m/s²],
            ``yaw_rate`` [rad/s], ``length``, ``width`` [m] per frame (``keys.WORLD_EGO_FIELDS``).
        actor_id: the id of each actor slot.
        present: actor in the frame.
        actors: ``x, y``, ``heading``, ``vx, vy``, ``length``, ``width``, ``category`` per slot and
            frame (``keys.WORLD_OBJECT_FIELDS``), zero where absent.
        box, box_visible: pixel boxes x1 y1 x2 y2 and their visibility (default: zero, invisible).

    Shapes:
        frame: [T]; ego: [T, 8]; actor_id: [M]; present: [T, M]; actors: [T, M, 8];
        box: [T, M, 4]; box_visible: [T, M]. Returns a TensorDict of batch size [T].
    """
    T, M = present.shape
    ego, actors = ego.float(), actors.float()
    if box is None:
        box = actors.new_zeros(T, M, 4)
    if box_visible is None:
        box_visible = torch.zeros(T, M, dtype=torch.bool, device=present.device)
    return TensorDict(
        {
            keys.CLIP_FRAME: frame,
            keys.CLIP_EGO_XY: ego[:, 0:2],
            keys.CLIP_EGO_HEADING: ego[:, 2],
            keys.CLIP_EGO_SPEED: ego[:, 3],
            keys.CLIP_EGO_ACCELERATION: ego[:, 4],
            keys.CLIP_EGO_YAW_RATE: ego[:, 5],
            keys.CLIP_EGO_LENGTH: ego[:, 6],
            keys.CLIP_EGO_WIDTH: ego[:, 7],
            keys.CLIP_ACTOR_ID: actor_id.to(torch.int64).expand(T, M).clone(),
            keys.CLIP_ACTOR_PRESENT: present,
            keys.CLIP_ACTOR_XY: actors[..., 0:2],
            keys.CLIP_ACTOR_HEADING: actors[..., 2],
            keys.CLIP_ACTOR_VELOCITY: actors[..., 3:5],
            keys.CLIP_ACTOR_LENGTH: actors[..., 5],
            keys.CLIP_ACTOR_WIDTH: actors[..., 6],
            keys.CLIP_ACTOR_CATEGORY: actors[..., 7].round().long(),
            keys.CLIP_ACTOR_BOX: box,
            keys.CLIP_ACTOR_BOX_VISIBLE: box_visible,
        },
        batch_size=[T],
    )


def validate_clip(td: TensorDictBase, annotation: ClipAnnotation, where: str = "clip") -> None:
    """Raise :class:`CorruptClipError` unless ``td`` and ``annotation`` form a consistent clip."""
    if td.batch_dims != 1 or td.batch_size[0] < 1:
        raise CorruptClipError(f"{where}: batch size must be [T] with T >= 1, got {list(td.batch_size)}")
    T = td.batch_size[0]
    present = set(td.keys(include_nested=True, leaves_only=True))
    missing = [key for key in REQUIRED_CLIP_KEYS if key not in present]
    if missing:
        raise CorruptClipError(f"{where}: missing keys {missing}")
    known = {as_key(key) for key in (*CLIP_SCHEMA, keys.CLIP_RGB)}
    unknown = sorted(key for key in map(as_key, present) if key not in known)
    if unknown:
        raise CorruptClipError(f"{where}: keys {unknown} are not clip keys (REQUIRED_CLIP_KEYS, OPTIONAL_CLIP_KEYS)")
    M = td.get(keys.CLIP_ACTOR_ID).shape[1] if td.get(keys.CLIP_ACTOR_ID).ndim == 2 else -1
    optional = [key for key in OPTIONAL_CLIP_KEYS if key in present]
    if optional and len(optional) != len(OPTIONAL_CLIP_KEYS):
        missing = [key for key in OPTIONAL_CLIP_KEYS if key not in present]
        raise CorruptClipError(f"{where}: perception keys {optional} without {missing}")
    if optional and td.get(keys.CLIP_ACTOR_DETECTED).dtype != torch.bool:
        raise CorruptClipError(f"{where}: {keys.CLIP_ACTOR_DETECTED!r} must be bool")
    for key, trailing in {**REQUIRED_CLIP_KEYS, **{key: OPTIONAL_CLIP_KEYS[key] for key in optional}}.items():
        expected = (T, *(M if s == "M" else s for s in trailing))
        shape = tuple(td.get(key).shape)
        if shape != expected:
            raise CorruptClipError(f"{where}: {key!r} has shape {shape}, expected {expected}")
    for key in _BOOL_KEYS:
        if td.get(key).dtype != torch.bool:
            raise CorruptClipError(f"{where}: {key!r} must be bool, got {td.get(key).dtype}")
    for key in _INT_KEYS:
        if td.get(key).dtype != torch.int64:
            raise CorruptClipError(f"{where}: {key!r} must be int64, got {td.get(key).dtype}")
    frames = td.get(keys.CLIP_FRAME)
    if T > 1 and not bool((frames[1:] - frames[:-1] == 1).all()):
        raise CorruptClipError(f"{where}: frames are not consecutive")
    ids = td.get(keys.CLIP_ACTOR_ID)
    if not bool((ids == ids[:1]).all()):
        raise CorruptClipError(f"{where}: an actor slot changes id over the clip")
    if M and len(set(ids[0].tolist())) != M:
        raise CorruptClipError(f"{where}: actor ids are not unique")
    first, last = int(frames[0]), int(frames[-1])
    if annotation.critical_frame is not None and not first <= annotation.critical_frame <= last:
        raise CorruptClipError(f"{where}: critical frame {annotation.critical_frame} outside [{first}, {last}]")
    if annotation.risk_actor_ids:
        slot_of = {int(i): m for m, i in enumerate(ids[0].tolist())}
        risk = annotation.risk_actor_ids[0]
        if risk not in slot_of:
            raise CorruptClipError(f"{where}: risk actor {risk} is not among the clip's actors")
        if annotation.critical_frame is not None:
            at = annotation.critical_frame - first
            if not bool(td.get(keys.CLIP_ACTOR_PRESENT)[at, slot_of[risk]]):
                raise CorruptClipError(f"{where}: risk actor {risk} is not present at the critical frame")


def save_clip(directory: str | os.PathLike, td: TensorDictBase, annotation: ClipAnnotation) -> Path:
    """Write a clip atomically to ``directory`` (which must not exist yet) and return its path.

    Everything goes to a temporary sibling first and is renamed into place: an interrupted
    write leaves no directory under the final name.
    """
    directory = Path(directory)
    validate_clip(td, annotation, where=str(directory))
    if directory.exists():
        raise FileExistsError(f"{directory} already exists")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = directory.with_name(f".{directory.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        frames = td.get(keys.CLIP_RGB, None)
        td.exclude(keys.CLIP_RGB).memmap(prefix=tmp, copy_existing=True)
        if frames is not None:
            if frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
                raise ValueError(f"{keys.CLIP_RGB!r} must be uint8 [T, H, W, 3], got {frames.dtype} {list(frames.shape)}")
            with open(tmp / FRAMES_FILE, "wb") as f:
                np.savez_compressed(f, rgb=frames.numpy())
        with open(tmp / ANNOTATION_FILE, "w") as f:
            f.write(annotation.to_json())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, directory)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return directory


def load_annotation(directory: str | os.PathLike) -> ClipAnnotation:
    """The annotation of a clip directory, with errors naming the file."""
    path = Path(directory) / ANNOTATION_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no clip annotation (is {directory} a clip directory?)")
    try:
        return ClipAnnotation.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError, ValueError) as err:
        raise CorruptClipError(f"{path}: unreadable annotation ({err})") from err


def load_clip(directory: str | os.PathLike) -> tuple[TensorDict, ClipAnnotation]:
    """Read and validate a clip written by :func:`save_clip`.

    Returns the frames as a memory-mapped TensorDict (nothing is copied into memory) and the
    annotation. A missing, truncated or inconsistent file raises with its path. Nothing is
    unpickled: the stored metadata must describe plain tensors of :data:`CLIP_SCHEMA` only
    (``data.safe_io.check_memmap_tree``); a non-tensor leaf or a key outside the schema raises
    :class:`CorruptClipError` naming the file and the key, before tensordict reads anything.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such clip directory")
    annotation = load_annotation(directory)
    td = load_memmap(directory, CLIP_SCHEMA, CorruptClipError)
    validate_clip(td, annotation, where=str(directory))
    return td, annotation


def has_frames(directory: str | os.PathLike) -> bool:
    """Whether a clip directory stores RGB frames."""
    return (Path(directory) / FRAMES_FILE).is_file()


def load_frames(directory: str | os.PathLike) -> torch.Tensor:
    """The RGB frames of a rendered clip, [T, Hpx, Wpx, 3] uint8, decompressed into memory."""
    path = Path(directory) / FRAMES_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the clip has no frames (generated with --no-render?)")
    frames = torch.from_numpy(load_array(path, CorruptClipError, member="rgb"))  # never unpickles
    meta = json.loads((Path(directory) / "meta.json").read_text())
    if frames.ndim != 4 or frames.shape[0] != meta["shape"][0] or frames.dtype != torch.uint8:
        raise CorruptClipError(f"{path}: frames {list(frames.shape)} {frames.dtype} do not match the clip's "
                               f"{meta['shape'][0]} frames")  # fmt: skip
    return frames
