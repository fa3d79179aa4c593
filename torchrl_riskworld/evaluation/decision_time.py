"""How well a method tells a look-alike family's two branches apart, against the time to the decision t − t_d.

On a look-alike clip (docs/data.md, "Look-alike families") the risky and the negative branch are the same
scene up to the decision frame t_d. For each clip this module follows one actor, its decision actor
(recorded in the annotation; for older sets found from frames ≤ t_d in both branches alike by
:class:`~torchrl_riskworld.evaluation.decision_actor.DecisionActorLocator`), and reads a method's
per-frame value for it: ``method.scores`` where the method has them, else its ``flags`` (the interface
of Table 2's rows, ``baselines.build_methods``). Frames are binned by t − t_d; per bin it reports

- the AUROC of that value between the risky and the negative clips' frames (ties count ½): 0.5 is chance,
  1 a method that ranks every risky frame above every negative one;
- the flag rate per branch (the share of the bin's frames in which the method flags the actor);

each with a percentile interval from resampling whole clips, per branch (:func:`branch_weights`). Only
frames in which the method perceives the actor count (what RiskBench scores). Before t_d no method can do
better than chance, since nothing observable differs: :func:`analyse`'s ``before_decision`` pools the
frames of [start, 0) and says whether its interval holds 0.5. That is the check that the families'
branches are matched; after t_d the curve shows how soon each method tells them apart. A paired set's
twins (``extra["pair"]``: one scene's two branches, identical up to t_d) give a sharper one:
:func:`paired_before` counts the pairs whose values before t_d are identical (to float rounding), which
every method that reads only the past must give. CLI::

    python -m torchrl_riskworld.evaluation.decision_time --data DIR [--methods ttc probe history_probe future]
    python -m torchrl_riskworld.evaluation.decision_time --data DIR --results RUN  # stored predictions

``--results`` analyses the predictions an evaluation command wrote (``RUN/{split}/{method}/``, a trained
RiskWorld checkpoint's among them, with its scores; :mod:`~torchrl_riskworld.evaluation.stored_predictions`)
instead of fitting ``--methods``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from torchrl_riskworld.cli import refuse_existing, run_main
from torchrl_riskworld.evaluation.decision_time_args import DecisionTimeArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import torch
from torch import Tensor

from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_format import ClipAnnotation
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.data.perception import perceived
from torchrl_riskworld.evaluation.baselines import build_methods, reported_splits
from torchrl_riskworld.evaluation.clip_scoring import LoadedClip, split_loader
from torchrl_riskworld.evaluation.decision_actor import (
    RISKY,
    DecisionActorLocator,
    decision_actor,
    decision_index,
    records_decision_actors,
)
from torchrl_riskworld.evaluation.forecast_metrics import BOOTSTRAP_LEVEL, bootstrap_weights, clip_bootstrap
from torchrl_riskworld.evaluation.stored_predictions import stored_methods

#: Frames per second of the clips (``keys.CLIP_FRAME``: consecutive, 20 FPS).
FPS = 20
#: The family key of the pooled rows.
ALL_FAMILIES = "all"

#: ``(clip, annotation) -> actor slot or None``: which actor of a clip is followed.
Locate = Callable[[object, ClipAnnotation], "int | None"]


@dataclass(frozen=True)
class Bins:
    """Bins of t − t_d [s]: ``[start + k·width, start + (k + 1)·width)`` up to ``stop``."""

    start: float = -2.0
    stop: float = 3.0
    width: float = 0.25

    def __post_init__(self) -> None:
        if not self.width > 0 or not self.stop > self.start:
            raise ValueError(f"bins need width > 0 and stop > start, got {self}")

    @property
    def count(self) -> int:
        return math.ceil(round((self.stop - self.start) / self.width, 9))

    def edges(self, k: int) -> tuple[float, float]:
        return round(self.start + k * self.width, 6), round(
            min(self.stop, self.start + (k + 1) * self.width), 6
        )

    def of(self, seconds: Tensor) -> Tensor:
        """Each time's bin, −1 outside ``[start, stop)``. Shapes: [P] -> [P] int64."""
        index = torch.floor((seconds - self.start) / self.width + 1e-9).long()
        inside = (seconds >= self.start - 1e-9) & (seconds < self.stop - 1e-9)
        return torch.where(inside, index.clamp(0, self.count - 1), torch.full_like(index, -1))


@dataclass(frozen=True)
class ClipTrace:
    """One look-alike clip's followed actor under one method: the frames it is perceived in, in ``bins``.

    Attributes:
        branch: ``"risky"`` or ``"negative"``. family: ``extra["family"]``.
        seconds: t − t_d of each kept frame [s]. values: the method's score (or flag, 0/1) there.
        flags: its flag there.
        name: the clip's name. pair: its twin's (``extra["pair"]``), None in an unpaired set.
    """

    branch: str
    family: str
    seconds: Tensor
    values: Tensor
    flags: Tensor
    name: str = ""
    pair: str | None = None


def method_values(method, clip, annotation) -> tuple[Tensor, Tensor]:
    """``(values, flags)`` [T, M]: the method's scores (its flags as 0/1 where it has none) and flags."""
    flags = method.flags(clip, annotation).bool()
    scores = getattr(method, "scores", None)
    values = flags.double() if scores is None else scores(clip, annotation).double()
    if torch.isnan(values).any():
        raise ValueError(f"{method.name}: NaN scores on {annotation.name}")
    return values, flags


def trace(method, clip, annotation: ClipAnnotation, slot: int, fps: int = FPS) -> ClipTrace:
    """The frames of ``clip`` in which ``method`` perceives actor ``slot``, with its values there."""
    row = decision_index(clip, annotation)
    if row is None:
        raise ValueError(f"{annotation.name}: not a look-alike clip (no decision frame or branch)")
    values, flags = method_values(method, clip, annotation)
    # The frames the method scores the actor in: its listed pairs (stored predictions), or its perception.
    listed = getattr(method, "listed", None)
    seen = (listed(clip, annotation) if listed else perceived(clip, method.perception)[0])[:, slot]
    seconds = (torch.arange(seen.shape[0], dtype=torch.float64) - row) / fps
    return ClipTrace(
        annotation.extra["branch"],
        str(annotation.extra.get("family", "")),
        seconds[seen],
        values[:, slot][seen],
        flags[:, slot][seen],
        annotation.name,
        annotation.extra.get("pair"),
    )


def weighted_auroc(values: Tensor, positive: Tensor, weights: Tensor) -> Tensor:
    """AUROC of ``values`` for ``positive`` under per-row weights, one per weight row (ties count ½).

    A row's weight counts it that many times: with weights 1 it is the Mann–Whitney AUROC, with a
    bootstrap's clip counts the AUROC of that resample.

    Shapes:
        values: [P] float; positive: [P] bool; weights: [R, P]. Returns [R] float64, NaN where a row
        gives no weight to the positives or to the negatives.

    Examples:
        >>> v, pos = torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([False, False, True, True])
        >>> weighted_auroc(v, pos, torch.ones(1, 4)).tolist()
        [0.75]
        >>> weighted_auroc(torch.tensor([1.0, 1.0]), torch.tensor([True, False]), torch.ones(1, 2)).tolist()
        [0.5]
    """
    R, P = weights.shape
    if values.shape != (P,) or positive.shape != (P,):
        raise ValueError(
            f"values and positive must be [{P}], got {tuple(values.shape)}, {tuple(positive.shape)}"
        )
    _, group = torch.unique(values.double(), return_inverse=True)  # ascending tie groups
    G = int(group.max()) + 1 if P else 0
    weights = weights.double()
    index = group.expand(R, P)
    pos = torch.zeros(R, G, dtype=torch.float64).scatter_add_(1, index, weights * positive)
    neg = torch.zeros(R, G, dtype=torch.float64).scatter_add_(1, index, weights * ~positive)
    below = neg.cumsum(1) - neg  # negative weight strictly below each group
    wins = (pos * (below + neg / 2)).sum(1)
    total = pos.sum(1) * neg.sum(1)
    return torch.where(total > 0, wins / total.clamp_min(1e-300), torch.full_like(wins, math.nan))


def branch_weights(traces: Sequence[ClipTrace], resamples: int, seed: int) -> Tensor:
    """Bootstrap counts of every trace, resampled within its branch (risky and negative clips apart).

    Shapes:
        Returns [R, C] float64 for C traces; each branch's columns of a row sum to its clip count.
    """
    weights = torch.zeros(resamples, len(traces), dtype=torch.float64)
    for offset, branch_is_risky in enumerate((True, False)):
        columns = torch.tensor([i for i, t in enumerate(traces) if (t.branch == RISKY) == branch_is_risky])
        if columns.numel():
            weights[:, columns] = bootstrap_weights(columns.numel(), resamples, seed + offset)
    return weights


#: Values of twins that differ by at most this count as the same (float32 sums over a different number of
#: actor slots, the twins holding different actors after t_d, differed by less than 1e-6 on three sets).
PAIRED_TOLERANCE = 1e-5


def paired_before(traces: Sequence[ClipTrace], start: float, tolerance: float = PAIRED_TOLERANCE) -> dict:
    """How many twin pairs (both traces among ``traces``) hold the same values, to ``tolerance``, on the
    same frames of ``[start, 0)`` s before t_d, and the largest difference found.

    Returns:
        ``{"pairs", "compared", "identical", "frames_differ", "max_difference", "tolerance"}``: the twin
        pairs; those perceived on the same frames there, at least one (compared); of those, the ones whose
        values agree; the pairs perceived on different frames; the largest difference over the compared pairs
        (None without one; equal infinite scores agree).

    Examples:
        >>> a = ClipTrace("risky", "f", torch.tensor([-0.1, 0.1]), torch.tensor([0.2, 0.9]),
        ...               torch.tensor([False, True]), "a", "b")
        >>> b = ClipTrace("negative", "f", torch.tensor([-0.1, 0.1]), torch.tensor([0.2, 0.1]),
        ...               torch.tensor([False, False]), "b", "a")
        >>> found = paired_before([a, b], -2.0)
        >>> found["pairs"], found["compared"], found["identical"], found["max_difference"]
        (1, 1, 1, 0.0)
    """
    by_name = {t.name: t for t in traces}
    pairs = compared = identical = frames_differ = 0
    largest = None
    for t in traces:
        twin = by_name.get(t.pair) if t.pair else None
        if twin is None or t.branch != RISKY or twin.branch == RISKY:
            continue
        pairs += 1
        kept = [(x.seconds >= start - 1e-9) & (x.seconds < -1e-9) for x in (t, twin)]
        (s, v), (s2, v2) = ((x.seconds[k], x.values[k]) for x, k in zip((t, twin), kept, strict=True))
        if s.shape != s2.shape or not torch.equal(s, s2):
            frames_differ += 1
            continue
        if not s.numel():  # neither perceived before t_d: nothing to compare
            continue
        gap = float(torch.where(v == v2, 0.0, (v - v2).abs()).max())  # equal infinities agree
        compared += 1
        identical += gap <= tolerance
        largest = gap if largest is None else max(largest, gap)
    return {
        "pairs": pairs,
        "compared": compared,
        "identical": identical,
        "frames_differ": frames_differ,
        "max_difference": largest,
        "tolerance": tolerance,
    }


def _defined(x: float) -> float | None:
    return None if math.isnan(x) else x


def _cell(point: float, resampled: Tensor, level: float) -> dict:
    # {"value", "low", "high"} of a statistic and its resamples' percentile interval (None where undefined).
    kept = resampled[~torch.isnan(resampled)]
    if math.isnan(point) or kept.numel() == 0:
        return {"value": _defined(point), "low": None, "high": None}
    alpha = (1 - level) / 2
    low, high = torch.quantile(kept, torch.tensor([alpha, 1 - alpha], dtype=torch.float64)).tolist()
    return {"value": point, "low": low, "high": high}


def _group(traces: Sequence[ClipTrace], chosen: Tensor, weights: Tensor, level: float) -> dict:
    # AUROC and flag rates of the frames `chosen` (a mask over the traces' concatenated frames).
    clip = torch.cat([torch.full((t.seconds.numel(),), i, dtype=torch.long) for i, t in enumerate(traces)])
    values = torch.cat([t.values for t in traces])
    flags = torch.cat([t.flags for t in traces]).double()
    risky = torch.tensor([t.branch == RISKY for t in traces], dtype=torch.bool)
    clip, values, flags = clip[chosen], values[chosen], flags[chosen]
    positive = risky[clip]
    frame_weights = torch.cat((torch.ones(1, len(traces), dtype=torch.float64), weights))[:, clip]
    auroc = weighted_auroc(values, positive, frame_weights)
    out = {"auroc": _cell(float(auroc[0]), auroc[1:], level)}
    for name, is_risky in (("risky", True), ("negative", False)):
        rows = positive == is_risky
        rate = clip_bootstrap(flags[rows].unsqueeze(1), clip[rows], weights, level=level)
        out[f"flag_rate_{name}"] = {
            field: _defined(float(rate[field][0])) for field in ("value", "low", "high")
        }
        out[f"frames_{name}"] = int(rows.sum())
        out[f"clips_{name}"] = int(torch.unique(clip[rows]).numel())
    return out


def analyse(
    traces: Sequence[ClipTrace],
    bins: Bins = Bins(),
    *,
    resamples: int = 1000,
    seed: int = 0,
    level: float = BOOTSTRAP_LEVEL,
) -> dict:
    """Per bin of t − t_d, and over ``[bins.start, 0)``: the AUROC between branches and the flag rates.

    Returns:
        ``{"bins": [{"start", "stop", "auroc", "flag_rate_risky", "flag_rate_negative", "frames_*",
        "clips_*"}],
        "before_decision": the same over [start, 0) with ``"chance_holds"`` (its interval holds 0.5; None
        without one) and ``"paired"`` (:func:`paired_before`), "clips": {"risky", "negative"}}``; each
        statistic ``{"value", "low", "high"}``.
    """
    weights = branch_weights(traces, resamples, seed)
    seconds = torch.cat([t.seconds for t in traces]) if traces else torch.zeros(0, dtype=torch.float64)
    which = bins.of(seconds)
    rows = []
    for k in range(bins.count):
        start, stop = bins.edges(k)
        rows.append({"start": start, "stop": stop, **_group(traces, which == k, weights, level)})
    before = _group(traces, (which >= 0) & (seconds < -1e-9), weights, level)
    auroc = before["auroc"]
    before["chance_holds"] = None if auroc["low"] is None else auroc["low"] <= 0.5 <= auroc["high"]
    before.update(start=bins.start, stop=0.0, paired=paired_before(traces, bins.start))
    return {
        "bins": rows,
        "before_decision": before,
        "clips": {
            "risky": sum(t.branch == RISKY for t in traces),
            "negative": sum(t.branch != RISKY for t in traces),
        },
    }


def method_traces(method, clips: Sequence[LoadedClip], locate: Locate) -> list[ClipTrace]:
    """:func:`trace` of the located actor of every look-alike clip of ``clips`` (others, and clips where
    nothing is located, are left out)."""
    out = []
    for clip, annotation in clips:
        if decision_index(clip, annotation) is None:
            continue
        slot = locate(clip, annotation)
        if slot is not None:
            out.append(trace(method, clip, annotation, slot))
    return out


def by_family(traces: Sequence[ClipTrace], bins: Bins, **kwargs) -> dict:
    """:func:`analyse` of every family's traces, and of all of them (:data:`ALL_FAMILIES`)."""
    families = sorted({t.family for t in traces})
    groups = {family: [t for t in traces if t.family == family] for family in families}
    if len(families) != 1:
        groups[ALL_FAMILIES] = list(traces)
    return {family: analyse(group, bins, **kwargs) for family, group in groups.items()}


def decision_time(
    methods: dict,
    clips: Sequence[LoadedClip],
    locator: DecisionActorLocator | None,
    bins: Bins = Bins(),
    **kwargs,
) -> dict:
    """``{method label: {family: analyse(...)}, "decision_actor": agreement}`` on one split's clips.

    ``locator``: None when every clip records its decision actor (the agreement is then the record's).
    """
    locate = decision_actor(locator)
    results = {
        method.name: by_family(method_traces(method, clips, locate), bins, **kwargs)
        for method in methods.values()
    }
    if locator is None:
        risky = sum(a.extra.get("branch") == RISKY for c, a in clips if decision_index(c, a) is not None)
        return {
            "methods": results,
            "decision_actor": {"risky_clips": risky, "agreement": None, "recorded": True},
        }
    return {"methods": results, "decision_actor": locator.agreement(clips)}


def _percent(cell: dict) -> str:
    if cell["value"] is None:
        return "-"
    if cell["low"] is None:
        return f"{100 * cell['value']:.0f}"
    return f"{100 * cell['value']:.0f} [{100 * cell['low']:.0f}, {100 * cell['high']:.0f}]"


def _paired(paired: dict | None) -> str:
    if not paired or not paired["pairs"]:
        return "-"
    text = f"{paired['identical']} / {paired['compared']}"
    if paired["max_difference"] is not None:
        text += f" (max |Δ| {paired['max_difference']:.3g})"
    if paired["frames_differ"]:
        text += f"; {paired['frames_differ']} perceived on other frames"
    return text


def decision_time_table(split: str, results: dict) -> str:
    """Markdown tables of one split's :func:`decision_time`: per method and family, the pre-t_d check, then
    AUROC and flag rates per bin [%]."""
    agreement = results["decision_actor"]
    share = "-" if agreement["agreement"] is None else f"{100 * agreement['agreement']:.0f} %"
    found = (
        "Decision actor as the annotation records it."
        if agreement.get("recorded")
        else f"Decision actor located from frames ≤ t_d; it is the annotated risk actor in {share} of "
        f"{agreement['risky_clips']} risky clips."
    )
    lines = [
        f"## {split}: telling the branches apart against t − t_d",
        "",
        found,
        "",
        "| method | family | clips (risky / negative) | AUROC before t_d [%] | chance holds "
        "| pairs identical before t_d |",
        "|---|---|---|---|---|---|",
    ]
    for label, families in results["methods"].items():
        for family, out in families.items():
            before = out["before_decision"]
            lines.append(
                f"| {label} | {family} | {out['clips']['risky']} / {out['clips']['negative']} | "
                f"{_percent(before['auroc'])} | {before['chance_holds']} | {_paired(before.get('paired'))} |"
            )
    for label, families in results["methods"].items():
        for family, out in families.items():
            lines += [
                "",
                f"### {label}, {family}",
                "",
                "| t − t_d [s] | AUROC [%] | flag rate, risky [%] | flag rate, negative [%] "
                "| frames (r / n) |",
                "|---|---|---|---|---|",
            ]
            for row in out["bins"]:
                lines.append(
                    f"| [{row['start']:+.2f}, {row['stop']:+.2f}) | {_percent(row['auroc'])} | "
                    f"{_percent(row['flag_rate_risky'])} | {_percent(row['flag_rate_negative'])} | "
                    f"{row['frames_risky']} / {row['frames_negative']} |"
                )
    return "\n".join(lines)


@one_writer()
def run_decision_time(args: DecisionTimeArgs) -> dict:
    """Fit the methods (train / val; or read ``results``' stored predictions) and, for clips that do not
    record their decision actor, the locator (train); analyse each reported split, print the tables and
    write ``out/decision_time.json``; returns ``{"splits": {split: results}}``.

    Raises:
        FileExistsError: ``out`` holds results and not ``force``. ValueError: no clip in the splits, or no
        look-alike clip in them. FileNotFoundError: ``results`` holds no predictions for a split.
    """
    refuse_existing(args.out, force=args.force)
    clips = split_loader(args.data)
    splits = reported_splits(clips, args.split)
    if not splits:
        raise ValueError(f"{args.data}: no clip in the splits {list(args.split)}")
    if not any(decision_index(c, a) is not None for split in splits for c, a in clips(split)):
        raise ValueError(f"{args.data}: no look-alike clip (extra['decision_frame']) in the splits {splits}")
    bins = Bins(args.start, args.stop, args.bin_width)
    # The locator (trained on train) is needed only where a reported clip does not record its actor.
    reported = [clip for split in splits for clip in clips(split)]
    locator = None if records_decision_actors(reported) else DecisionActorLocator.fit(clips("train"))
    if args.results is None:
        fitted = build_methods(args.methods, args.data, perception=args.perception, clips=clips)
    results = {
        split: decision_time(
            fitted if args.results is None else stored_methods(args.results, split),
            clips(split),
            locator,
            bins,
            resamples=args.resamples,
            seed=args.seed,
        )
        for split in splits
    }
    for split, out in results.items():
        print(decision_time_table(split, out))
        print()
    report = {"splits": results, "decision_actor_locator": None if locator is None else locator.parameters}
    if args.out is not None:
        write_json_atomic(args.out / "decision_time.json", report)
    return report


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_decision_time(parse_args(argv))
    return 0


__all__ = [
    "ALL_FAMILIES",
    "PAIRED_TOLERANCE",
    "Bins",
    "ClipTrace",
    "DecisionTimeArgs",
    "analyse",
    "branch_weights",
    "by_family",
    "decision_time",
    "decision_time_table",
    "main",
    "method_traces",
    "method_values",
    "paired_before",
    "run_decision_time",
    "trace",
    "weighted_auroc",
]


if __name__ == "__main__":
    sys.exit(run_main(main))
