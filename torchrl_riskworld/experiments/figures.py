"""The analysis figures (PNG), one function per figure, drawn from ``analysis.json``'s content.

matplotlib (an optional dependency) is imported inside the functions, through its object-oriented
API only (no pyplot state, no backend switch). :func:`make_figures` draws them all into a directory.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

#: Labels of the Brier curves, in drawing order.
_BRIER_LABELS = {
    "rollout": "RiskWorld rollout",
    "persistence": "persistence of σ(R̂_{t+1})",
    "persistence_score": "persistence of σ(r_t)",
    "persistence_oracle": "persistence of R*_t (oracle)",
}
_STYLE = {"rollout": "-", "persistence": "--", "persistence_score": ":", "persistence_oracle": "-."}


def figure_class() -> type:
    """matplotlib's ``Figure``, imported here; without matplotlib, an ``ImportError`` saying how to install
    it."""
    try:
        from matplotlib.figure import Figure
    except ImportError as error:
        raise ImportError(
            "figures need matplotlib: pip install 'torchrl_riskworld[analysis]' (or pip install "
            "matplotlib); the analysis command lines draw none with --no-figures"
        ) from error
    return Figure


def new_figure(ncols: int, width: float = 4.2, height: float = 3.4):
    """A headless figure of ``ncols`` axes side by side, each ``width`` x ``height`` [in]: ``(figure,
    axes)``."""
    Figure = figure_class()
    figure = Figure(figsize=(width * ncols, height), layout="constrained")
    axes = figure.subplots(1, ncols, squeeze=False)[0]
    return figure, axes


def save_figure(figure, path: str | os.PathLike) -> Path:
    """Write ``figure`` to ``path`` (PNG, 120 dpi) atomically, creating its directory; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        figure.savefig(tmp, dpi=120)
        os.replace(tmp, path)  # a reader never sees half a PNG
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _nan(values):
    return [float("nan") if v is None else v for v in values]


def brier_figure(brier: Mapping, path: str | os.PathLike) -> Path:
    """Brier score per horizon [s] on risk-source objects (all windows | near the event; lower is better)
    and the reliability diagram of the rollout's curve."""
    subsets = [name for name in ("all", "near_event") if brier.get(name, {}).get("windows")] or ["all"]
    figure, axes = new_figure(len(subsets) + 1)
    horizon = brier["horizon_s"]
    for ax, name in zip(axes, subsets, strict=False):
        subset = brier.get(name, {})
        for method, label in _BRIER_LABELS.items():
            if method in subset:
                ax.plot(horizon, _nan(subset[method]), _STYLE[method], marker="o", markersize=3, label=label)
        title = "all windows" if name == "all" else "windows near the event"
        ax.set_title(f"{title} ({subset.get('windows', 0)})")
        ax.set_xlabel("horizon [s]")
        ax.set_ylabel("Brier score")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    ax = axes[-1]
    rel = brier.get("reliability")
    if rel is not None:
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, label="calibrated")
        ax.plot(_nan(rel["confidence"]), _nan(rel["frequency"]), marker="o", label="rollout")
        ax.legend(fontsize=7)
    ax.set_title("reliability of σ(R̂)")
    ax.set_xlabel("predicted σ(R̂_{t+k})")
    ax.set_ylabel("mean target R*_{t+k}")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    return save_figure(figure, path)


def separation_figure(separation: Mapping, path: str | os.PathLike) -> Path:
    """Mean score of the risk source and of the strongest non-risk actor against time to the critical
    frame."""
    types = list(separation) or ["(none)"]
    figure, axes = new_figure(len(types))
    for ax, scenario_type in zip(axes, types, strict=True):
        entry = separation.get(scenario_type)
        if entry is not None:
            offsets = entry["offsets_s"]
            for name, colour, label in (
                ("source", "tab:orange", "risk source"),
                ("distractor", "tab:cyan", "strongest non-risk"),
            ):
                curve = entry[name]
                ax.plot(offsets, _nan(curve["mean"]), color=colour, label=label)
                ax.fill_between(offsets, _nan(curve["low"]), _nan(curve["high"]), color=colour, alpha=0.25)
            ax.set_title(f"{scenario_type} ({entry['scenarios']} scenarios)")
        ax.set_xlabel("time to critical frame [s]")
        ax.set_ylabel("score σ(r_t)")
        ax.set_ylim(0.0, 1.0)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    return save_figure(figure, path)


def distance_figure(distance: Mapping, path: str | os.PathLike) -> Path:
    """Grouped bars: (a) recall and (b) false-positive rate per distance bin, one bar per method."""
    figure, axes = new_figure(2)
    methods = list(distance)
    labels = next(iter(distance.values()))["labels"] if methods else []
    width = 0.8 / max(1, len(methods))
    for ax, metric, title in ((axes[0], "recall", "(a) recall"), (axes[1], "fpr", "(b) false-positive rate")):
        for i, method in enumerate(methods):
            xs = [j + (i - (len(methods) - 1) / 2) * width for j in range(len(labels))]
            values = distance[method][metric]
            measured = [(x, 100 * v) for x, v in zip(xs, values, strict=True) if v is not None]
            ax.bar([x for x, _ in measured], [v for _, v in measured], width, label=method)
            for x, v in zip(xs, values, strict=True):
                if v is None:  # no pair of that kind in the bin: no bar, not a measured zero
                    ax.text(x, 0.0, "n/a", ha="center", va="bottom", fontsize=6, rotation=90)
        ax.set_xticks(range(len(labels)), labels)
        ax.set_xlabel("ego–object distance")
        ax.set_ylabel("%")
        ax.set_title(title)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=7)
    return save_figure(figure, path)


def threshold_figure(
    sweep: Mapping, path: str | os.PathLike, *, split: str = "val", reported: str | None = None
) -> Path:
    """F1 (All, interactive, collision, obstacle) and non-interactive FA against η on ``split``; η marked.

    Args:
        sweep: ``analysis["threshold_sweep"]`` (``{split: sweep, ..., "chosen": η}``).
        path: the PNG to write.
        split: the split whose curves are drawn solid (validation: where η is chosen).
        reported: another split drawn dotted (All-F1 and FA only), or None.
    """
    figure, axes = new_figure(1, width=5.2, height=3.6)
    ax = axes[0]
    curves = sweep[split]
    eta = sweep.get("chosen", curves["best"]["threshold"])
    x = curves["thresholds"]
    ax.plot(x, [100 * v for v in curves["all_f1"]], color="black", label=f"All F1 ({split})")
    for scenario_type in ("interactive", "collision", "obstacle"):
        ax.plot(x, [100 * v for v in curves["f1"][scenario_type]], label=f"{scenario_type} F1", alpha=0.8)
    ax.plot(x, [100 * v for v in curves["FA"]], color="tab:red", label=f"non-interactive FA ({split})")
    if reported is not None and reported in sweep:
        other = sweep[reported]
        ax.plot(x, [100 * v for v in other["all_f1"]], ":", color="black", label=f"All F1 ({reported})")
        ax.plot(x, [100 * v for v in other["FA"]], ":", color="tab:red", label=f"FA ({reported})")
    at = min(range(len(x)), key=lambda i: abs(x[i] - eta))
    ax.plot([eta], [100 * curves["all_f1"][at]], "*", color="black", markersize=12, label=f"η = {eta:.2f}")
    ax.axvline(eta, color="grey", lw=0.8)
    ax.set_xlabel("threshold η")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return save_figure(figure, path)


def make_figures(analysis: Mapping, directory: str | os.PathLike) -> dict[str, Path]:
    """Every figure of an ``analysis.json`` content into ``directory``: ``{name: path}``.

    Names: ``brier``, ``separation``, ``distance``, ``threshold`` (``NAME.png``).
    """
    directory = Path(directory)
    sweep = analysis["threshold_sweep"]
    val_split = analysis.get("val_split", "val")
    return {
        "brier": brier_figure(analysis["brier"], directory / "brier.png"),
        "separation": separation_figure(analysis["separation"], directory / "separation.png"),
        "distance": distance_figure(analysis["distance"], directory / "distance.png"),
        "threshold": threshold_figure(
            sweep, directory / "threshold.png", split=val_split, reported=analysis.get("split")
        ),
    }
