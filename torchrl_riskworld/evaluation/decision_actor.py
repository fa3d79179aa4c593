"""Which actor of a look-alike clip is its *decision actor*: recorded by the generator, or found from what the
clip shows up to t_d.

Clips generated since the annotation records it name the decision actor in ``extra["decision_actor"]``
(:func:`recorded_decision_actor`); :func:`decision_actor` uses that record and falls back on the locator
below for older sets.

A look-alike family's two branches run the same scene up to the decision frame t_d
(docs/data.md, "Look-alike families"). A risky clip's annotation names its risk actor; a negative
clip's names no actor, although one actor performed the same shared manoeuvre and then gave it up.
To compare the two branches actor for actor, both need that actor, and finding it must not depend on
the branch: :class:`DecisionActorLocator` picks, in *every* clip, the actor that a classifier of
frames ≤ t_d rates most like a risky clip's risk actor at t_d. Since the branches' scenes have the same
distribution up to t_d, the pick has the same distribution in both, so it cannot make one branch look
riskier than the other before t_d; its agreement with the annotated risk actor on risky clips
(:meth:`DecisionActorLocator.agreement`) says how often it finds the manoeuvring actor, and by the
same argument how often it does on negative clips.

The classifier is scikit-learn's gradient boosting on
:func:`~torchrl_riskworld.evaluation.probe.history_features` of the ground-truth actors (the decision
actor is a fact of the scene, not of a camera), trained on the risky clips of the train split, the risk
actor being the positive at t_d.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from tensordict import TensorDictBase

from torchrl_riskworld import keys
from torchrl_riskworld.data.clip_format import ClipAnnotation
from torchrl_riskworld.evaluation.clip_scoring import LoadedClip, fitting_clips
from torchrl_riskworld.evaluation.metrics import ID_MODULUS
from torchrl_riskworld.evaluation.probe import (
    HISTORY_FRAMES,
    gradient_boosting,
    history_features,
    one_sklearn_thread,
)

#: The branch of a look-alike clip whose annotation names the risk actor (``extra["branch"]``).
RISKY = "risky"
#: How the locator sees actors: every recorded one, exact states.
LOCATOR_PERCEPTION = "oracle"


def decision_index(clip: TensorDictBase, annotation: ClipAnnotation) -> int | None:
    """The row of ``clip`` at t_d (``extra["decision_frame"]``, a clip frame number), None for a clip that
    is not a look-alike or whose t_d it does not hold."""
    frame = annotation.extra.get("decision_frame")
    if frame is None or annotation.extra.get("branch") is None:
        return None
    rows = (clip.get(keys.CLIP_FRAME) == int(frame)).nonzero()
    return int(rows[0, 0]) if rows.numel() else None


def _slot_at(clip: TensorDictBase, row: int, actor_id: int) -> int | None:
    # The slot of actor `actor_id` (compared modulo 65536) at `row`, None where it is not recorded there.
    ids = clip.get(keys.CLIP_ACTOR_ID)[row] % ID_MODULUS
    hit = ((ids == int(actor_id) % ID_MODULUS) & clip.get(keys.CLIP_ACTOR_PRESENT)[row]).nonzero()
    return int(hit[0, 0]) if hit.numel() else None


def risk_slot(clip: TensorDictBase, annotation: ClipAnnotation, row: int) -> int | None:
    """The actor slot of the annotation's first risk actor at ``row``, None when it names none or the actor
    is not recorded there."""
    if not annotation.risk_actor_ids:
        return None
    return _slot_at(clip, row, annotation.risk_actor_ids[0])


def _decision_features(clip: TensorDictBase, row: int, frames: int) -> tuple[np.ndarray, np.ndarray]:
    # Features of the actors recorded at t_d (reading frames t_d - K + 1 .. t_d) and their slots.
    present = clip.get(keys.CLIP_ACTOR_PRESENT)[row]
    features = history_features(clip[: row + 1], LOCATOR_PERCEPTION, frames=frames)[row]  # [M, F]
    slots = present.nonzero().squeeze(1)
    return features[slots].numpy(), slots.numpy()


def recorded_decision_actor(clip: TensorDictBase, annotation: ClipAnnotation) -> int | None:
    """The slot of the decision actor the annotation records (``extra["decision_actor"]``) at t_d; None
    where it records none, or the actor is not recorded at t_d."""
    actor = annotation.extra.get("decision_actor")
    row = decision_index(clip, annotation)
    if actor is None or row is None:
        return None
    return _slot_at(clip, row, actor)


def records_decision_actors(clips: Sequence[LoadedClip]) -> bool:
    """Whether every look-alike clip of ``clips`` records its decision actor."""
    return all(
        "decision_actor" in annotation.extra
        for clip, annotation in clips
        if decision_index(clip, annotation) is not None
    )


def decision_actor(locator: DecisionActorLocator | None):
    """``(clip, annotation) -> slot``: the recorded decision actor, else ``locator``'s pick (if given)."""

    def locate(clip: TensorDictBase, annotation: ClipAnnotation) -> int | None:
        if "decision_actor" in annotation.extra or locator is None:
            return recorded_decision_actor(clip, annotation)
        return locator.locate(clip, annotation)

    return locate


@dataclass(frozen=True, eq=False)
class DecisionActorLocator:
    """The actor recorded at t_d that a fitted classifier rates highest (:meth:`fit`), in any branch.

    Args:
        estimator: a fitted scikit-learn classifier on :func:`history_features` at t_d.
        frames: K of those features (frames t_d − K + 1 .. t_d).
        parameters: what :meth:`fit` trained on.
    """

    estimator: object
    frames: int = HISTORY_FRAMES
    parameters: dict = field(default_factory=dict)

    def locate(self, clip: TensorDictBase, annotation: ClipAnnotation) -> int | None:
        """The decision actor's slot, from frames ≤ t_d only; None for a clip without t_d or actors at it."""
        row = decision_index(clip, annotation)
        if row is None:
            return None
        x, slots = _decision_features(clip, row, self.frames)
        if slots.size == 0:
            return None
        with one_sklearn_thread():
            probability = self.estimator.predict_proba(x)[:, 1]
        return int(slots[int(np.argmax(probability))])

    def agreement(self, clips: Sequence[LoadedClip]) -> dict:
        """On the risky look-alike clips of ``clips``: how many there are and the share whose located actor
        is the annotated risk actor (None without such clips)."""
        hits, total = 0, 0
        for clip, annotation in clips:
            row = decision_index(clip, annotation)
            if row is None or annotation.extra.get("branch") != RISKY:
                continue
            total += 1
            hits += self.locate(clip, annotation) == risk_slot(clip, annotation, row)
        return {"risky_clips": total, "agreement": hits / total if total else None}

    @classmethod
    def fit(
        cls,
        clips: Sequence[LoadedClip],
        *,
        split: str = "train",
        frames: int = HISTORY_FRAMES,
        random_state: int = 0,
        max_iter: int = 100,
    ) -> DecisionActorLocator:
        """Train on the risky look-alike clips of ``clips`` (all of ``split``): at t_d, every recorded actor
        is a sample and the annotated risk actor the positive.

        Raises:
            ImportError: scikit-learn is not installed.
            ValueError: a clip of another split, or no risky look-alike clip whose risk actor is recorded
                at t_d.
        """
        features, labels = [], []
        for clip, annotation in fitting_clips(clips, split):
            row = decision_index(clip, annotation)
            if row is None or annotation.extra.get("branch") != RISKY:
                continue
            target = risk_slot(clip, annotation, row)
            if target is None:
                continue
            x, slots = _decision_features(clip, row, frames)
            features.append(x)
            labels.append(slots == target)
        if not labels:
            raise ValueError(f"no risky look-alike clip in {split!r} to locate the decision actor from")
        x, y = np.concatenate(features), np.concatenate(labels)
        estimator = gradient_boosting(random_state, max_iter)
        estimator.set_params(min_samples_leaf=max(1, min(20, int(y.sum()) // 2)))
        with one_sklearn_thread():
            estimator.fit(x, y)
        parameters = {
            "trained_on": split,
            "risky_clips": len(labels),
            "samples": int(y.size),
            "frames": frames,
            "random_state": random_state,
        }
        return cls(estimator, frames=frames, parameters=parameters)


__all__ = [
    "LOCATOR_PERCEPTION",
    "RISKY",
    "DecisionActorLocator",
    "decision_actor",
    "decision_index",
    "recorded_decision_actor",
    "records_decision_actors",
    "risk_slot",
]
