import json

import pytest
import torch

from torchrl_riskworld import keys
from torchrl_riskworld.checkpoint import model_from_checkpoint
from torchrl_riskworld.data.clip_dataset import ClipDataset
from torchrl_riskworld.evaluation import decision_space
from torchrl_riskworld.experiments.decision_space import (
    balanced_sample,
    collect_decision_states,
    decision_space_analysis,
)

pytest.importorskip("sklearn")


def test_balanced_sample_is_balanced_and_seeded():
    source = torch.arange(100) % 10 == 0  # 10 sources, 90 others
    index = balanced_sample(source, num_points=40, seed=3)
    assert len(index) == 20 and int(source[index].sum()) == 10 and len(set(index.tolist())) == 20
    assert torch.equal(index, balanced_sample(source, num_points=40, seed=3))
    assert not torch.equal(index, balanced_sample(source, num_points=40, seed=4))
    assert len(balanced_sample(source, num_points=8)) == 8


def test_separated_groups_have_a_high_silhouette_and_mixed_ones_do_not():
    g = torch.Generator().manual_seed(0)
    source = torch.arange(200) % 2 == 0
    separated = torch.randn(200, 16, generator=g) + 6.0 * source.unsqueeze(-1)
    collected = {
        "state": separated,
        "source": source,
        "score": torch.rand(200, generator=g),
        "type_index": torch.zeros(200, dtype=torch.int64),
    }
    out = decision_space_analysis(collected, num_points=120, perplexity=20)
    assert (out["points"], out["sources"], out["non_risk"]) == (120, 60, 60)
    assert out["available"] == {"sources": 100, "non_risk": 100}
    assert out["silhouette_tsne"] > 0.5 and out["silhouette_state"] > 0.5
    assert len(out["embedding"]) == 120 and len(out["embedding"][0]) == 2
    mixed = decision_space_analysis({**collected, "state": torch.randn(200, 16, generator=g)}, num_points=120)
    assert abs(mixed["silhouette_state"]) < 0.1
    with pytest.raises(ValueError, match="too few"):
        decision_space_analysis({**collected, "source": torch.zeros(200, dtype=torch.bool)})


@pytest.mark.slow
def test_states_of_a_trained_model_and_the_cli(rendered_dataset, trained_checkpoint, tmp_path, capsys):
    model, cfg, _ = model_from_checkpoint(trained_checkpoint)
    dataset = ClipDataset.from_config(rendered_dataset, cfg, split="test", progress=False)
    collected = collect_decision_states(model, dataset, batch_size=64)
    positives = sum(int((w.get(keys.TARGET_RISK) > 0.5).sum()) for w in dataset.iterate_windows(64))
    assert int(collected["source"].sum()) == positives > 0
    assert collected["state"].shape == (len(collected["source"]), cfg.belief_dim)
    assert int((~collected["source"]).sum()) <= dataset.num_frames  # at most one hard non-risk per window
    out = tmp_path / "space"
    assert (
        decision_space.main(
            [
                "--checkpoint",
                str(trained_checkpoint),
                "--data",
                str(rendered_dataset),
                "--points",
                "60",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    results = json.loads((out / "decision_space.json").read_text())
    assert (out / "decision_space.png").is_file() and results["points"] == 60
    assert -1.0 <= results["silhouette_tsne"] <= 1.0
    assert "silhouette" in capsys.readouterr().out
