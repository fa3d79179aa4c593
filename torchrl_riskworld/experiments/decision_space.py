"""The decision space: t-SNE of the pooled future states of risk sources and hard non-risk objects.

    python -m torchrl_riskworld.experiments.decision_space --checkpoint runs/tiny/best.pt --data DIR --out DIR

t-SNE of the pooled future states mean_k h_k of risk sources and of each window's hard non-risk object,
with silhouette scores (Figure 4b); scikit-learn is an optional dependency. Writes
``OUT/decision_space.json`` and ``OUT/decision_space.png``; details: ``docs/analysis_views.md``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

from torchrl_riskworld.cli import refuse_existing, run_main
from torchrl_riskworld.experiments.decision_space_args import NUM_POINTS, DecisionSpaceArgs, parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

import torch
from torch import Tensor

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint, resolve_features
from torchrl_riskworld.data.atomic import write_json_atomic
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.data.lock import one_writer
from torchrl_riskworld.evaluation.predict import model_outputs
from torchrl_riskworld.experiments.figures import new_figure, save_figure


def _sklearn():
    try:
        import sklearn  # noqa: F401
    except ImportError as error:
        raise ImportError(
            "the decision-space analysis needs scikit-learn: pip install 'torchrl_riskworld[analysis]' "
            "(or pip install scikit-learn)"
        ) from error


def collect_decision_states(
    model: torch.nn.Module, dataset: ClipDataset, batch_size: int = 256
) -> dict[str, Tensor]:
    """Pooled future states of every risk source and of the hardest non-risk candidate of every window.

    Args:
        model: a RiskWorld model writing ``("rssm", "belief")`` (any rollout variant).
        dataset: the split.
        batch_size: windows per forward.

    Returns:
        ``{"state": [R, D_h], "source": [R] bool, "score": [R], "type_index": [R] int64}``: one row per
        risk source (``source`` True) and one per window with a non-risk candidate (False).
    """
    most = max([len(a.risk_actor_ids) for a in dataset.annotations] + [1])
    risk_ids = torch.full((len(dataset.annotations), most), -1, dtype=torch.int64)  # [C, A], -1 = none
    for c, annotation in enumerate(dataset.annotations):
        risk_ids[c, : len(annotation.risk_actor_ids)] = torch.tensor(
            annotation.risk_actor_ids, dtype=torch.int64
        )
    rows: dict[str, list[Tensor]] = {"state": [], "source": [], "score": [], "type_index": []}
    for window, result in model_outputs(model, dataset, batch_size):
        pooled = result.get(keys.BELIEF).float().mean(-2)  # [B, N, D_h]
        score = torch.sigmoid(result.get(keys.RISK_LOGIT).float())  # [B, N]
        mask, ids = window.get(keys.OBJECT_MASK), window.get(keys.OBJECT_ID)  # [B, N]
        clip = window.get(keys.WINDOW_CLIP)  # [B]
        clip_risk = risk_ids[clip].unsqueeze(1)  # [B, 1, A]
        annotated = ((ids.unsqueeze(-1) == clip_risk) & (clip_risk >= 0)).any(
            -1
        )  # [B, N], any annotated risk actor
        source = mask & (window.get(keys.TARGET_RISK) > 0.5)  # [B, N]
        negative = mask & ~annotated  # [B, N]
        hardest = score.masked_fill(~negative, -1.0).argmax(-1)  # [B]
        has_negative = negative.any(-1)  # [B]
        b, n = source.nonzero(as_tuple=True)
        hb = has_negative.nonzero(as_tuple=True)[0]
        hn = hardest[hb]
        kind = window.get(keys.SCENARIO_TYPE)  # [B]
        rows["state"] += [pooled[b, n], pooled[hb, hn]]
        rows["source"] += [torch.ones(len(b), dtype=torch.bool), torch.zeros(len(hb), dtype=torch.bool)]
        rows["score"] += [score[b, n], score[hb, hn]]
        rows["type_index"] += [kind[b], kind[hb]]
    if not rows["state"]:
        return {
            "state": torch.zeros(0, 0),
            "source": torch.zeros(0, dtype=torch.bool),
            "score": torch.zeros(0),
            "type_index": torch.zeros(0, dtype=torch.int64),
        }
    return {name: torch.cat(parts) for name, parts in rows.items()}


def balanced_sample(source: Tensor, num_points: int = NUM_POINTS, seed: int = 0) -> Tensor:
    """Indices of ``num_points // 2`` random sources and as many random non-sources (fewer if either is
    short).

    Shapes:
        source: [R] bool. Returns [2 m] int64, m = min(num_points // 2, #sources, #non-sources).

    Examples:
        >>> index = balanced_sample(torch.tensor([True, False, False, True, False]), num_points=10)
        >>> sorted(index.tolist())[:2], len(index)  # both sources, and two of the three others
        ([0, 1], 4)
    """
    generator = torch.Generator().manual_seed(seed)
    positives, negatives = source.nonzero().squeeze(-1), (~source).nonzero().squeeze(-1)
    m = min(num_points // 2, len(positives), len(negatives))
    take = [group[torch.randperm(len(group), generator=generator)[:m]] for group in (positives, negatives)]
    return torch.cat(take)


def embed(states: Tensor, *, seed: int = 0, perplexity: float = 30.0) -> Tensor:
    """A 2-D t-SNE embedding (scikit-learn, PCA initialisation) of ``states``.

    The perplexity is lowered to (R − 1) / 3 for small R (t-SNE needs perplexity < R).

    Shapes:
        states: [R, D]. Returns [R, 2].
    """
    _sklearn()
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits  # a scikit-learn dependency

    R = states.shape[0]
    if R < 4:
        raise ValueError(f"t-SNE needs at least 4 points, got {R}")
    perplexity = min(perplexity, (R - 1) / 3)
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed)
    # One thread: torch and scikit-learn each load an OpenMP runtime, and their threads spinning against
    # each other cost ~5x the CPU time (1,500 points: 38 s instead of 7 s on 2 cores).
    with threadpool_limits(limits=1):
        embedding = tsne.fit_transform(states.double().numpy())
    return torch.from_numpy(embedding).float()


def silhouette(points: Tensor, labels: Tensor) -> float:
    """The silhouette score (Euclidean) of two or more labelled groups of points, in [−1, 1].

    Shapes:
        points: [R, D]; labels: [R]. Returns a float.

    Examples:
        >>> round(silhouette(torch.tensor([[0.0], [0.1], [10.0], [10.1]]), torch.tensor([0, 0, 1, 1])), 2)
        0.99
    """
    _sklearn()
    from sklearn.metrics import silhouette_score

    return float(silhouette_score(points.double().numpy(), labels.long().numpy()))


def decision_space_analysis(
    collected: Mapping[str, Tensor], *, num_points: int = NUM_POINTS, seed: int = 0, perplexity: float = 30.0
) -> dict:
    """Sample, embed and score :func:`collect_decision_states`' output.

    Returns:
        ``{"points", "sources", "non_risk", "available": {"sources", "non_risk"}, "silhouette_tsne",
        "silhouette_state", "embedding": [[x, y], ...], "source": [bool], "score": [float],
        "type_index": [int], "perplexity", "seed"}``.
    """
    source = collected["source"]
    index = balanced_sample(source, num_points, seed)
    if len(index) < 4:
        raise ValueError(
            f"too few points for a decision-space analysis: {int(source.sum())} sources and "
            f"{int((~source).sum())} non-risk candidates (need >= 2 of each)"
        )
    states, labels = collected["state"][index], source[index]
    embedding = embed(states, seed=seed, perplexity=perplexity)
    return {
        "points": len(index),
        "sources": int(labels.sum()),
        "non_risk": int((~labels).sum()),
        "available": {"sources": int(source.sum()), "non_risk": int((~source).sum())},
        "silhouette_tsne": silhouette(embedding, labels),
        "silhouette_state": silhouette(states, labels),
        "perplexity": min(perplexity, (len(index) - 1) / 3),
        "seed": seed,
        "embedding": embedding.tolist(),
        "source": labels.tolist(),
        "score": collected["score"][index].tolist(),
        "type_index": collected["type_index"][index].tolist(),
    }


def decision_space_figure(analysis: Mapping, path: str | os.PathLike) -> Path:
    """The t-SNE scatter: risk sources (orange) and hard non-risk objects (cyan), the silhouette in the
    title."""

    figure, axes = new_figure(1, width=4.4, height=4.2)
    ax = axes[0]
    points = torch.tensor(analysis["embedding"])
    source = torch.tensor(analysis["source"], dtype=torch.bool)
    for rows, colour, label in (
        (~source, "tab:cyan", "hard non-risk"),
        (source, "tab:orange", "risk source"),
    ):
        ax.scatter(
            points[rows, 0],
            points[rows, 1],
            s=6,
            color=colour,
            alpha=0.7,
            label=f"{label} ({int(rows.sum())})",
        )
    ax.set_title(f"decision space (t-SNE), silhouette {analysis['silhouette_tsne']:.3f}", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=7, markerscale=2)
    return save_figure(figure, path)


def decision_space(
    checkpoint: str | os.PathLike,
    data: str | os.PathLike,
    *,
    split: str = "test",
    num_points: int = NUM_POINTS,
    seed: int = 0,
    perplexity: float = 30.0,
    out: str | os.PathLike | None = None,
    batch_size: int = 256,
    features: str | None = "auto",
    figures: bool = True,
    progress: bool = False,
) -> dict:
    """:func:`decision_space_analysis` of a checkpoint on ``split``; writes the JSON and the figure under
    ``out``."""
    model, cfg, _ = model_from_checkpoint(checkpoint)
    dataset = ClipDataset.from_config(
        data, cfg, split=split, features=resolve_features(checkpoint, cfg, features), progress=progress
    )
    collected = collect_decision_states(model, dataset, batch_size)
    del dataset
    results = {
        "checkpoint": str(checkpoint),
        "data": str(data),
        "split": split,
        **decision_space_analysis(collected, num_points=num_points, seed=seed, perplexity=perplexity),
    }
    if out is not None:
        out = Path(out)
        if figures:
            results["figure"] = decision_space_figure(results, out / "decision_space.png").name
        write_json_atomic(out / "decision_space.json", results)
    return results


@one_writer()
def run_decision_space(args: DecisionSpaceArgs) -> dict:
    """:func:`decision_space` as ``args`` say, its silhouettes printed; returns its results.

    Raises:
        FileNotFoundError: no such checkpoint. ValueError: ``points`` below 4, ``batch_size`` below 1 or
            ``perplexity`` not > 0. FileExistsError: ``out`` holds results and not ``force``.
    """
    args.check_checkpoint()
    if args.points < 4 or args.batch_size < 1 or args.perplexity <= 0:
        raise ValueError("--points must be >= 4, --batch-size >= 1 and --perplexity > 0")
    refuse_existing(args.out, force=args.force)
    results = decision_space(
        args.checkpoint,
        args.data,
        split=args.split,
        num_points=args.points,
        seed=args.seed,
        perplexity=args.perplexity,
        out=args.out,
        batch_size=args.batch_size,
        features=args.feature_tag(),
        figures=args.figures,
        progress=args.progress,
    )
    print(
        f"{results['points']} points ({results['sources']} risk sources of "
        f"{results['available']['sources']}, {results['non_risk']} hard non-risk of "
        f"{results['available']['non_risk']}) on {args.split}: "
        f"silhouette {results['silhouette_tsne']:.3f} on the t-SNE embedding, "
        f"{results['silhouette_state']:.3f} on the pooled states"
    )
    if args.out is not None:
        print(f"decision space: {Path(args.out) / 'decision_space.json'}")
    return results


def main(argv: list[str] | None = None) -> int:
    """The command line: its ``Args`` parsed and run; returns 0 (a user error raises: ``cli.run_main``)."""
    run_decision_space(parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
