"""Offline feature cache: a frozen backbone's scene and object features of every frame of every clip.

Computed once per clip and stored beside it (``features/{tag}/``), atomic and resumable; the cache works
with any extractor callable (:func:`make_extractor`), so ``data`` never imports ``modules``. The command
line ``python -m torchrl_riskworld.data.features`` gets its backbones from
``torchrl_riskworld.cache_backbones``.
Layout, dtypes, sizes and the one sanctioned import indirection: ``docs/data.md``, "Cached backbone features".
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.data.features_args import PROG, FeaturesArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import numpy as np
import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import find_clips, has_frames, load_clip, load_frames

# reader; the public names also from here (deprecated aliases)
from torchrl_riskworld.data.feature_cache import (
    CACHE_VERSION,
    FEATURES_DIR,
    META_FILE,
    OBJECTS_FILE,
    SCENE_FILE,
    VISIBLE_FILE,
    CorruptFeatureCacheError,
    check_tag,
    feature_dir,
    has_features,
    load_feature_meta,
    load_features,
    read_feature_meta,
)
from torchrl_riskworld.data.finite import non_finite_count
from torchrl_riskworld.data.integrity import write_digests

__all__ = [
    "CACHE_VERSION",
    "FEATURES_DIR",
    "CacheReport",
    "CorruptFeatureCacheError",
    "FeaturesArgs",
    "cache_clip_features",
    "cache_features",
    "cache_size_per_clip",
    "compute_clip_features",
    "feature_dir",
    "has_features",
    "history_index",
    "load_feature_meta",
    "load_features",
    "main",
    "make_extractor",
    "run_features",
]

#: ``cache_backbones`` module the CLI loads by name (see the module docstring).
BACKBONES_MODULE = "torchrl_riskworld.cache_backbones"

Extractor = Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]


def cache_size_per_clip(num_frames: int, num_slots: int, feature_dim: int, fp16: bool = False) -> int:
    """Bytes of the arrays of one clip's cache (``meta.json`` and the 128-byte ``.npy`` headers aside).

    Examples:
        >>> cache_size_per_clip(160, 20, 1024, fp16=True)  # V-JEPA2 ViT-L, 8 s at 20 FPS, 20 actor slots
        6884480
    """
    itemsize = 2 if fp16 else 4
    T, M, D = num_frames, num_slots, feature_dim
    return T * D * itemsize + T * M * D * itemsize + T * M


def make_extractor(
    backbone,
    pool: Callable,
    *,
    device: str | torch.device | None = None,
    autocast_dtype: torch.dtype | None = None,
) -> Extractor:
    """An extractor from a backbone object and a pooling function (neither imported here).

    Args:
        backbone: anything following ``modules.visual.VisualBackbone``: ``backbone(video)`` ->
            tokens [B, T', H', W', D], ``backbone.map_boxes(boxes, (Hpx, Wpx))``, ``patch_size``.
        pool: ``pool(tokens, boxes_in_input_px, patch_size) -> (scene [B, D], objects [B, M, D],
            visible [B, M])``, e.g. ``modules.visual.scene_and_object_features``.
        device: where the backbone runs (inputs are moved there; outputs come back to the CPU as float32).
        autocast_dtype: run under ``torch.autocast`` with this dtype (e.g. float16 on CUDA); None: off.

    Shapes:
        The extractor maps video [B, K, C, Hpx, Wpx] uint8 and boxes [B, M, 4] (frame pixels) to
        (scene [B, D] float32, objects [B, M, D] float32, visible [B, M] bool), on the CPU.
    """

    @torch.no_grad()
    def extract(video: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        if device is not None:
            video, boxes = video.to(device), boxes.to(device)
        H, W = video.shape[-2:]
        device_type = video.device.type
        with torch.autocast(device_type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            tokens = backbone(video)
            scene, objects, visible = pool(tokens, backbone.map_boxes(boxes, (H, W)), backbone.patch_size)
        return scene.float().cpu(), objects.float().cpu(), visible.bool().cpu()

    return extract


def history_index(num_frames: int, history_len: int) -> Tensor:
    """Frame indices t-K+1 … t of every frame t, those before the clip start repeating frame 0.

    Shapes:
        Returns [T, K] int64.

    Examples:
        >>> history_index(3, 2).tolist()
        [[0, 0], [0, 1], [1, 2]]
    """
    t = torch.arange(num_frames).unsqueeze(-1)  # [T, 1]
    return (t + torch.arange(-(history_len - 1), 1)).clamp_min(0)  # [T, K]


def compute_clip_features(
    frames: Tensor,
    boxes: Tensor,
    usable: Tensor,
    extract: Extractor,
    *,
    history_len: int,
    batch_size: int = 8,
) -> tuple[Tensor, Tensor, Tensor]:
    """The cache arrays of one clip: every frame's window of K frames through ``extract``.

    Args:
        frames: the clip's RGB frames.
        boxes: every actor slot's box at every frame, frame pixels x1 y1 x2 y2.
        usable: the slot's actor is present and its box visible at that frame.
        extract: see the module docstring.
        history_len: K.
        batch_size: windows per ``extract`` call.

    Shapes:
        frames: [T, Hpx, Wpx, 3] uint8; boxes: [T, M, 4]; usable: [T, M] bool.
        Returns (scene [T, D], objects [T, M, D], visible [T, M] bool), float32; objects are zero
        where not visible.
    """
    if history_len < 1 or batch_size < 1:
        raise ValueError(f"history_len and batch_size must be >= 1, got {history_len}, {batch_size}")
    T, M = usable.shape
    index = history_index(T, history_len)  # [T, K]
    video_all = frames.permute(0, 3, 1, 2)  # [T, 3, Hpx, Wpx], a view
    boxes = boxes.to(torch.float32)
    scenes, objects, visibles = [], [], []
    for first in range(0, T, batch_size):
        rows = slice(first, min(first + batch_size, T))
        video = video_all[index[rows]].contiguous()  # [B, K, 3, Hpx, Wpx]
        scene, obj, visible = extract(video, boxes[rows])
        B = video.shape[0]
        if scene.ndim != 2 or scene.shape[0] != B or obj.shape[:2] != (B, M) or visible.shape != (B, M):
            raise ValueError(
                f"the extractor returned scene {list(scene.shape)}, objects {list(obj.shape)}, "
                f"visible {list(visible.shape)} for {B} windows of {M} slots"
            )
        visible = visible.bool() & usable[rows].bool()
        scenes.append(scene.float())
        objects.append(obj.float().masked_fill(~visible.unsqueeze(-1), 0.0))
        visibles.append(visible)
    return torch.cat(scenes), torch.cat(objects), torch.cat(visibles)


def _write_npy(path: Path, array: np.ndarray) -> None:
    with open(path, "wb") as f:
        np.save(f, array)
        f.flush()
        os.fsync(f.fileno())


def cache_clip_features(
    clip_dir: str | os.PathLike,
    extract: Extractor,
    *,
    tag: str,
    history_len: int = 16,
    fp16: bool = False,
    batch_size: int = 8,
    overwrite: bool = False,
) -> bool:
    """Cache one clip's features under ``tag``; returns False when a matching cache exists (skipped).

    Raises:
        FileNotFoundError: the clip has no RGB frames (``frames.npz``): regenerate with ``--render``.
        ValueError: a cache of another K or dtype exists under ``tag`` (use another tag or ``overwrite``);
            the extractor's features hold NaN or inf (in the stored dtype; nothing is written).
        CorruptFeatureCacheError: the existing cache's metadata is unreadable (names the file).
    """
    clip_dir = Path(clip_dir)
    final = feature_dir(clip_dir, tag)
    dtype = "float16" if fp16 else "float32"
    if final.exists() and not overwrite:
        meta = read_feature_meta(final)
        if meta["history_len"] != history_len or meta["dtype"] != dtype:
            raise ValueError(
                f"{final / META_FILE}: cached with K={meta['history_len']} {meta['dtype']}, asked for "
                f"K={history_len} {dtype}; use another tag or overwrite=True"
            )
        return False
    if not has_frames(clip_dir):
        raise FileNotFoundError(_no_frames_message(clip_dir))
    td, _ = load_clip(clip_dir)
    frames = load_frames(clip_dir)  # [T, Hpx, Wpx, 3]
    usable = td.get(keys.CLIP_ACTOR_PRESENT).clone() & td.get(keys.CLIP_ACTOR_BOX_VISIBLE).clone()  # [T, M]
    boxes = td.get(keys.CLIP_ACTOR_BOX).clone()  # [T, M, 4]
    scene, objects, visible = compute_clip_features(
        frames, boxes, usable, extract, history_len=history_len, batch_size=batch_size
    )
    T, M = usable.shape
    meta = {
        "version": CACHE_VERSION,
        "tag": tag,
        "feature_dim": int(scene.shape[1]),
        "history_len": history_len,
        "dtype": dtype,
        "num_frames": T,
        "num_slots": M,
        "frame_size": [int(frames.shape[1]), int(frames.shape[2])],
        "before_clip_start": "repeat the first frame",
    }
    np_dtype = np.float16 if fp16 else np.float32
    with np.errstate(over="ignore"):  # an overflowing cast is refused just below, by name
        scene_array, objects_array = scene.numpy().astype(np_dtype), objects.numpy().astype(np_dtype)
    bad = non_finite_count(scene_array) + non_finite_count(objects_array)
    if bad:  # the reader would refuse them: say so now, with the clip and the likely cause
        cast = " after the cast to float16 (values beyond ±65504?)" if fp16 else ""
        raise ValueError(
            f"{clip_dir}: {bad} feature values of backbone {tag!r} are NaN or inf{cast}; not cached"
        )
    tmp = final.with_name(f".{tag}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        _write_npy(tmp / SCENE_FILE, scene_array)
        _write_npy(tmp / OBJECTS_FILE, objects_array)
        _write_npy(tmp / VISIBLE_FILE, visible.numpy())
        with open(tmp / META_FILE, "w") as f:
            f.write(json.dumps(meta, indent=1, sort_keys=True))
            f.flush()
            os.fsync(f.fileno())
        write_digests(tmp)
        if final.exists():  # overwrite=True
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return True


# --- a dataset -----------------------------------------------------------------------------------


@dataclass
class CacheReport:
    """What :func:`cache_features` did.

    Attributes:
        tag: the backbone tag.
        cached: names of the clips computed by this run; skipped: those already cached.
        clip_bytes: bytes on disk of each clip's cache (cached and skipped), by clip name.
    """

    tag: str
    cached: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    clip_bytes: dict[str, int] = field(default_factory=dict)

    @property
    def cache_size_per_clip(self) -> float:
        """Mean bytes on disk of one clip's cache."""
        return sum(self.clip_bytes.values()) / max(1, len(self.clip_bytes))


def _no_frames_message(clip_dir: Path) -> str:
    return (
        f"{clip_dir}: the clip has no RGB frames (frames.npz), so its features cannot be cached; "
        f"regenerate the dataset with --render (python -m torchrl_riskworld.data.generate ... --render)"
    )


def _clip_dirs(dataset_dir: str | os.PathLike, split: str | None) -> list[Path]:
    return [path for path, _ in find_clips(dataset_dir, split)]


def _bytes(directory: Path) -> int:
    return sum(path.stat().st_size for path in directory.iterdir() if path.is_file())


def cache_features(
    dataset_dir: str | os.PathLike,
    extract: Extractor,
    *,
    tag: str,
    history_len: int = 16,
    split: str | None = None,
    fp16: bool = False,
    batch_size: int = 8,
    overwrite: bool = False,
    progress: bool = True,
) -> CacheReport:
    """Cache the features of every clip of a dataset (of ``split``, every clip if None); resumable.

    Every clip is checked for RGB frames before any is computed. Clips that already hold a
    matching cache under ``tag`` are skipped. Shows a tqdm bar when ``progress`` and tqdm is installed.

    Raises:
        FileNotFoundError: a clip without frames (named; regenerate with ``--render``).
        ValueError: no clips; a cache of another K or dtype under ``tag``.
    """
    check_tag(tag)
    clip_dirs = _clip_dirs(dataset_dir, split)
    missing = [path for path in clip_dirs if not has_features(path, tag) and not has_frames(path)]
    if missing:
        more = f" (and {len(missing) - 1} more clips)" if len(missing) > 1 else ""
        raise FileNotFoundError(_no_frames_message(missing[0]) + more)
    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=len(clip_dirs), unit="clip", desc=f"caching {tag} features")
        except ImportError:  # pragma: no cover
            bar = None
    report = CacheReport(tag=tag)
    try:
        for path in clip_dirs:
            done = cache_clip_features(
                path,
                extract,
                tag=tag,
                history_len=history_len,
                fp16=fp16,
                batch_size=batch_size,
                overwrite=overwrite,
            )
            (report.cached if done else report.skipped).append(path.name)
            report.clip_bytes[path.name] = _bytes(feature_dir(path, tag))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return report


# --- command line --------------------------------------------------------------------------------


def _extractor(args: FeaturesArgs):
    # (default tag, extract) of the backbone ``args`` name (``cache_backbones``).
    backbones = importlib.import_module(BACKBONES_MODULE)  # the sanctioned indirection (module docstring)
    return backbones._backbone_extractor(args.backbone, args.model, args.device, fp16=args.fp16)


def run_features(args: FeaturesArgs, *, extractor=None) -> CacheReport:
    """:func:`cache_features` with the backbone ``args`` name (``cache_backbones``); prints a summary line.

    ``extractor``: ``(default tag, extract)`` already built (None: built from ``args``).

    Raises:
        FileNotFoundError: a clip without frames. ValueError: a corrupt clip or cache, another K cached.
    """
    default_tag, extract = extractor if extractor is not None else _extractor(args)
    report = cache_features(
        args.data,
        extract,
        tag=args.tag or default_tag,
        history_len=args.history_len,
        split=args.split,
        fp16=args.fp16,
        batch_size=args.batch_size,
        overwrite=args.overwrite,
        progress=args.progress,
    )
    print(
        f"features {report.tag!r}: {len(report.cached)} clips cached, {len(report.skipped)} already cached; "
        f"cache_size_per_clip {report.cache_size_per_clip / 2**20:.2f} MiB "
        f"({report.cache_size_per_clip:.0f} bytes)"
    )
    return report


def main(argv: Sequence[str] | None = None) -> CacheReport:
    """``python -m torchrl_riskworld.data.features --data DIR --backbone conv|vjepa2``: :func:`run_features`.

    Run through :func:`~torchrl_riskworld.cli.run_main`, a backbone that cannot be built or a clip the cache
    cannot be computed for (no frames, corrupt, another K) is ``PROG: error: ...``, exit status 2.
    """
    return run_features(parse_args(argv))


if __name__ == "__main__":
    run_main(main, prog=PROG)
