"""Learned probes without a future: gradient boosting on each perceived candidate's frame t, or its history.

:func:`present_features` describes a candidate by what frame t shows (ego-frame position, velocity,
relative heading, size, category, distance, box TTC, the ego's speed and acceleration; no history,
no future). :func:`history_features` adds how its motion features changed over the last K frames
(what a manoeuvre's onset shows: deceleration, lateral drift, turning) — still no future and no
rollout. :class:`PresentFrameProbe` fits scikit-learn's ``HistGradientBoostingClassifier`` on the
train split's (frame, candidate) pairs against y_t^i and chooses its threshold on val; with
``history_frames = K > 1`` it is the history-only probe. scikit-learn comes with the ``analysis``
extra (``pip install 'torchrl_riskworld[analysis]'``).

Examples:
    >>> len(PROBE_FEATURES), PROBE_FEATURES[:4]
    (18, ('x', 'y', 'vx', 'vy'))
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.data import detectors
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.evaluation.clip_scoring import (
    LoadedClip,
    SplitLoader,
    best_threshold,
    fitting_clips,
    method_label,
    pair_targets,
    scores_of,
)
from torchrl_riskworld.evaluation.pairs import DEFAULT_GRID
from torchrl_riskworld.evaluation.rules import perceived_ttc
from torchrl_riskworld.geometry import distance, to_ego_frame, vector_to_ego_frame

#: The probe's input features, in order (ego frame at t, x forward, y left).
PROBE_FEATURES = (
    "x",
    "y",  # [m]
    "vx",
    "vy",  # [m/s], relative to the ego
    "cos_heading",
    "sin_heading",  # heading relative to the ego's
    "length",
    "width",  # [m]
    *(f"is_{name}" for name in keys.OBJECT_CATEGORIES),
    "distance",  # [m], centre to centre
    "ttc",  # [s], box TTC (perceived_ttc), TTC_CAP when none within the horizon
    "ego_speed",  # [m/s]
    "ego_acceleration",  # [m/s²]
)
#: The last features: the ego's own motion (its reaction is visible there), left out by ``ego_motion=False``.
EGO_MOTION_FEATURES = ("ego_speed", "ego_acceleration")
#: The TTC feature's value when the boxes do not meet within the TTC horizon [s].
TTC_CAP = 10.0
#: The features :func:`history_features` differences over the history (what moves; not size or category).
MOTION_FEATURES = (
    "x",
    "y",
    "vx",
    "vy",
    "cos_heading",
    "sin_heading",
    "distance",
    "ttc",
    *EGO_MOTION_FEATURES,
)
#: The history probe's default K: the paper's history length (16 frames, 0.75 s at 20 Hz).
HISTORY_FRAMES = 16


def present_features(clip: TensorDictBase, perception: str = "camera", *, ego_motion: bool = True) -> Tensor:
    """Every actor slot's :data:`PROBE_FEATURES` at each frame, from that frame alone.

    ``ego_motion=False`` leaves out :data:`EGO_MOTION_FEATURES` (F = 16): what the actors alone show.

    Shapes:
        clip: batch size [T] with M actor slots. Returns [T, M, F] float32 (meaningless where the
        actor is not perceived).
    """
    mask, xy, velocity = perceived(clip, perception)
    T, M = mask.shape
    ego_xy, heading = clip.get(keys.CLIP_EGO_XY).float(), clip.get(keys.CLIP_EGO_HEADING).float()
    speed = clip.get(keys.CLIP_EGO_SPEED).float()
    ego_velocity = detectors.ego_velocity(clip).float()  # [T, 2]
    local = to_ego_frame(xy.float(), ego_xy.unsqueeze(1), heading.unsqueeze(1))  # [T, M, 2]
    rel_velocity = vector_to_ego_frame(velocity.float() - ego_velocity.unsqueeze(1), heading.unsqueeze(1))
    rel_heading = clip.get(keys.CLIP_ACTOR_HEADING).float() - heading.unsqueeze(1)  # [T, M]
    category = clip.get(keys.CLIP_ACTOR_CATEGORY).clamp(0, len(keys.OBJECT_CATEGORIES) - 1)
    ttc = perceived_ttc(clip, perception).clamp_max(TTC_CAP)  # [T, M]
    columns = (
        local,
        rel_velocity,
        torch.stack((rel_heading.cos(), rel_heading.sin()), -1),
        torch.stack((clip.get(keys.CLIP_ACTOR_LENGTH).float(), clip.get(keys.CLIP_ACTOR_WIDTH).float()), -1),
        torch.nn.functional.one_hot(category, len(keys.OBJECT_CATEGORIES)).float(),
        distance(local).unsqueeze(-1),
        ttc.unsqueeze(-1),
        torch.stack((speed, clip.get(keys.CLIP_EGO_ACCELERATION).float()), -1).unsqueeze(1).expand(T, M, 2),
    )
    return torch.cat(columns if ego_motion else columns[:-1], dim=-1)  # [T, M, F]


def history_features(
    clip: TensorDictBase, perception: str = "camera", *, frames: int, ego_motion: bool = True
) -> Tensor:
    """:func:`present_features` at t, their :data:`MOTION_FEATURES`' change since frame t − K + 1, and
    whether the actor was perceived then.

    Frames before the clip's first count as its first (a history shorter than K at the clip's start,
    as the model's windows pad it); where the actor was not perceived K − 1 frames ago, the changes are 0
    and the last feature says so. Reads frames t − K + 1 .. t only.

    Shapes:
        clip: batch size [T] with M actor slots. Returns [T, M, F + F_motion + 1] float32 (F, F_motion
        without the ego's two features when ``ego_motion=False``).
    """
    if frames < 2:
        raise ValueError(f"a history needs frames >= 2, got {frames}")
    present = present_features(clip, perception, ego_motion=ego_motion)  # [T, M, F]
    mask = perceived(clip, perception)[0]  # [T, M]
    names = PROBE_FEATURES if ego_motion else PROBE_FEATURES[: -len(EGO_MOTION_FEATURES)]
    moving = [names.index(name) for name in MOTION_FEATURES if name in names]
    earlier = (torch.arange(present.shape[0]) - (frames - 1)).clamp_min(0)  # [T]
    seen = mask[earlier]  # [T, M]
    change = (present[..., moving] - present[earlier][..., moving]).masked_fill(~seen.unsqueeze(-1), 0.0)
    return torch.cat((present, change, seen.unsqueeze(-1).float()), dim=-1)


def probe_features(
    clip: TensorDictBase, perception: str = "camera", *, ego_motion: bool = True, history_frames: int = 1
) -> Tensor:
    """:func:`present_features` (``history_frames = 1``) or :func:`history_features` (K > 1 frames)."""
    if history_frames == 1:
        return present_features(clip, perception, ego_motion=ego_motion)
    return history_features(clip, perception, frames=history_frames, ego_motion=ego_motion)


def gradient_boosting(random_state: int, max_iter: int):
    """An unfitted ``HistGradientBoostingClassifier`` (the probes' and the decision-actor locator's model).

    Raises:
        ImportError: scikit-learn is not installed (with the install hint).
    """
    try:
        from sklearn.ensemble import HistGradientBoostingClassifier
    except ImportError as error:
        raise ImportError(
            "the probes and the decision-actor locator need scikit-learn: "
            "pip install 'torchrl_riskworld[analysis]'"
        ) from error
    return HistGradientBoostingClassifier(max_iter=max_iter, random_state=random_state)


def one_sklearn_thread():
    """A context in which scikit-learn's OpenMP pool uses one thread.

    torch and scikit-learn each load an OpenMP runtime; their threads spinning against each other cost
    over 10x the time on 2 busy cores (experiments.decision_space.embed does the same).
    """
    from threadpoolctl import threadpool_limits  # a scikit-learn dependency

    return threadpool_limits(limits=1)


def training_pairs(
    clips: Sequence[LoadedClip],
    perception: str = "camera",
    *,
    ego_motion: bool = True,
    history_frames: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Features (:func:`probe_features`) and labels y_t^i of every perceived (frame, candidate) pair.

    Shapes:
        Returns ``X`` [P, F] float32 and ``y`` [P] bool.
    """
    features, labels = [], []
    for clip, annotation in clips:
        mask = perceived(clip, perception)[0]
        features.append(
            probe_features(clip, perception, ego_motion=ego_motion, history_frames=history_frames)[mask]
        )
        labels.append(pair_targets(clip, annotation)[mask])
    if not features:
        width = len(PROBE_FEATURES) - (0 if ego_motion else len(EGO_MOTION_FEATURES))
        if history_frames > 1:
            width += len(MOTION_FEATURES) - (0 if ego_motion else len(EGO_MOTION_FEATURES)) + 1
        return np.zeros((0, width), np.float32), np.zeros(0, bool)
    return torch.cat(features).numpy(), torch.cat(labels).numpy()


def subsample(
    y: np.ndarray, *, max_pairs: int, negatives_per_positive: float, random_state: int
) -> np.ndarray:
    """Indices of the pairs kept for training: every positive (at most ``max_pairs / (1 + ratio)``) and
    at most ``negatives_per_positive`` negatives per kept positive, drawn uniformly; ``max_pairs`` in all.

    Examples:
        >>> y = np.array([True] * 2 + [False] * 100)
        >>> keep = subsample(y, max_pairs=1000, negatives_per_positive=10, random_state=0)
        >>> int(y[keep].sum()), int((~y[keep]).sum())
        (2, 20)
    """
    rng = np.random.default_rng(random_state)
    positive, negative = np.flatnonzero(y), np.flatnonzero(~y)
    room = int(max_pairs / (1 + negatives_per_positive))
    if positive.size > room:
        positive = rng.choice(positive, room, replace=False)
    count = min(negative.size, int(negatives_per_positive * max(positive.size, 1)), max_pairs - positive.size)
    negative = rng.choice(negative, count, replace=False)
    return np.sort(np.concatenate((positive, negative)))


@dataclass(frozen=True, eq=False)
class PresentFrameProbe:
    """Gradient boosting on :func:`present_features`; flags the pairs whose probability is ≥ ``threshold``.

    Args:
        estimator: a fitted scikit-learn classifier (:meth:`fit`).
        threshold: η on the predicted probability (chosen on val by :meth:`fit`).
        perception: ``"camera"`` or ``"oracle"``.
        parameters: what :meth:`fit` chose and trained on, stored beside the scores.
        ego_motion: whether the features include the ego's speed and acceleration (the ego's own
            reaction); the row without them measures what the other actors' frame-t states alone give.
        history_frames: K; 1 reads frame t alone (:func:`present_features`), K > 1 also the changes
            over frames t − K + 1 .. t (:func:`history_features`): the history-only probe.
    """

    estimator: object
    threshold: float = 0.5
    perception: str = "camera"
    parameters: dict = field(default_factory=dict)
    ego_motion: bool = True
    history_frames: int = 1

    @property
    def name(self) -> str:
        base = (
            "Present-frame probe"
            if self.history_frames == 1
            else f"History probe (K = {self.history_frames})"
        )
        return method_label(base if self.ego_motion else f"{base} (no ego motion)", self.perception)

    def scores(self, clip: TensorDictBase, annotation=None) -> Tensor:
        """P(y_t^i = 1) of every perceived candidate from its features up to t; 0 for the others.

        Shapes:
            Returns [T, M].
        """
        mask = perceived(clip, self.perception)[0]
        out = torch.zeros(mask.shape, dtype=torch.float64)
        if mask.any():
            x = probe_features(
                clip, self.perception, ego_motion=self.ego_motion, history_frames=self.history_frames
            )[mask].numpy()
            with one_sklearn_thread():
                probability = self.estimator.predict_proba(x)[:, 1]
            out[mask] = torch.from_numpy(probability.astype(np.float64))
        return out

    def flags(self, clip: TensorDictBase, annotation=None) -> Tensor:
        return (self.scores(clip, annotation) >= self.threshold) & perceived(clip, self.perception)[0]

    @classmethod
    def fit(
        cls,
        clips: SplitLoader,
        metadata,
        *,
        perception: str = "camera",
        train_split: str = "train",
        val_split: str = "val",
        max_pairs: int = 200_000,
        negatives_per_positive: float = 10.0,
        random_state: int = 0,
        max_iter: int = 200,
        grid: Sequence[float] = DEFAULT_GRID,
        ego_motion: bool = True,
        history_frames: int = 1,
    ) -> PresentFrameProbe:
        """Train on ``clips(train_split)``, choose η on ``clips(val_split)`` (All-F1; ties: the smallest η).

        Every positive pair is kept and negatives are subsampled to ``negatives_per_positive`` per
        positive, ``max_pairs`` in all (:func:`subsample`); the seed ``random_state`` fixes both the
        subsample and the classifier.

        Raises:
            ImportError: scikit-learn is not installed.
            ValueError: no clip in a split, or no positive pair in train.
        """
        estimator = gradient_boosting(random_state, max_iter)
        if history_frames < 1:
            raise ValueError(f"history_frames must be >= 1, got {history_frames}")
        x, y = training_pairs(
            fitting_clips(clips(train_split), train_split),
            perception,
            ego_motion=ego_motion,
            history_frames=history_frames,
        )
        if not y.any():
            raise ValueError(f"no positive (frame, actor) pair in {train_split!r} to train the probe on")
        keep = subsample(
            y, max_pairs=max_pairs, negatives_per_positive=negatives_per_positive, random_state=random_state
        )
        with one_sklearn_thread():
            estimator.fit(x[keep], y[keep])
        probe = cls(estimator, perception=perception, ego_motion=ego_motion, history_frames=history_frames)
        scores = scores_of(probe, fitting_clips(clips(val_split), val_split))
        index, f1 = best_threshold(scores, metadata, grid)
        chosen = {
            "threshold": grid[index],
            "chosen_on": val_split,
            "val_all_f1": f1,
            "trained_on": train_split,
            "train_pairs": int(keep.size),
            "train_positives": int(y[keep].sum()),
            "negatives_per_positive": negatives_per_positive,
            "random_state": random_state,
            "ego_motion": ego_motion,
            "history_frames": history_frames,
        }
        return cls(
            estimator,
            threshold=grid[index],
            perception=perception,
            parameters=chosen,
            ego_motion=ego_motion,
            history_frames=history_frames,
        )

    @classmethod
    def fit_without_ego_motion(cls, clips: SplitLoader, metadata, **kwargs) -> PresentFrameProbe:
        """:meth:`fit` on the actors' features only (``ego_motion=False``): Table 2's diagnostic row."""
        return cls.fit(clips, metadata, ego_motion=False, **kwargs)

    @classmethod
    def fit_history(cls, clips: SplitLoader, metadata, **kwargs) -> PresentFrameProbe:
        """:meth:`fit` on :func:`history_features` over :data:`HISTORY_FRAMES` frames: the history-only row,
        between the present-frame probe and methods that read or imagine the future."""
        kwargs.setdefault("history_frames", HISTORY_FRAMES)
        return cls.fit(clips, metadata, **kwargs)


__all__ = [
    "EGO_MOTION_FEATURES",
    "HISTORY_FRAMES",
    "MOTION_FEATURES",
    "PROBE_FEATURES",
    "PresentFrameProbe",
    "TTC_CAP",
    "gradient_boosting",
    "history_features",
    "one_sklearn_thread",
    "present_features",
    "probe_features",
    "subsample",
    "training_pairs",
]
