"""Table 2's baselines on the library's clips: Random, Range(r), Kalman, the TTC rule, the probe and a
reference.

Random, Range and Kalman are RiskBench's rules; :mod:`~torchrl_riskworld.evaluation.rules` and
:mod:`~torchrl_riskworld.evaluation.probe` add the rows fitted on train / val (:data:`FITTED`). Every
method reads the actors through ``data.perception.perceived`` and lists exactly the perceived ones
(docs/baselines.md). CLI::

    python -m torchrl_riskworld.evaluation.baselines --data DIR [--split test test_novel] [--out DIR]
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from torchrl_riskworld.cli import refuse_existing, run_main
from torchrl_riskworld.evaluation.baselines_args import METHODS, BaselinesArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import ClipAnnotation
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.evaluation.clip_scoring import (
    TEST_SPLITS,
    LoadedClip,
    Predictions,
    SplitLoader,
    clip_directories,
    flags_to_predictions,
    method_label,
    predict,
    predictions_of,
    score,
    split_loader,
)
from torchrl_riskworld.evaluation.probe import PresentFrameProbe
from torchrl_riskworld.evaluation.reaction_reference import ReactionReference
from torchrl_riskworld.evaluation.rules import FutureReference, TTCRule
from torchrl_riskworld.evaluation.tables import riskbench_tables
from torchrl_riskworld.geometry import box_corners, boxes_overlap, distance


def _centre_distance(clip, perception: str) -> Tensor:
    mask, xy, _ = perceived(clip, perception)
    gap = distance(xy.float(), clip.get(keys.CLIP_EGO_XY).float().unsqueeze(1))  # [T, M]
    return gap.masked_fill(~mask, math.inf)


@dataclass(frozen=True)
class RangeBaseline:
    """Flag the nearest perceived actor when its centre is within ``radius`` [m] of the ego's."""

    radius: float
    perception: str = "camera"

    @property
    def name(self) -> str:
        return method_label(f"Range ({self.radius:g}m)", self.perception)

    def flags(self, clip, annotation: ClipAnnotation | None = None) -> Tensor:
        gap = _centre_distance(clip, self.perception)  # [T, M]
        flagged = torch.zeros_like(gap, dtype=torch.bool)
        if gap.shape[1] == 0:
            return flagged
        nearest = gap.argmin(dim=1)
        within = gap.gather(1, nearest.unsqueeze(1)).squeeze(1) <= self.radius
        flagged[torch.arange(gap.shape[0]), nearest] = within
        return flagged


@dataclass(frozen=True)
class RandomBaseline:
    """Flag one perceived actor drawn uniformly among those within ``radius`` [m] (RiskBench: 35 m).

    Seeded per scenario, so runs are reproducible.
    """

    radius: float = 35.0
    seed: int = 0
    perception: str = "camera"

    @property
    def name(self) -> str:
        return method_label("Random", self.perception)

    def flags(self, clip, annotation: ClipAnnotation | None = None) -> Tensor:
        near = _centre_distance(clip, self.perception) <= self.radius  # [T, M]
        name = annotation.name if annotation is not None else ""
        generator = torch.Generator().manual_seed(zlib.crc32(f"{self.seed}:{name}".encode()))
        scores = torch.rand(near.shape, generator=generator).masked_fill(~near, -1.0)
        flagged = torch.zeros_like(near)
        if near.shape[1]:
            choice = scores.argmax(dim=1)
            flagged[torch.arange(near.shape[0]), choice] = near.any(dim=1)
        return flagged


def kalman_filter_window(
    positions: Tensor, observed: Tensor, dt: float, *, accel_std: float = 2.0, position_std: float = 0.3
) -> tuple[Tensor, Tensor]:
    """Constant-velocity Kalman filter over the last W frames of many tracks at once.

    The filter starts at the first observed frame of each window (position observed, velocity
    0 with a large variance) and runs to the window's last frame; unobserved frames are
    predict-only.

    Shapes:
        positions: [W, *R, 2] [m]; observed: [W, *R] bool. Returns the filtered position and
        velocity at the last frame, [*R, 2] each; tracks never observed get NaN.
    """
    W = positions.shape[0]
    R = positions.shape[1:-1]
    state = positions.new_zeros(*R, 4)
    cov = positions.new_zeros(*R, 4, 4)
    started = torch.zeros(R, dtype=torch.bool, device=positions.device)
    F = torch.eye(4, dtype=positions.dtype)
    F[0, 2] = F[1, 3] = dt
    G = torch.tensor([[dt * dt / 2, 0.0], [0.0, dt * dt / 2], [dt, 0.0], [0.0, dt]], dtype=positions.dtype)
    Q = accel_std**2 * G @ G.T
    H = torch.zeros(2, 4, dtype=positions.dtype)
    H[0, 0] = H[1, 1] = 1.0
    R_noise = position_std**2 * torch.eye(2, dtype=positions.dtype)
    start_cov = torch.diag(torch.tensor([position_std**2] * 2 + [25.0, 25.0], dtype=positions.dtype))
    for w in range(W):
        z, seen = positions[w], observed[w]
        # Predict the tracks already started.
        predicted_state = state @ F.T
        predicted_cov = F @ cov @ F.T + Q
        # Update with the observation.
        innovation = z - predicted_state[..., :2]
        S = H @ predicted_cov @ H.T + R_noise  # [*R, 2, 2]
        gain = predicted_cov @ H.T @ torch.linalg.inv(S)  # [*R, 4, 2]
        updated_state = predicted_state + (gain @ innovation.unsqueeze(-1)).squeeze(-1)
        updated_cov = (torch.eye(4, dtype=positions.dtype) - gain @ H) @ predicted_cov
        fresh = seen & ~started
        running_seen = seen & started
        start_state = torch.cat((z, torch.zeros_like(z)), dim=-1)
        state = torch.where(
            fresh.unsqueeze(-1),
            start_state,
            torch.where(
                running_seen.unsqueeze(-1),
                updated_state,
                torch.where(started.unsqueeze(-1), predicted_state, state),
            ),
        )
        cov = torch.where(
            fresh[..., None, None],
            start_cov,
            torch.where(
                running_seen[..., None, None],
                updated_cov,
                torch.where(started[..., None, None], predicted_cov, cov),
            ),
        )
        started = started | seen
    nan = torch.full_like(state, math.nan)
    state = torch.where(started.unsqueeze(-1), state, nan)
    return state[..., :2], state[..., 2:]


@dataclass(frozen=True)
class KalmanBaseline:
    """Constant-velocity Kalman filters on 1 s of history, extrapolated 1.5 s, oriented-box overlap.

    One filter per scenario and track (ego included) over the perceived positions of the last
    ``history`` seconds; an actor perceived at t is flagged when its extrapolated box overlaps the
    ego's at any checked step. The published code shares state across scenarios and has a typo in
    its box test; neither is repeated here.

    Args:
        history: seconds of track history each filter sees [s].
        horizon: how far the estimates are extrapolated [s].
        step: time between the overlap checks [s].
        dt: frame period [s].
        perception: ``"camera"`` or ``"oracle"``.
    """

    history: float = 1.0
    horizon: float = 1.5
    step: float = 0.1
    dt: float = 0.05
    perception: str = "camera"

    @property
    def name(self) -> str:
        return method_label("Kalman", self.perception)

    def _filtered(self, clip) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        # Filtered positions and velocities at every anchor t: actors [T, M, 2], ego [T, 2].
        mask, xy, _ = perceived(clip, self.perception)
        T = mask.shape[0]
        W = max(1, round(self.history / self.dt))
        # Window w of anchor t holds frame t - W + 1 + w (clamped; frames before the clip are unobserved).
        index = torch.arange(T).unsqueeze(0) + torch.arange(-W + 1, 1).unsqueeze(1)  # [W, T]
        inside = index >= 0
        index = index.clamp_min(0)
        actor_seen = mask[index] & inside.unsqueeze(-1)  # [W, T, M]
        actor_pos, actor_vel = kalman_filter_window(xy.float()[index], actor_seen, self.dt)  # [T, M, 2]
        ego_pos, ego_vel = kalman_filter_window(
            clip.get(keys.CLIP_EGO_XY).float()[index], inside, self.dt
        )  # [T, 2]
        return actor_pos, actor_vel, ego_pos, ego_vel

    def flags(self, clip, annotation: ClipAnnotation | None = None) -> Tensor:
        mask = perceived(clip, self.perception)[0]
        T, M = mask.shape
        actor_pos, actor_vel, ego_pos, ego_vel = self._filtered(clip)
        times = torch.arange(self.step, self.horizon + self.step / 2, self.step)  # [S]
        S = times.shape[0]
        future_actor = (
            actor_pos.unsqueeze(0) + actor_vel.unsqueeze(0) * times[:, None, None, None]
        )  # [S, T, M, 2]
        future_ego = ego_pos.unsqueeze(0) + ego_vel.unsqueeze(0) * times[:, None, None]  # [S, T, 2]
        actor_heading = _heading(actor_vel, clip.get(keys.CLIP_ACTOR_HEADING).float()).expand(S, T, M)
        ego_heading = _heading(ego_vel, clip.get(keys.CLIP_EGO_HEADING).float()).expand(S, T)
        actor_box = box_corners(
            future_actor,
            actor_heading,
            clip.get(keys.CLIP_ACTOR_LENGTH).float().expand(S, T, M),
            clip.get(keys.CLIP_ACTOR_WIDTH).float().expand(S, T, M),
        )  # [S, T, M, 4, 2]
        ego_box = box_corners(
            future_ego,
            ego_heading,
            clip.get(keys.CLIP_EGO_LENGTH).float().expand(S, T),
            clip.get(keys.CLIP_EGO_WIDTH).float().expand(S, T),
        )  # [S, T, 4, 2]
        overlap = boxes_overlap(ego_box.unsqueeze(2).expand_as(actor_box), actor_box)  # [S, T, M]
        return overlap.any(dim=0) & torch.isfinite(actor_pos).all(-1) & mask


def _heading(velocity: Tensor, recorded: Tensor) -> Tensor:
    # The direction of motion when moving faster than 1 m/s, the recorded heading otherwise [rad].
    moving = torch.linalg.vector_norm(velocity, dim=-1) > 1.0
    return torch.where(moving, torch.atan2(velocity[..., 1], velocity[..., 0]), recorded)


#: RiskBench's rules, used as they are; with :data:`FITTED`, the methods :data:`METHODS` names in row order
#: (the command line's choices, from ``baselines_args``).
BASELINES = {
    "random": RandomBaseline(),
    "range5": RangeBaseline(5.0),
    "range10": RangeBaseline(10.0),
    "kalman": KalmanBaseline(),
}
#: Rows whose parameters are fitted on train / val first: ``fit(clips, metadata, perception=...)``.
FITTED = {
    "ttc": TTCRule.fit,
    "probe": PresentFrameProbe.fit,
    "probe_no_ego": PresentFrameProbe.fit_without_ego_motion,  # how much the ego's own reaction gives away
    "history_probe": PresentFrameProbe.fit_history,  # how much the history explains, with no future
    "future": FutureReference.fit,
    "reaction_future": ReactionReference.fit,  # the labeller's rule on the logged ego
}


#: The fitted rows that need scikit-learn (the probes).
_NEEDS_SCIKIT_LEARN = ("probe", "probe_no_ego", "history_probe")


def default_methods() -> list[str]:
    """:data:`METHODS`, without the probes when scikit-learn is not installed (:func:`left_out_note`)."""
    if importlib.util.find_spec("sklearn") is not None:
        return list(METHODS)
    return [name for name in METHODS if name not in _NEEDS_SCIKIT_LEARN]


def left_out_note() -> str | None:
    """The note a command prints after its tables when :func:`default_methods` left the probes out (None
    with scikit-learn installed): after the run, so that an error stays the only line of a failed one."""
    if importlib.util.find_spec("sklearn") is not None:
        return None
    return (
        "note: scikit-learn is not installed, the probes are left out "
        "(pip install 'torchrl_riskworld[analysis]')"
    )


def build_methods(
    names: Sequence[str],
    data: str | os.PathLike,
    *,
    perception: str = "camera",
    clips: SplitLoader | None = None,
) -> dict:
    """``{name: method}`` for keys of :data:`METHODS`; the :data:`FITTED` ones are fitted on train / val.

    Raises:
        KeyError: an unknown name. ValueError: a fit split without clips. ImportError: the probe
        without scikit-learn.
    """
    clips = split_loader(data) if clips is None else clips
    methods = {}
    for name in names:
        if name in BASELINES:
            methods[name] = replace(BASELINES[name], perception=perception)
        elif name in FITTED:
            methods[name] = FITTED[name](clips, data, perception=perception)
        else:
            raise KeyError(f"unknown method {name!r}; expected one of {METHODS}")
    return methods


def run_methods(
    methods: dict, clips: Sequence[LoadedClip], metadata: str | os.PathLike, out: Path | None = None
) -> dict:
    """``{label: metrics}`` of every method on ``clips``, with its ``parameters`` and ``perception``.

    Writes ``out/{name}/{type}.json`` (RiskBench's format) when ``out`` is given.
    """
    results = {}
    for name, method in methods.items():
        predictions = predictions_of(method, clips)
        metrics = score(predictions, metadata)
        metrics["perception"] = method.perception
        if getattr(method, "parameters", None):
            metrics["parameters"] = method.parameters
        results[method.name] = metrics
        if out is not None:
            for scenario_type, scenarios in predictions.items():
                write_json_atomic(out / name / f"{scenario_type}.json", scenarios)
    return results


def reported_splits(clips: SplitLoader, splits: Sequence[str]) -> list[str]:
    """The splits of ``splits`` that hold clips, in order."""
    return [split for split in dict.fromkeys(splits) if clips(split)]


def evaluate_methods(
    names: Sequence[str],
    data: str | os.PathLike,
    splits: Sequence[str] = TEST_SPLITS,
    *,
    perception: str = "camera",
    out: Path | None = None,
    split_dirs: bool = True,
    first: Callable[[str, Path | None], dict] | None = None,
) -> dict:
    """Table 2's methods fitted on train / val and scored on each split of ``splits`` that has clips.

    Args:
        names: keys of :data:`METHODS`.
        data: the dataset directory (clips and RiskBench metadata).
        splits: the splits to report (``"all"``: every clip); those without clips are skipped.
        perception: ``"camera"`` or ``"oracle"``.
        out: where predictions and metrics go (None: nothing is written).
        split_dirs: write under ``out/{split}/`` and ``out/metrics.json`` as ``{"splits": ...}``; False
            (one split only): directly under ``out``, ``metrics.json`` as ``{label: metrics}``.
        first: ``first(split, where) -> {label: metrics}``, rows placed before the baselines (RiskWorld).

    Returns:
        ``{split: {label: metrics}}``.

    Raises:
        ValueError: none of ``splits`` has clips, or several with ``split_dirs=False`` (and the errors
        of :func:`build_methods`).
    """
    clips = split_loader(data)
    reported = reported_splits(clips, splits)
    if not reported:
        raise ValueError(f"{data}: no clip in the splits {list(splits)}")
    if not split_dirs and len(reported) > 1:
        raise ValueError(f"split_dirs=False takes one split, got {reported}")
    methods = build_methods(names, data, perception=perception, clips=clips)
    results = {}
    for split in reported:
        where = None if out is None else (out / split if split_dirs else out)
        results[split] = {} if first is None else first(split, where)
        results[split] |= run_methods(methods, clips(split), data, where)
        if where is not None:
            write_json_atomic(where / "metrics.json", results[split])
    if out is not None and split_dirs:
        write_json_atomic(out / "metrics.json", {"splits": results})
    return results


@one_writer()
def run_baselines(args: BaselinesArgs) -> dict:
    """Fit and score the baselines as ``args`` say (:func:`evaluate_methods`), print the tables; returns the
    results.

    Raises:
        FileExistsError: ``out`` holds results and not ``force``.
    """
    refuse_existing(args.out, force=args.force)
    results = evaluate_methods(
        args.methods or default_methods(), args.data, args.split, perception=args.perception, out=args.out
    )
    print(riskbench_tables(results))
    if not args.methods and (note := left_out_note()):
        print(note, file=sys.stderr)
    return results


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_baselines(parse_args(argv))
    return 0


__all__ = [
    "BASELINES",
    "BaselinesArgs",
    "FITTED",
    "METHODS",
    "KalmanBaseline",
    "Predictions",
    "RandomBaseline",
    "RangeBaseline",
    "build_methods",
    "default_methods",
    "left_out_note",
    "clip_directories",
    "evaluate_methods",
    "flags_to_predictions",
    "kalman_filter_window",
    "main",
    "predict",
    "reported_splits",
    "run_baselines",
    "run_methods",
    "score",
    "split_loader",
]


if __name__ == "__main__":
    sys.exit(run_main(main))
