"""The counterfactual checks of a scene: is the scripted actor a cause, and the only one?

A :data:`Replay` reruns a scene unrendered with the ego's perception changed (the replays are
built in :mod:`~torchrl_riskworld.data.scenarios.episode`); these checks compare its ego with the
scene's own (factual) ego through the rules of :mod:`torchrl_riskworld.data.labels`, and reject
the scene (:class:`~torchrl_riskworld.data.scenarios.script.Rejected`) when the labels would be wrong.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torchrl_riskworld.data.labels import CausalThresholds, EgoTrack, materially_different
from torchrl_riskworld.data.scenarios.script import Rejected


@dataclass
class ReplayResult:
    """A replayed scene's ego, and what it hit (at ``hit_frame``; the replay stops there):
    descriptions of the scripted risk actors and of the others."""

    ego: EgoTrack
    hit_risk: list[str]
    hit_other: list[str]
    hit_frame: int | None = None


#: ``replay(hide_risk=False, perceive=None) -> ReplayResult``: ``hide_risk`` makes the scripted risk
#: actors ghosts for the ego (not perceived, not collided with); ``perceive`` is ``"risk"`` (the ego
#: perceives only the risk actors) or ``"nothing"``; None leaves the ego's perception as scripted.
Replay = Callable[..., ReplayResult]


def confirm_cause(factual: EgoTrack, replay: Replay, thresholds: CausalThresholds) -> EgoTrack:
    """The counterfactual ego with the scripted risk actors hidden; rejects the scene unless it differs
    materially."""
    counterfactual = replay(hide_risk=True).ego
    if not materially_different(factual, counterfactual, thresholds):
        raise Rejected("hiding the scripted risk actor does not change the ego's behaviour materially")
    return counterfactual


def confirm_no_other_cause(
    factual: EgoTrack,
    replay: Replay,
    thresholds: CausalThresholds,
    *,
    perceive: str,
    until: int,
    risk_may_be_hit: bool = False,
) -> None:
    """Rejects the scene if an actor other than the risk actors changed the ego's behaviour up to frame
    ``until``.

    The ego replays perceiving only the risk actors (``perceive="risk"``) or nothing: if it then hits
    another actor, or drives materially differently, one of the hidden actors was a cause the labels
    do not name. ``risk_may_be_hit``: a collision clip's ego hits its risk actor in every run.
    """
    result = replay(perceive=perceive)
    hits = result.hit_other + ([] if risk_may_be_hit else result.hit_risk)
    if hits and result.hit_frame <= until:
        raise Rejected(f"incomplete labels: an ego perceiving {perceive} hits {', '.join(hits)}")
    if materially_different(factual, result.ego, thresholds, until=until):
        raise Rejected(f"incomplete labels: an ego perceiving {perceive} drives materially differently")
