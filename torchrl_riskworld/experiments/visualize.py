"""Qualitative views of a trained model on rendered clips: animations, the Figure 5 panel, the decoded future.

    python -m torchrl_riskworld.experiments.visualize --checkpoint CKPT --data DIR --clip NAME --out clip.gif
    python -m torchrl_riskworld.experiments.visualize --checkpoint CKPT --data DIR --panel --out panel.png
    python -m torchrl_riskworld.experiments.visualize --checkpoint CKPT --data DIR --clip NAME --future --out
    future.png

Scores are the model's causal per-frame outputs on rendered clips (``frames.npz``); views, panel,
decoded future and how positions are placed: ``docs/analysis_views.md``.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import refuse_existing, run_main
from torchrl_riskworld.experiments.visualize_args import VisualizeArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint, resolve_features
from torchrl_riskworld.data.clip_format import (
    ClipAnnotation,
    find_clips,
    has_frames,
    load_clip,
    load_frames,
)
from torchrl_riskworld.data.feature_cache import load_features
from torchrl_riskworld.data.windows import observation_windows
from torchrl_riskworld.experiments.figures import figure_class
from torchrl_riskworld.geometry import rotate

#: Figure 5's order of scenario types.
PANEL_TYPES = ("interactive", "obstacle", "collision")
#: Interval of the score curves around the critical frame [s].
CURVE_BEFORE, CURVE_AFTER = 3.0, 1.0
#: Size of one view (picture + curves) [in] when its picture is square; at ``dpi`` d an animation frame is
#: then (4.2 d) × (5.6 d) px. A framed road strip gets a wider, shorter picture (:func:`view_size`).
VIEW_SIZE = (4.2, 5.6)
#: Width [in] of a square picture; a wider one (a straight road, framed) gets up to twice it, as a taller one.
PICTURE_SIZE = 3.36
#: Margin kept around the road and the vehicles when a view is framed [px].
FRAME_MARGIN = 12
#: The ego's outline in every view.
EGO_COLOUR = "lime"
#: Size of the decoded-future view [in].
FUTURE_SIZE = (4.6, 4.6)
SOURCE_COLOUR, MAX_COLOUR, PREDICTED_COLOUR = "tab:orange", "tab:cyan", "red"
_CMAP = "viridis"
#: The command that lists a dataset's clip names (experiments.clips).
LIST_CLIPS = "python -m torchrl_riskworld.experiments clips"


@dataclass
class ClipScores:
    """The model's per-frame outputs on one clip, and what is needed to draw them.

    Attributes:
        directory: the clip directory; annotation: its :class:`ClipAnnotation`.
        frame: [T] clip frame numbers.
        mask: [T, N] bool, valid candidates; ids: [T, N] actor ids (-1 for padding).
        box: [T, N, 4] candidate boxes [px] x1 y1 x2 y2; state_xy: [T, N, 2] current ego-relative position
        [m].
        score: [T, N] σ(r_t^i); pred_xy: [T, N, H, 2] decoded ego-relative trajectory [m].
        threshold: η of the checkpoint.
    """

    directory: Path
    annotation: ClipAnnotation
    frame: Tensor
    mask: Tensor
    ids: Tensor
    box: Tensor
    state_xy: Tensor
    score: Tensor
    pred_xy: Tensor
    threshold: float

    @property
    def fps(self) -> int:
        return self.annotation.fps

    def index_of(self, frame: int) -> int:
        """0-based index of clip frame number ``frame``."""
        index = int(frame) - int(self.frame[0])
        if not 0 <= index < len(self.frame):
            raise ValueError(
                f"frame {frame} is outside clip {self.annotation.name} "
                f"[{int(self.frame[0])}, {int(self.frame[-1])}]"
            )
        return index


# --- scores ------------------------------------------------------------------------------------------


def _add_features(windows, clip, directory: Path, tag: str) -> None:
    # The cached features of frame t, gathered at the candidates' actor slots (as the dataset's windows do).
    T, M = clip.batch_size[0], clip.get(keys.CLIP_ACTOR_ID).shape[1]
    scene, objects, _, _ = load_features(directory, tag, num_frames=T, num_slots=M)
    slot_ids = clip.get(keys.CLIP_ACTOR_ID)[0]  # [M]
    ids, mask = windows.get(keys.OBJECT_ID), windows.get(keys.OBJECT_MASK)  # [T, N]
    slot = (ids.unsqueeze(-1) == slot_ids).float().argmax(-1)  # [T, N]
    rows = torch.arange(T).unsqueeze(-1)
    dtype = torch.get_default_dtype()
    windows.set(keys.SCENE_FEATURE, scene.to(dtype))
    windows.set(keys.OBJECT_FEATURE, objects[rows, slot].to(dtype).masked_fill(~mask.unsqueeze(-1), 0.0))


@torch.no_grad()
def score_clip(
    model: torch.nn.Module,
    directory: str | os.PathLike,
    *,
    history_len: int,
    max_objects: int,
    threshold: float,
    features: str | None = None,
    batch_size: int = 256,
) -> ClipScores:
    """Run ``model`` causally at every frame of one clip (eval mode, restored after).

    Args:
        model: a RiskWorld model.
        directory: the clip directory.
        history_len, max_objects: K and N of the model.
        threshold: η (carried along for drawing).
        features: feature-cache tag when the model reads world features, else None.
        batch_size: windows per forward.
    """
    directory = Path(directory)
    clip, annotation = load_clip(directory)
    T = clip.batch_size[0]
    windows = observation_windows(clip, torch.arange(T), history_len=history_len, max_objects=max_objects)
    if features is not None:
        _add_features(windows, clip, directory, features)
    was_training = model.training
    model.eval()
    try:
        parts = [model(windows[i : i + batch_size].clone()) for i in range(0, T, batch_size)]
    finally:
        model.train(was_training)
    result = torch.cat(parts)
    return ClipScores(
        directory=directory,
        annotation=annotation,
        frame=clip.get(keys.CLIP_FRAME).clone(),
        mask=result.get(keys.OBJECT_MASK),
        ids=result.get(keys.OBJECT_ID),
        box=result.get(keys.OBJECT_BOX).float(),
        state_xy=result.get(keys.OBJECT_STATE)[..., :2].float(),
        score=torch.sigmoid(result.get(keys.RISK_LOGIT).float()).masked_fill(
            ~result.get(keys.OBJECT_MASK), 0.0
        ),
        pred_xy=result.get(keys.PRED_XY).float(),
        threshold=threshold,
    )


def score_curves(scores: ClipScores, *, before: float = CURVE_BEFORE, after: float = CURVE_AFTER) -> dict:
    """Scores of the annotated source and of the maximum candidate per frame, around the critical frame.

    The interval is [critical − ``before``, critical + ``after``] seconds clipped to the clip; the
    whole clip when it has no critical frame.

    Returns:
        ``{"frame": [L] frame numbers, "offset_s": [L] seconds to the critical frame (or from the first
        frame), "source": [L] (NaN where the source is no candidate), "maximum": [L] (NaN without candidates),
        "origin": the frame of offset 0, "fps", "critical": whether the origin is a critical frame}``.
    """
    annotation = scores.annotation
    first, last = int(scores.frame[0]), int(scores.frame[-1])
    critical = annotation.critical_frame
    if critical is None:
        start, end, origin = first, last, first
    else:
        start = max(first, critical - round(before * scores.fps))
        end = min(last, critical + round(after * scores.fps))
        origin = critical
    index = torch.arange(start - first, end - first + 1)
    score, mask, ids = scores.score[index], scores.mask[index], scores.ids[index]
    maximum = score.masked_fill(~mask, -math.inf).amax(-1)
    maximum = torch.where(mask.any(-1), maximum, torch.full_like(maximum, math.nan))
    source = torch.full_like(maximum, math.nan)
    if annotation.risk_actor_ids:
        is_source = mask & (ids == annotation.risk_actor_ids[0])  # [L, N]
        source = torch.where(is_source.any(-1), (score * is_source).sum(-1), source)
    frames = scores.frame[index]
    return {
        "frame": frames.tolist(),
        "offset_s": ((frames - origin).float() / scores.fps).tolist(),
        "source": source.tolist(),
        "maximum": maximum.tolist(),
        "origin": origin,
        "fps": scores.fps,
        "critical": critical is not None,
    }


def _offset(curves: dict, frame: int) -> float:
    return (frame - curves["origin"]) / curves["fps"]


# --- geometry of the view ------------------------------------------------------------------------------


def fit_pixel_map(clip, *, image_size: tuple[int, int], max_residual: float = 3.0) -> Tensor:
    """Affine map from a world-frame offset to the ego [m] to image pixels, fitted on the clip's boxes.

    Uses the centres of the boxes that lie wholly inside the image (boxes clipped at the border have
    shifted centres) of every present actor in every frame.

    Args:
        clip: a clip TensorDict (:mod:`torchrl_riskworld.data.clip_format`).
        image_size: (Hpx, Wpx) of the frames.
        max_residual: largest RMS residual [px] accepted; more means the view is not a top-down,
            ego-centred one (a perspective camera), and trajectories cannot be placed.

    Shapes:
        Returns A [3, 2]: ``[dx, dy, 1] @ A = [u, v]``.

    Raises:
        ValueError: fewer than 3 usable boxes, degenerate geometry, or a residual above ``max_residual``.
    """
    height, width = image_size
    box = clip.get(keys.CLIP_ACTOR_BOX).float()  # [T, M, 4]
    inside = (
        clip.get(keys.CLIP_ACTOR_PRESENT)
        & clip.get(keys.CLIP_ACTOR_BOX_VISIBLE)
        & (box[..., 0] > 0)
        & (box[..., 1] > 0)
        & (box[..., 2] < width)
        & (box[..., 3] < height)
    )  # [T, M]
    offset = clip.get(keys.CLIP_ACTOR_XY).float() - clip.get(keys.CLIP_EGO_XY).float().unsqueeze(
        1
    )  # [T, M, 2]
    x = torch.cat((offset[inside], torch.ones(int(inside.sum()), 1)), -1).double()  # [P, 3]
    y = ((box[..., :2] + box[..., 2:]) / 2)[inside].double()  # [P, 2]
    if x.shape[0] < 3 or int(torch.linalg.matrix_rank(x)) < 3:
        raise ValueError(f"cannot place trajectories: {x.shape[0]} usable boxes do not span the plane")
    solution = torch.linalg.lstsq(x, y).solution  # [3, 2]
    residual = float((x @ solution - y).square().sum(-1).mean().sqrt())
    if residual > max_residual:
        raise ValueError(
            f"cannot place trajectories: boxes fit an affine top-down map only to {residual:.1f} px "
            f"(> {max_residual} px); the frames are not a top-down, ego-centred view"
        )
    return solution.float()


def _to_pixels(pixel_map: Tensor, offset: Tensor) -> Tensor:
    # [*, 2] world offsets [m] -> [*, 2] pixels
    return offset @ pixel_map[:2] + pixel_map[2]


def road_window(images: Tensor, *, margin: int = FRAME_MARGIN) -> tuple[int, int, int, int]:
    """The part of the frames the road takes, ``(left, right, top, bottom)`` [px]: the box of every pixel that
    differs from the background in any of ``images`` [F, Hpx, Wpx, 3], widened by ``margin``.

    The renderer draws lane lines, road edges, vehicles and objects over one background colour (the
    frames' most common one); a straight road is a band across the square frame, and a view cut to
    this window shows the road instead of the empty ground around it. A frame with nothing drawn keeps
    the whole image.

    Examples:
        >>> images = torch.full((2, 100, 100, 3), 100, dtype=torch.uint8)
        >>> images[0, 40:50, 10:20] = 255  # a car in the first frame
        >>> images[1, 45:60, 80:90] = 255  # another in the second
        >>> road_window(images, margin=5)
        (5, 95, 35, 65)
    """
    height, width = images.shape[1:3]
    colours, counts = torch.unique(images[0].reshape(-1, 3), dim=0, return_counts=True)
    drawn = (images != colours[counts.argmax()]).any(-1).any(0)  # [Hpx, Wpx]
    rows, cols = drawn.any(1).nonzero().squeeze(-1), drawn.any(0).nonzero().squeeze(-1)
    if not len(rows):
        return 0, width, 0, height
    return (
        max(0, int(cols[0]) - margin),
        min(width, int(cols[-1]) + 1 + margin),
        max(0, int(rows[0]) - margin),
        min(height, int(rows[-1]) + 1 + margin),
    )


def ego_outlines(directory: str | os.PathLike, image_size: tuple[int, int]) -> Tensor | None:
    """The ego's outline in every frame of a clip, [T, 4, 2] pixel corners; None where the frames are not a
    top-down view the clip's boxes can place positions in (:func:`fit_pixel_map` fails)."""
    clip, _ = load_clip(directory)
    try:
        pixel_map = fit_pixel_map(clip, image_size=image_size)
    except ValueError:
        return None
    half_length = clip.get(keys.CLIP_EGO_LENGTH).float() / 2  # [T]
    half_width = clip.get(keys.CLIP_EGO_WIDTH).float() / 2
    signs = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])  # around the box
    corners = signs * torch.stack((half_length, half_width), -1).unsqueeze(1)  # [T, 4, 2] ego frame
    heading = clip.get(keys.CLIP_EGO_HEADING).float()  # [T]
    return _to_pixels(pixel_map, rotate(corners, heading.unsqueeze(-1)))


# --- drawing -----------------------------------------------------------------------------------------


def _norm():
    from matplotlib.colors import Normalize

    return Normalize(vmin=0.0, vmax=1.0)


def _cmap():
    from matplotlib import colormaps

    return colormaps[_CMAP]


def _predicted(scores: ClipScores, t: int) -> int | None:
    # the candidate the model flags as the risk source at frame index t: the top one, if >= η
    mask = scores.mask[t]
    if not bool(mask.any()):
        return None
    best = int(scores.score[t].masked_fill(~mask, -1.0).argmax())
    return best if float(scores.score[t, best]) >= scores.threshold else None


def draw_view(
    ax,
    image: Tensor,
    scores: ClipScores,
    t: int,
    *,
    title: bool = True,
    window: tuple[int, int, int, int] | None = None,
    ego: Tensor | None = None,
) -> None:
    """Frame ``t`` (0-based) with every candidate's box coloured by its score, the predicted source in red.

    ``window``: the part of the frame shown, ``(left, right, top, bottom)`` [px] (:func:`road_window`;
    default: all of it). ``ego``: the ego's outline [4, 2] px, drawn in :data:`EGO_COLOUR` and labelled.
    """
    from matplotlib.patches import Polygon, Rectangle

    ax.imshow(image.numpy())
    if ego is not None:
        ax.add_patch(Polygon(ego.numpy(), closed=True, fill=False, lw=1.8, edgecolor=EGO_COLOUR))
        x, y = ego.mean(0).tolist()
        ax.text(x, y - 6, "ego", color=EGO_COLOUR, fontsize=7, ha="center", va="bottom", fontweight="bold")
    cmap, norm = _cmap(), _norm()
    source = scores.annotation.risk_actor_ids[0] if scores.annotation.risk_actor_ids else None
    predicted = _predicted(scores, t)
    for n in scores.mask[t].nonzero().squeeze(-1).tolist():
        x1, y1, x2, y2 = scores.box[t, n].tolist()
        value = float(scores.score[t, n])
        ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, lw=1.3, edgecolor=cmap(norm(value))))
        if n == predicted:
            pad = 2.0
            ax.add_patch(
                Rectangle(
                    (x1 - pad, y1 - pad),
                    x2 - x1 + 2 * pad,
                    y2 - y1 + 2 * pad,
                    fill=False,
                    lw=2.2,
                    edgecolor=PREDICTED_COLOUR,
                )
            )
            ax.text(x1, y1 - 4, f"{value:.2f}", color=PREDICTED_COLOUR, fontsize=7, va="bottom")
        if source is not None and int(scores.ids[t, n]) == source:
            ax.text(x2 + 2, y2, "GT", color=SOURCE_COLOUR, fontsize=7, va="top", fontweight="bold")
    left, right, top, bottom = (0, image.shape[1], 0, image.shape[0]) if window is None else window
    ax.set_xlim(left, right)
    ax.set_ylim(bottom, top)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        a = scores.annotation
        when = (
            ""
            if a.critical_frame is None
            else f" ({(int(scores.frame[t]) - a.critical_frame) / scores.fps:+.2f} s)"
        )
        ax.set_title(f"{a.scenario_type}: frame {int(scores.frame[t])}{when}", fontsize=8)


def draw_curves(ax, curves: dict, *, displayed: int, threshold: float, legend: bool = True):
    """The source (orange) and maximum-candidate (cyan) curves of :func:`score_curves`; the displayed
    frame number ``displayed`` (black) and the critical frame (red) marked, η dotted.

    Returns the displayed frame's vertical line (an animation moves it).
    """
    x = curves["offset_s"]
    ax.plot(x, curves["source"], color=SOURCE_COLOUR, lw=1.4, label="annotated source")
    ax.plot(x, curves["maximum"], color=MAX_COLOUR, lw=1.4, ls="--", label="max candidate")
    ax.axhline(threshold, color="grey", lw=0.7, ls=":")
    if curves["critical"]:
        ax.axvline(0.0, color="red", lw=1.0)
    line = ax.axvline(_offset(curves, displayed), color="black", lw=1.0)
    ax.set_xlim(x[0], x[-1] if x[-1] > x[0] else x[0] + 1.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("time to critical frame [s]" if curves["critical"] else "time [s]", fontsize=7)
    ax.set_ylabel("σ(r)", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=6, loc="upper left")
    return line


def picture_size(window: tuple[int, int, int, int]) -> tuple[float, float]:
    """(width, height) [in] of the picture of a view cut to ``window`` (``(left, right, top, bottom)`` px).

    A square window is :data:`PICTURE_SIZE` wide; a wider one (a straight road) is up to twice as wide, a
    taller one up to twice as tall, and the picture keeps the window's aspect, so that the road fills it.
    """
    left, right, top, bottom = window
    aspect = (right - left) / max(bottom - top, 1)
    if aspect >= 1.0:
        width = PICTURE_SIZE * min(aspect, 2.0)
        return width, width / aspect
    height = PICTURE_SIZE * min(1.0 / aspect, 2.0)
    return height * aspect, height


#: A view's frame around its picture [in]: left margin, right (colour bar and its label), below (the
#: curves, their labels and the gap), above (the title).
_LEFT, _RIGHT, _BELOW, _ABOVE = 0.13, 0.71, 1.73, 0.34


def view_size(window: tuple[int, int, int, int]) -> tuple[float, float]:
    """(width, height) [in] of one view (picture, colour bar, curves) whose picture shows ``window``;
    :data:`VIEW_SIZE` for a square one."""
    width, height = picture_size(window)
    return _LEFT + width + _RIGHT, _BELOW + height + _ABOVE


def _view_axes(figure, left: float, window: tuple[int, int, int, int], *, colorbar: bool):
    # One view's axes, `left` [in] from the figure's left edge (fixed, so an animation does not jitter):
    # the picture (sized by picture_size), the colour bar beside it, the curves below.
    fig_w, fig_h = figure.get_size_inches()
    width, height = picture_size(window)
    view_w = _LEFT + width + _RIGHT

    def axes(x, y, w, h):
        return figure.add_axes((x / fig_w, y / fig_h, w / fig_w, h / fig_h))

    frame = axes(left + _LEFT, _BELOW, width, height)
    bar = axes(left + _LEFT + width + 0.13, _BELOW + 0.05 * height, 0.15, 0.9 * height) if colorbar else None
    curves = axes(left + 0.63, 0.39, view_w - 0.63 - 0.21, 0.95)
    return frame, bar, curves


def _colorbar(figure, ax) -> None:
    from matplotlib.cm import ScalarMappable

    bar = figure.colorbar(ScalarMappable(norm=_norm(), cmap=_cmap()), cax=ax)
    bar.set_label("risk score σ(r)", fontsize=7)
    bar.ax.tick_params(labelsize=6)


def animation_frames(scores: ClipScores, *, stride: int = 1) -> list[int]:
    """0-based indices of the frames an animation shows: the curve interval, every ``stride``-th."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    frames = score_curves(scores)["frame"]
    return [scores.index_of(f) for f in frames[::stride]]


def _atomic_target(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(
        f".{path.stem}.tmp-{os.getpid()}{path.suffix}"
    )  # keeps the suffix: it picks the format


def write_animation(
    scores: ClipScores,
    path: str | os.PathLike,
    *,
    stride: int = 1,
    dpi: int = 100,
    playback_fps: float | None = None,
    progress: bool = False,
) -> Path:
    """An animated GIF (Pillow) or MP4 (ffmpeg) of the view over :func:`animation_frames`.

    Args:
        scores: :func:`score_clip`'s output for a clip with rendered frames.
        path: ``*.gif`` or ``*.mp4``.
        stride: show every ``stride``-th frame.
        dpi: pixels per inch: frames are ``view_size(window) × dpi`` pixels, the picture cut to the
            road the shown frames take (:func:`road_window`).
        playback_fps: frames per second of the file (default: real time, clip fps / stride).
        progress: a tqdm bar.
    """
    Figure = figure_class()  # first: a clear message without matplotlib
    from matplotlib.animation import FFMpegWriter, PillowWriter, writers

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: the animation must be a .gif or an .mp4")
    if suffix == ".mp4" and not writers.is_available("ffmpeg"):
        raise RuntimeError("writing an MP4 needs ffmpeg on the PATH; write a .gif instead")
    images = load_frames(scores.directory)
    indices = animation_frames(scores, stride=stride)
    curves = score_curves(scores)
    fps = playback_fps or scores.fps / stride
    writer = PillowWriter(fps=fps) if suffix == ".gif" else FFMpegWriter(fps=fps)
    window = road_window(images[indices])  # one window for every frame: the picture does not jump
    ego = ego_outlines(scores.directory, tuple(images.shape[1:3]))
    figure = Figure(figsize=view_size(window))
    frame_ax, bar_ax, curve_ax = _view_axes(figure, 0.0, window, colorbar=True)
    _colorbar(figure, bar_ax)
    line = draw_curves(curve_ax, curves, displayed=int(scores.frame[indices[0]]), threshold=scores.threshold)
    tmp = _atomic_target(path)
    bar = _progress(len(indices), progress)
    try:
        with writer.saving(figure, str(tmp), dpi):
            for t in indices:
                frame_ax.clear()
                draw_view(frame_ax, images[t], scores, t, window=window, ego=None if ego is None else ego[t])
                at = _offset(curves, int(scores.frame[t]))
                line.set_xdata([at, at])
                writer.grab_frame()
                if bar is not None:
                    bar.update(1)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        if bar is not None:
            bar.close()
    return path


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc="animating")


def _save_png(figure, path: Path, dpi: int) -> Path:
    tmp = _atomic_target(path)
    try:
        figure.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def display_index(scores: ClipScores, *, frame: int | None = None, offset: float = -1.0) -> int:
    """0-based index of the displayed frame: clip frame number ``frame``, or ``offset`` seconds from the
    critical frame (from the clip's last frame without one), clamped to the clip."""
    if frame is not None:
        return scores.index_of(frame)
    anchor = scores.annotation.critical_frame
    anchor = int(scores.frame[-1]) if anchor is None else anchor
    wanted = anchor + round(offset * scores.fps)
    return min(max(wanted - int(scores.frame[0]), 0), len(scores.frame) - 1)


def write_panel(
    clips: Sequence[ClipScores],
    path: str | os.PathLike,
    *,
    displayed: Sequence[int] | None = None,
    dpi: int = 120,
) -> Path:
    """A PNG of the views of several clips side by side (Figure 5: interactive, obstacle, collision).

    Args:
        clips: the clips' :func:`score_clip` outputs, left to right.
        path: the PNG.
        displayed: 0-based displayed frame of each clip (default: :func:`display_index`, 1 s before the
        critical frame).
        dpi: resolution.
    """
    Figure = figure_class()
    if not clips:
        raise ValueError("a panel needs at least one clip")
    displayed = [display_index(s) for s in clips] if displayed is None else list(displayed)
    images = [load_frames(scores.directory)[t] for scores, t in zip(clips, displayed, strict=True)]
    windows = [road_window(image.unsqueeze(0)) for image in images]
    sizes = [view_size(window) for window in windows]
    figure = Figure(figsize=(sum(w for w, _ in sizes), max(h for _, h in sizes)))
    left = 0.0
    for column, (scores, t) in enumerate(zip(clips, displayed, strict=True)):
        frame_ax, bar_ax, curve_ax = _view_axes(
            figure, left, windows[column], colorbar=column == len(clips) - 1
        )
        left += sizes[column][0]
        ego = ego_outlines(scores.directory, tuple(images[column].shape[:2]))
        draw_view(
            frame_ax, images[column], scores, t, window=windows[column], ego=None if ego is None else ego[t]
        )
        frame_ax.set_title(f"({chr(ord('a') + column)}) {frame_ax.get_title()}", fontsize=8)
        draw_curves(
            curve_ax,
            score_curves(scores),
            displayed=int(scores.frame[t]),
            threshold=scores.threshold,
            legend=column == 0,
        )
        if bar_ax is not None:
            _colorbar(figure, bar_ax)
    return _save_png(figure, Path(path), dpi)


def write_future(
    scores: ClipScores, path: str | os.PathLike, *, t: int, top_k: int = 3, dpi: int = 120
) -> Path:
    """A PNG of frame ``t`` with the decoded trajectories of its ``top_k`` highest-scoring candidates.

    Solid: ``("pred", "xy")`` from the current position, a dot every second; dashed: the logged
    future of the same actor (a reference read from the clip, never a model input).
    """
    Figure = figure_class()
    from matplotlib import colormaps

    clip, _ = load_clip(scores.directory)
    image = load_frames(scores.directory)[t]
    pixel_map = fit_pixel_map(clip, image_size=(image.shape[0], image.shape[1]))
    heading = clip.get(keys.CLIP_EGO_HEADING)[t].float()
    slot_ids = clip.get(keys.CLIP_ACTOR_ID)[0].tolist()
    present = clip.get(keys.CLIP_ACTOR_PRESENT)
    logged = clip.get(keys.CLIP_ACTOR_XY).float() - clip.get(keys.CLIP_EGO_XY).float().unsqueeze(
        1
    )  # [T, M, 2]
    figure = Figure(figsize=FUTURE_SIZE, layout="constrained")
    ax = figure.subplots()
    ego = ego_outlines(scores.directory, (image.shape[0], image.shape[1]))
    draw_view(ax, image, scores, t, ego=None if ego is None else ego[t])
    drawn = []  # the trajectories' pixels: the framed picture keeps them in view
    valid = scores.mask[t].nonzero().squeeze(-1)
    order = valid[scores.score[t, valid].argsort(descending=True)][:top_k].tolist()
    colours = colormaps["tab10"]
    H = scores.pred_xy.shape[-2]
    step = max(1, scores.fps)  # a dot every second
    for rank, n in enumerate(order):
        colour = colours(rank)
        now = scores.state_xy[t, n]
        path_m = torch.cat((now.unsqueeze(0), scores.pred_xy[t, n]), 0)  # [1 + H, 2] ego frame at t
        pixels = _to_pixels(pixel_map, rotate(path_m, heading))  # [1 + H, 2]
        label = f"#{rank + 1} id {int(scores.ids[t, n])}: σ(r) = {float(scores.score[t, n]):.2f}"
        ax.plot(pixels[:, 0], pixels[:, 1], color=colour, lw=1.6, label=label)
        ax.plot(pixels[step::step, 0], pixels[step::step, 1], "o", color=colour, ms=3)
        drawn.append(pixels)
        slot = slot_ids.index(int(scores.ids[t, n]))
        future = torch.arange(t, min(t + H, len(scores.frame) - 1) + 1)
        seen = future[present[future, slot]]
        if len(seen) > 1:
            logged_px = _to_pixels(pixel_map, logged[seen, slot])
            ax.plot(logged_px[:, 0], logged_px[:, 1], color=colour, lw=1.0, ls="--")
            drawn.append(logged_px)
    left, right, top, bottom = road_window(image.unsqueeze(0))
    if drawn:
        points = torch.cat(drawn)
        low = (points.amin(0) - FRAME_MARGIN).clamp(min=0)
        high = torch.minimum(points.amax(0) + FRAME_MARGIN, torch.tensor([image.shape[1], image.shape[0]]))
        left, top = min(left, int(low[0])), min(top, int(low[1]))
        right, bottom = max(right, int(high[0])), max(bottom, int(high[1]))
    ax.set_xlim(left, right)
    ax.set_ylim(bottom, top)
    ax.set_title(f"{ax.get_title()} — decoded {H / scores.fps:.1f} s future (dashed: logged)", fontsize=8)
    if order:
        ax.legend(fontsize=6, loc="lower left")
    return _save_png(figure, Path(path), dpi)


# --- the command line --------------------------------------------------------------------------------


def find_clip(data: str | os.PathLike, name: str) -> Path:
    """The directory of clip ``name`` (its annotation name or directory name) in a dataset."""
    found = find_clips(data)
    for path, annotation in found:
        if name in (annotation.name, path.name):
            return path
    names = ", ".join(a.name for _, a in found[:5])
    raise ValueError(
        f"{data}: no clip named {name!r} (e.g. {names}{', ...' if len(found) > 5 else ''}; "
        f"`{LIST_CLIPS} --data {data}` lists them)"
    )


def panel_clips(data: str | os.PathLike, split: str | None = "test") -> list[Path]:
    """The first rendered clip (in path order) of each of :data:`PANEL_TYPES` in ``split``."""
    chosen = {}
    for path, annotation in find_clips(data, split):
        if (
            annotation.scenario_type in PANEL_TYPES
            and annotation.scenario_type not in chosen
            and has_frames(path)
        ):
            chosen[annotation.scenario_type] = path
    missing = [t for t in PANEL_TYPES if t not in chosen]
    if missing:
        raise ValueError(
            f"{data}: no rendered {', '.join(missing)} clip in split {split} (generate with --render)"
        )
    return [chosen[t] for t in PANEL_TYPES]


def _check_output(args: VisualizeArgs) -> None:
    # Refuse an output the mode cannot write, or one that exists without --force, before the model is read.
    refuse_existing(args.out, force=args.force)
    suffix = Path(args.out).suffix.lower()
    if args.panel and args.future:
        raise ValueError("argument --future: not allowed with argument --panel")
    if (args.panel or args.future) and suffix != ".png":
        raise ValueError("--panel and --future write a .png")
    if not (args.panel or args.future) and suffix not in (".gif", ".mp4"):
        raise ValueError("an animation is a .gif or an .mp4 (or pass --panel / --future for a .png)")
    if suffix == ".mp4" and not (args.panel or args.future):
        figure_class()  # a clear message without matplotlib
        from matplotlib.animation import writers

        if not writers.is_available("ffmpeg"):
            raise ValueError("writing an MP4 needs ffmpeg on the PATH; write a .gif instead")
    if not args.panel and len(args.clip) != 1:
        raise ValueError("give exactly one --clip (several only with --panel)")
    if args.stride < 1 or args.top_k < 1 or args.dpi < 1:
        raise ValueError("--stride, --top-k and --dpi must be >= 1")


def _clip_directories(args: VisualizeArgs) -> list[Path]:
    # The clips drawn: those named, else the panel's; each must hold rendered frames.
    directories = (
        [find_clip(args.data, name) for name in args.clip]
        if args.clip
        else panel_clips(args.data, args.split)
    )
    for directory in directories:
        if not has_frames(directory):
            raise ValueError(
                f"{directory}: the clip has no rendered frames (its dataset was generated with --no-render; "
                f"`{LIST_CLIPS} --data {args.data} --rendered` lists the clips that have them)"
            )
    return directories


def run_visualize(args: VisualizeArgs) -> Path:
    """Draw the clips ``args`` name (an animation, a ``panel`` or a ``future``); returns the file written.

    Raises:
        FileNotFoundError: no such checkpoint. FileExistsError: ``out`` exists and ``force`` is not set.
            ValueError: an output the mode cannot write, a count below 1, no such clip, a clip without
            rendered frames.
    """
    args.check_checkpoint()
    _check_output(args)
    directories = _clip_directories(args)
    model, cfg, eta = model_from_checkpoint(args.checkpoint)
    features = resolve_features(args.checkpoint, cfg, args.feature_tag())
    shape = dict(history_len=cfg.history_len, max_objects=cfg.max_objects)
    clips = [
        score_clip(model, d, **shape, threshold=eta, features=features, batch_size=args.batch_size)
        for d in directories
    ]
    if args.panel:
        displayed = [display_index(s, frame=args.frame, offset=args.offset) for s in clips]
        path = write_panel(clips, args.out, displayed=displayed, dpi=args.dpi)
    elif args.future:
        t = display_index(clips[0], frame=args.frame, offset=args.offset)
        path = write_future(clips[0], args.out, t=t, top_k=args.top_k, dpi=args.dpi)
    else:
        path = write_animation(
            clips[0],
            args.out,
            stride=args.stride,
            dpi=args.dpi,
            playback_fps=args.fps,
            progress=args.progress,
        )
    print(f"wrote {path}")
    return path


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_visualize(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
