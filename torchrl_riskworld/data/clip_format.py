"""One clip on disk: a memory-mapped TensorDict of its frames plus a JSON annotation (and RGB frames,
digests).

:func:`save_clip` writes a clip atomically; :func:`load_clip` and :func:`load_frames` validate what they read
(digests, types, values) and name the offending file; :func:`find_clips` lists a dataset's clips by split.
The files of a clip directory: ``docs/data.md``, "One clip on disk".
"""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_annotation import (  # re-exported: they were defined here
    SPLITS,
    TEST_SPLITS,  # noqa: F401
    ClipAnnotation,
    CorruptClipError,
    _describe,
)
from torchrl_riskworld.data.dataset_dir import CLIPS_DIR, SPLIT_FILE, check_complete, clip_dirs
from torchrl_riskworld.data.integrity import DIGEST_FILE, MissingDigestsWarning, verify_digests, write_digests
from torchrl_riskworld.data.json_io import read_json
from torchrl_riskworld.data.safe_io import as_key, load_array, load_memmap

ANNOTATION_FILE = "annotation.json"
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
_SIZE_KEYS = (keys.CLIP_EGO_LENGTH, keys.CLIP_EGO_WIDTH, keys.CLIP_ACTOR_LENGTH, keys.CLIP_ACTOR_WIDTH)
#: No position [m], speed [m/s], size [m] or pixel of a driving clip comes near it; a flipped exponent bit
# does.
FLOAT_LIMIT = 1e6
#: Sub-directories of a clip not covered by its digests (each feature cache carries its own).
DIGEST_SKIP = ("features",)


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
        raise CorruptClipError(
            f"{where}: keys {unknown} are not clip keys (REQUIRED_CLIP_KEYS, OPTIONAL_CLIP_KEYS)"
        )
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
    _check_values(td, sorted(present, key=as_key), where)
    frames = td.get(keys.CLIP_FRAME)
    if T > 1 and not bool((frames[1:] - frames[:-1] == 1).all()):
        raise CorruptClipError(f"{where}: frames are not consecutive")
    ids = td.get(keys.CLIP_ACTOR_ID)
    if not bool((ids == ids[:1]).all()):
        raise CorruptClipError(f"{where}: an actor slot changes id over the clip")
    if M and len(set(ids[0].tolist())) != M:
        raise CorruptClipError(f"{where}: actor ids are not unique")
    first, last = int(frames[0]), int(frames[-1])
    _check_annotation_frames(annotation, first, last, where)
    if annotation.risk_actor_ids:
        slot_of = {int(i): m for m, i in enumerate(ids[0].tolist())}
        risk = annotation.risk_actor_ids[0]
        if risk not in slot_of:
            raise CorruptClipError(f"{where}: risk actor {risk} is not among the clip's actors")
        if annotation.critical_frame is not None:
            at = annotation.critical_frame - first
            if not bool(td.get(keys.CLIP_ACTOR_PRESENT)[at, slot_of[risk]]):
                raise CorruptClipError(f"{where}: risk actor {risk} is not present at the critical frame")


def _key_name(key) -> str:
    return "/".join(as_key(key))


def _check_values(td: TensorDictBase, present: list, where: str) -> None:
    # Values a clip's dtypes allow but a clip cannot hold: non-finite or absurd floats, bools stored
    # as bytes other than 0 and 1, categories outside keys.OBJECT_CATEGORIES, negative sizes.
    for key in present:
        value = td.get(key)
        if value.dtype == torch.bool:
            raw = value.view(torch.uint8)  # a memory map holds bytes: 2..255 would read as True
            if bool((raw > 1).any()):
                at = tuple((raw > 1).nonzero()[0].tolist())
                raise CorruptClipError(
                    f"{where}: {_key_name(key)!r} holds byte {int(raw[at])} at index {list(at)}, "
                    f"not a bool (0 or 1)"
                )
        elif value.is_floating_point():
            bad = ~torch.isfinite(value) | (value.abs() > FLOAT_LIMIT)
            if bool(bad.any()):
                at = tuple(bad.nonzero()[0].tolist())
                raise CorruptClipError(
                    f"{where}: {_key_name(key)!r} holds {float(value[at])} at index {list(at)} "
                    f"(values must be finite and within ±{FLOAT_LIMIT:g})"
                )
    category = td.get(keys.CLIP_ACTOR_CATEGORY)
    if category.numel() and not bool(((category >= 0) & (category < len(keys.OBJECT_CATEGORIES))).all()):
        raise CorruptClipError(
            f"{where}: {_key_name(keys.CLIP_ACTOR_CATEGORY)!r} outside "
            f"[0, {len(keys.OBJECT_CATEGORIES)}) (keys.OBJECT_CATEGORIES)"
        )
    for key in _SIZE_KEYS:
        if bool((td.get(key) < 0).any()):
            raise CorruptClipError(f"{where}: {_key_name(key)!r} holds a negative size")


def _check_annotation_frames(annotation: ClipAnnotation, first: int, last: int, where: str) -> None:
    # Every frame the annotation names lies in the clip [first, last]; a critical frame lies in its
    # window (the behaviour window of interactive/obstacle clips, the impact interval of collisions).
    # RiskBench's published windows are kept as they are (its recordings may stop before a window's
    # end); its critical points all lie inside their windows (2,170 of 2,170 in its metadata).
    for name in ("event_interval", "behavior_window"):
        window = getattr(annotation, name)
        if (
            window is not None
            and annotation.source != "riskbench"
            and not first <= window[0] <= window[1] <= last
        ):
            raise CorruptClipError(
                f"{where}: {name} {window} is not inside the clip's frames [{first}, {last}]"
            )
    critical = annotation.critical_frame
    if critical is None:
        return
    if not first <= critical <= last:
        raise CorruptClipError(f"{where}: critical frame {critical} outside [{first}, {last}]")
    name = "event_interval" if annotation.scenario_type == "collision" else "behavior_window"
    window = getattr(annotation, name)
    if window is not None and not window[0] <= critical <= window[1]:
        raise CorruptClipError(f"{where}: critical_frame {critical} is not inside its {name} {window}")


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
                raise ValueError(
                    f"{keys.CLIP_RGB!r} must be uint8 [T, H, W, 3], got {frames.dtype} {list(frames.shape)}"
                )
            with open(tmp / FRAMES_FILE, "wb") as f:
                np.savez_compressed(f, rgb=frames.numpy())
        with open(tmp / ANNOTATION_FILE, "w") as f:
            f.write(annotation.to_json())
            f.flush()
            os.fsync(f.fileno())
        write_digests(tmp, skip=DIGEST_SKIP)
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
    values = read_json(path, error=CorruptClipError)
    try:
        return ClipAnnotation.from_dict(values)
    except (TypeError, ValueError) as err:
        raise CorruptClipError(f"{path}: invalid annotation: {err}") from err


def load_clip(directory: str | os.PathLike, *, verify: bool = True) -> tuple[TensorDict, ClipAnnotation]:
    """Read and validate a clip written by :func:`save_clip`.

    Returns the frames as a memory-mapped TensorDict (nothing is copied into memory) and the
    annotation. A missing, truncated or inconsistent file raises with its path. Nothing is
    unpickled: the stored metadata must describe plain tensors of :data:`CLIP_SCHEMA` only
    (``data.safe_io.check_memmap_tree``); a non-tensor leaf or a key outside the schema raises
    :class:`CorruptClipError` naming the file and the key, before tensordict reads anything.

    Args:
        directory: the clip directory.
        verify: check every file against ``digests.json`` (reads the whole clip once, ~1 ms per
            100 kB; docs/data.md). A clip without digests (written before them) loads with a
            :class:`~torchrl_riskworld.data.integrity.MissingDigestsWarning`. False skips the
            digests, not the type and value checks.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such clip directory")
    annotation = load_annotation(directory)
    td = load_memmap(directory, CLIP_SCHEMA, CorruptClipError)
    if verify and not verify_digests(directory, CorruptClipError, skip=DIGEST_SKIP):
        # One message per dataset (clips/{type}/{name}), so that Python shows it once, not once per clip.
        warnings.warn(
            f"{directory.parent.parent.parent}: clips without {DIGEST_FILE} (written before clips carried "
            f"digests): a changed byte cannot be detected; add them with "
            f"python -m torchrl_riskworld.data.generate --add-digests DATASET_DIR",
            MissingDigestsWarning,
            stacklevel=2,
        )
    validate_clip(td, annotation, where=str(directory))
    return td, annotation


def read_split_file(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """A dataset's ``split.json``, checked: ``{"clips": {name: split}, "layouts": {layout_id: split}}``.

    Raises:
        CorruptClipError: not JSON, not that shape, or a split outside :data:`SPLITS` (names the file and
        field).
    """
    path = Path(path)
    try:
        values = read_json(path, error=CorruptClipError)
    except OSError as err:
        raise CorruptClipError(f"{path}: unreadable ({type(err).__name__}: {err})") from err
    if not isinstance(values, dict):
        raise CorruptClipError(
            f"{path}: must be a JSON object {{'clips': {{name: split}}, ...}}, got {_describe(values)}"
        )
    for field_name in ("clips", "layouts"):
        entries = values.get(field_name, {})
        if not isinstance(entries, dict):
            raise CorruptClipError(
                f"{path}: field {field_name!r} must be an object {{name: split}}, got {_describe(entries)}"
            )
        bad = [(name, split) for name, split in entries.items() if split not in SPLITS]
        if bad:
            raise CorruptClipError(
                f"{path}: field {field_name!r}: {bad[0][0]!r} has split {bad[0][1]!r}, not one of {SPLITS}"
            )
    return {"clips": values.get("clips", {}), "layouts": values.get("layouts", {})}


def find_clips(dataset_dir: str | os.PathLike, split: str | None = None) -> list[tuple[Path, ClipAnnotation]]:
    """The clip directories ``dataset_dir/clips/{type}/{name}/`` of a split, in path order, with annotations.

    A clip's split is its annotation's ``split``, else the one ``split.json`` lists for its name.
    ``split=None`` keeps every clip.

    Raises:
        IncompleteDatasetError: a dataset the generator has not finished (``dataset_dir.check_complete``).
        ValueError: ``dataset_dir`` holds no clip, or none of ``split``; the message names it.
    """
    root = Path(dataset_dir)
    if split is not None and split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS} or None, got {split!r}")
    if not root.is_dir():
        raise ValueError(f"{root}: no such dataset directory")
    check_complete(root)
    directories = clip_dirs(root)
    if not directories:
        raise ValueError(f"{root}: no clips (expected {root / CLIPS_DIR}/{{type}}/{{name}}/ directories)")
    listed: dict[str, str] = {}
    split_file = root / SPLIT_FILE
    if split is not None and split_file.is_file():
        listed = read_split_file(split_file)[
            "clips"
        ]  # CorruptClipError (a ValueError) naming the file and field
    found = []
    for path in directories:
        annotation = load_annotation(path)
        clip_split = annotation.split if annotation.split is not None else listed.get(annotation.name)
        if split is None or clip_split == split:
            found.append((path, annotation))
    if not found:
        raise ValueError(f"{root}: no clips of split {split!r} among its {len(directories)} clips")
    return found


def has_frames(directory: str | os.PathLike) -> bool:
    """Whether a clip directory stores RGB frames."""
    return (Path(directory) / FRAMES_FILE).is_file()


def load_frames(directory: str | os.PathLike) -> torch.Tensor:
    """The RGB frames of a rendered clip, [T, Hpx, Wpx, 3] uint8, decompressed into memory."""
    path = Path(directory) / FRAMES_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the clip has no frames (generated with --no-render?)")
    frames = torch.from_numpy(load_array(path, CorruptClipError, member="rgb"))  # never unpickles
    meta = read_json(Path(directory) / "meta.json", error=CorruptClipError)
    if frames.ndim != 4 or frames.shape[0] != meta["shape"][0] or frames.dtype != torch.uint8:
        raise CorruptClipError(
            f"{path}: frames {list(frames.shape)} {frames.dtype} do not match the clip's "
            f"{meta['shape'][0]} frames"
        )
    return frames
