"""The Range rows of a dataset card: how far a distance rule gets on each split.

RiskBench's difficulty target is that the nearest-actor rule stays well below perfect
(Range (10 m): All-F1 53.6 %, FA 15.2 % on RiskBench); every clip has distractors so that it
does. :func:`range_card` measures it on a dataset with the baselines' own code
(:func:`~torchrl_riskworld.evaluation.baselines.predict` on one split, then
:func:`~torchrl_riskworld.evaluation.baselines.score` against the dataset's metadata, as the
evaluation CLIs do: the metadata covers every clip, and only the split's scenarios are scored).

``python -m torchrl_riskworld.data.generate --stats DIR`` prints it under the data card; it is
the one place where ``data`` reaches into ``evaluation`` (a lazy import inside the CLI, see
docs/data.md).

Examples:
    >>> card = {"test": {"clips": 3, "range5": {"name": "Range (5m)", "f1": 0.4, "fa": 0.0,
    ...                                         "f1_per_type": {}}}}
    >>> print(format_range_card(card).splitlines()[2])
    | test | 3 | 40.0 | 0.0 |
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

from torchrl_riskworld.evaluation.baselines import BASELINES, predict, score

#: The distance rules of the card (keys of ``BASELINES``).
RANGE_METHODS = ("range5", "range10")
SPLITS = ("train", "val", "test")


def range_card(
    dataset_dir: str | os.PathLike,
    *,
    splits: Sequence[str] = SPLITS,
    methods: Sequence[str] = RANGE_METHODS,
) -> dict:
    """All-F1 and false-alarm rate of the Range rules on every split of a dataset.

    Args:
        dataset_dir: a generated or converted dataset (``clips/`` and RiskBench metadata).
        splits: the splits to score; a split without clips is left out of the result.
        methods: keys of :data:`~torchrl_riskworld.evaluation.baselines.BASELINES`.

    Returns:
        ``{split: {"clips": count, method: {"name", "f1", "fa", "f1_per_type"}}}``: ``f1`` pools
        the four types like RiskBench's "All" column; ``fa`` is the non-interactive false-alarm
        rate (None when the split has no non-interactive clip); rates are fractions in [0, 1].

    Raises:
        FileNotFoundError: no clips or no metadata file in ``dataset_dir``.
        KeyError: an unknown method.
    """
    card: dict = {}
    for split in splits:
        row: dict = {}
        for method in methods:
            baseline = BASELINES[method]
            predictions = predict(baseline, dataset_dir, split)
            clips = sum(len(scenarios) for scenarios in predictions.values())
            if not clips:
                break
            metrics = score(predictions, dataset_dir)
            row["clips"] = clips
            row[method] = {
                "name": baseline.name,
                "f1": metrics["all"]["f1"],
                "fa": metrics.get("non-interactive", {}).get("FA"),
                "f1_per_type": {t: m["f1"] for t, m in metrics.items() if t != "all"},
            }
        if row:
            card[split] = row
    return card


def _percent(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def format_range_card(card: Mapping[str, Mapping]) -> str:
    """A markdown table of :func:`range_card`: one row per split, F1 and FA [%] per method."""
    methods = [key for row in card.values() for key in row if key != "clips"]
    methods = list(dict.fromkeys(methods))
    names = {m: next(row[m]["name"] for row in card.values() if m in row) for m in methods}
    header = ["split", "clips"] + [f"{names[m]} {what}" for m in methods for what in ("F1", "FA")]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for split, row in card.items():
        cells = [split, str(row["clips"])]
        for method in methods:
            metrics = row.get(method, {})
            cells += [_percent(metrics.get("f1")), _percent(metrics.get("fa"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
