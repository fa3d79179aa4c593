"""RiskBench's rule-based baselines on the library's clips: Random, Range(r), Kalman filter.

Every baseline is causal (frame t uses frames ≤ t only) and writes predictions in RiskBench's
format, ``{frame: {actor_id: bool}}`` per scenario, over the actors present in each frame
(within the clip's perception radius), so :mod:`torchrl_riskworld.evaluation.metrics` scores
them exactly like RiskBench's own files.

- ``Random``: one actor drawn uniformly among those within 35 m is flagged (none when there is
  none), as in RiskBench; seeded per scenario, so runs are reproducible.
- ``Range (r m)``: the nearest actor by centre distance is flagged when it is within r metres.
- ``Kalman``: a constant-velocity Kalman filter per track (ego included) over the last 1 s,
  its estimate extrapolated 1.5 s ahead, and an actor flagged when its oriented box overlaps the
  ego's at any predicted step. Each scenario and each track has its own filter (the published
  code shares state across scenarios and has a typo in its box test; neither is repeated here).

CLI::

    python -m torchrl_riskworld.evaluation.baselines --data DIR --split test --out DIR
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip import CLIPS_DIR, ClipAnnotation, load_clip
from torchrl_riskworld.evaluation.metrics import evaluate_type
from torchrl_riskworld.geometry import box_corners, boxes_overlap, distance

Predictions = dict[int, dict[str, bool]]


def _actor_ids(clip) -> list[str]:
    return [str(i) for i in clip.get(keys.CLIP_ACTOR_ID)[0].tolist()]


def flags_to_predictions(clip, flagged: Tensor) -> Predictions:
    """RiskBench-format predictions from per-frame flags over the clip's actor slots.

    Shapes:
        flagged: [T, M] bool. Actors absent in a frame are not listed in it.
    """
    ids = _actor_ids(clip)
    present = clip.get(keys.CLIP_ACTOR_PRESENT)
    frames = clip.get(keys.CLIP_FRAME).tolist()
    return {
        frame: {ids[m]: bool(flagged[t, m]) for m in torch.nonzero(present[t]).flatten().tolist()}
        for t, frame in enumerate(frames)
    }


def _centre_distance(clip) -> Tensor:
    gap = distance(clip.get(keys.CLIP_ACTOR_XY), clip.get(keys.CLIP_EGO_XY).unsqueeze(1))  # [T, M]
    return gap.masked_fill(~clip.get(keys.CLIP_ACTOR_PRESENT), math.inf)


@dataclass(frozen=True)
class RangeBaseline:
    """Flag the nearest actor when its centre is within ``radius`` [m] of the ego's."""

    radius: float

    @property
    def name(self) -> str:
        return f"Range ({self.radius:g}m)"

    def flags(self, clip, annotation: ClipAnnotation | None = None) -> Tensor:
        gap = _centre_distance(clip)  # [T, M]
        flagged = torch.zeros_like(gap, dtype=torch.bool)
        if gap.shape[1] == 0:
            return flagged
        nearest = gap.argmin(dim=1)
        within = gap.gather(1, nearest.unsqueeze(1)).squeeze(1) <= self.radius
        flagged[torch.arange(gap.shape[0]), nearest] = within
        return flagged


@dataclass(frozen=True)
class RandomBaseline:
    """Flag one actor drawn uniformly among those within ``radius`` [m] (RiskBench: 35 m)."""

    radius: float = 35.0
    seed: int = 0

    @property
    def name(self) -> str:
        return "Random"

    def flags(self, clip, annotation: ClipAnnotation | None = None) -> Tensor:
        gap = _centre_distance(clip)
        near = gap <= self.radius  # [T, M]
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
        state = torch.where(fresh.unsqueeze(-1), start_state,
                            torch.where(running_seen.unsqueeze(-1), updated_state,
                                        torch.where(started.unsqueeze(-1), predicted_state, state)))  # fmt: skip
        cov = torch.where(fresh[..., None, None], start_cov,
                          torch.where(running_seen[..., None, None], updated_cov,
                                      torch.where(started[..., None, None], predicted_cov, cov)))  # fmt: skip
        started = started | seen
    nan = torch.full_like(state, math.nan)
    state = torch.where(started.unsqueeze(-1), state, nan)
    return state[..., :2], state[..., 2:]


@dataclass(frozen=True)
class KalmanBaseline:
    """Constant-velocity Kalman filters on 1 s of history, extrapolated 1.5 s, oriented-box overlap.

    Args:
        history: seconds of track history each filter sees [s].
        horizon: how far the estimates are extrapolated [s].
        step: time between the overlap checks [s].
        dt: frame period [s].
    """

    history: float = 1.0
    horizon: float = 1.5
    step: float = 0.1
    dt: float = 0.05

    @property
    def name(self) -> str:
        return "Kalman"

    def flags(self, clip, annotation: ClipAnnotation | None = None) -> Tensor:
        T, M = clip.get(keys.CLIP_ACTOR_PRESENT).shape
        W = max(1, round(self.history / self.dt))
        # Window w of anchor t holds frame t - W + 1 + w (clamped; frames before the clip are unobserved).
        index = torch.arange(T).unsqueeze(0) + torch.arange(-W + 1, 1).unsqueeze(1)  # [W, T]
        inside = index >= 0
        index = index.clamp_min(0)
        actor_xy = clip.get(keys.CLIP_ACTOR_XY)[index]  # [W, T, M, 2]
        actor_seen = clip.get(keys.CLIP_ACTOR_PRESENT)[index] & inside.unsqueeze(-1)  # [W, T, M]
        ego_xy = clip.get(keys.CLIP_EGO_XY)[index]  # [W, T, 2]
        actor_pos, actor_vel = kalman_filter_window(actor_xy, actor_seen, self.dt)  # [T, M, 2]
        ego_pos, ego_vel = kalman_filter_window(ego_xy, inside, self.dt)  # [T, 2]
        times = torch.arange(self.step, self.horizon + self.step / 2, self.step)  # [S]

        def heading(velocity: Tensor, observed: Tensor) -> Tensor:
            moving = torch.linalg.vector_norm(velocity, dim=-1) > 1.0
            return torch.where(moving, torch.atan2(velocity[..., 1], velocity[..., 0]), observed)

        actor_heading = heading(actor_vel, clip.get(keys.CLIP_ACTOR_HEADING))  # [T, M]
        ego_heading = heading(ego_vel, clip.get(keys.CLIP_EGO_HEADING))  # [T]
        future_actor = actor_pos.unsqueeze(0) + actor_vel.unsqueeze(0) * times[:, None, None, None]  # [S, T, M, 2]
        future_ego = ego_pos.unsqueeze(0) + ego_vel.unsqueeze(0) * times[:, None, None]  # [S, T, 2]
        S = times.shape[0]
        actor_box = box_corners(
            future_actor, actor_heading.expand(S, T, M),
            clip.get(keys.CLIP_ACTOR_LENGTH).expand(S, T, M), clip.get(keys.CLIP_ACTOR_WIDTH).expand(S, T, M),
        )  # fmt: skip  # [S, T, M, 4, 2]
        ego_box = box_corners(
            future_ego, ego_heading.expand(S, T),
            clip.get(keys.CLIP_EGO_LENGTH).expand(S, T), clip.get(keys.CLIP_EGO_WIDTH).expand(S, T),
        )  # fmt: skip  # [S, T, 4, 2]
        overlap = boxes_overlap(ego_box.unsqueeze(2).expand_as(actor_box), actor_box)  # [S, T, M]
        valid = torch.isfinite(actor_pos).all(-1) & clip.get(keys.CLIP_ACTOR_PRESENT)  # [T, M]
        return overlap.any(dim=0) & valid


BASELINES = {
    "random": RandomBaseline(),
    "range5": RangeBaseline(5.0),
    "range10": RangeBaseline(10.0),
    "kalman": KalmanBaseline(),
}


def clip_directories(data: str | os.PathLike, split: str | None = None) -> Iterable[Path]:
    """The clip directories of a generated or converted dataset, optionally of one split."""
    from torchrl_riskworld.data.clip import load_annotation

    root = Path(data) / CLIPS_DIR
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no clips (is {data} a dataset directory?)")
    for directory in sorted(root.glob("*/[!.]*")):
        if split is None or load_annotation(directory).split == split:
            yield directory


def predict(baseline, data: str | os.PathLike, split: str | None = None) -> dict[str, dict[str, Predictions]]:
    """Predictions of one baseline on every clip of a split: ``{type: {scenario: {frame: {id: bool}}}}``."""
    out: dict[str, dict[str, Predictions]] = {t: {} for t in keys.SCENARIO_TYPES}
    for directory in clip_directories(data, split):
        clip, annotation = load_clip(directory)
        out[annotation.scenario_type][annotation.name] = flags_to_predictions(clip, baseline.flags(clip, annotation))
    return out


def score(predictions: dict[str, dict[str, Predictions]], metadata: str | os.PathLike) -> dict:
    """RiskBench metrics per type and pooled "all" F1, from predictions and a metadata directory."""
    from torchrl_riskworld.evaluation.metrics import precision_recall_f1

    results: dict = {}
    totals = dict(TP=0, FP=0, FN=0, TN=0)
    for scenario_type, scenarios in predictions.items():
        if not scenarios:
            continue
        results[scenario_type] = evaluate_type(scenarios, scenario_type, metadata)
        for name in totals:
            totals[name] += results[scenario_type][name]
    _, _, f1 = precision_recall_f1(totals["TP"], totals["FP"], totals["FN"])
    results["all"] = {"f1": f1, **totals}
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_riskworld.evaluation.baselines",
        description="Run RiskBench's rule-based baselines on a dataset and score them like RiskBench.",
    )
    parser.add_argument("--data", type=Path, required=True, help="dataset directory (clips/ and metadata)")
    parser.add_argument("--split", default="test", choices=["train", "val", "test", "all"], help="default: test")
    parser.add_argument("--methods", nargs="+", default=list(BASELINES), choices=list(BASELINES))
    parser.add_argument("--out", type=Path, default=None, help="write {method}/{type}.json and metrics.json here")
    args = parser.parse_args(argv)
    split = None if args.split == "all" else args.split
    from torchrl_riskworld.evaluation.report import riskbench_table

    results = {}
    for method in args.methods:
        baseline = BASELINES[method]
        predictions = predict(baseline, args.data, split)
        results[baseline.name] = score(predictions, args.data)
        if args.out is not None:
            for scenario_type, scenarios in predictions.items():
                write_json_atomic(args.out / method / f"{scenario_type}.json", scenarios)
    if args.out is not None:
        write_json_atomic(args.out / "metrics.json", results)
    print(riskbench_table(results))
    return 0




if __name__ == "__main__":
    sys.exit(main())
