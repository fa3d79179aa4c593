"""The decision-time analysis: AUROC and flag rates between look-alike branches per bin of t − t_d."""

import itertools
import json
import math
from dataclasses import dataclass

import pytest
import torch

from tests.evaluation.lookalike_clips import lookalike_clips, lookalike_dataset
from tests.evaluation.rule_clips import rule_dataset
from torchrl_riskworld import keys
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.decision_time import (
    PAIRED_TOLERANCE,
    Bins,
    ClipTrace,
    analyse,
    branch_weights,
    method_traces,
    paired_before,
    weighted_auroc,
)
from torchrl_riskworld.evaluation.decision_time import main as decision_time_main

BINS = Bins(-1.5, 1.5, 0.25)


@dataclass(frozen=True)
class LateralLookAhead:
    """Scores each actor by −|y| at t + ``frames``: it reads the logged future when ``frames`` > 0."""

    frames: int
    perception: str = "oracle"
    name: str = "look-ahead"

    def scores(self, clip, annotation=None):
        y = clip.get(keys.CLIP_ACTOR_XY)[..., 1].double()
        ahead = torch.arange(y.shape[0]).add(self.frames).clamp_max(y.shape[0] - 1)
        return -y[ahead].abs()

    def flags(self, clip, annotation=None):
        return self.scores(clip, annotation) > -2.0


@dataclass(frozen=True)
class Constant:
    perception: str = "oracle"
    name: str = "constant"

    def scores(self, clip, annotation=None):
        return torch.zeros(clip.get(keys.CLIP_ACTOR_PRESENT).shape, dtype=torch.float64)

    def flags(self, clip, annotation=None):
        return torch.ones(clip.get(keys.CLIP_ACTOR_PRESENT).shape, dtype=torch.bool)


@pytest.fixture(scope="module")
def clips():
    return lookalike_clips("test", 6, recorded=True)  # twins named in extra["pair"]


def _decision_slot(clip, annotation):
    # The hand-built clips' decision actor: the one that moves.
    return int(clip.get(keys.CLIP_ACTOR_VELOCITY)[..., 1].abs().sum(0).argmax())


def _auroc_by_bin(method, clips):
    out = analyse(method_traces(method, clips, _decision_slot), BINS, resamples=200)
    return out, [(row["start"], row["stop"], row["auroc"]) for row in out["bins"]]


def test_weighted_auroc_is_mann_whitney_under_weights():
    generator = torch.Generator().manual_seed(0)
    values = torch.randint(0, 4, (12,), generator=generator).double()  # many ties
    positive = torch.arange(12) % 3 == 0
    weights = torch.randint(0, 3, (5, 12), generator=generator).double()
    got = weighted_auroc(values, positive, weights)
    for r in range(5):
        wins = total = 0.0
        for i, j in itertools.product(range(12), range(12)):
            if positive[i] and not positive[j]:
                w = weights[r, i] * weights[r, j]
                wins += w * (1.0 if values[i] > values[j] else 0.5 if values[i] == values[j] else 0.0)
                total += w
        assert got[r].item() == pytest.approx(wins / total)
    only_positives = torch.ones(1, 12).masked_fill(~positive, 0.0)
    assert torch.isnan(weighted_auroc(values, positive, only_positives)).all()


def test_the_bootstrap_of_a_known_case():
    # Risky clip A scores 1, risky clip B 0, both negatives 0.5: a resample's AUROC is the share of its
    # risky draws that are A, so it is 0, 0.5 or 1 with probabilities 1/4, 1/2, 1/4.
    def one(branch, value):
        return ClipTrace(branch, "f", torch.tensor([-0.1]), torch.tensor([value]), torch.tensor([value >= 1]))

    traces = [one("risky", 1.0), one("risky", 0.0), one("negative", 0.5), one("negative", 0.5)]
    weights = branch_weights(traces, 4000, seed=0)
    assert weights[:, :2].sum(1).eq(2).all() and weights[:, 2:].sum(1).eq(2).all()  # resampled per branch
    values = torch.cat([t.values for t in traces]).double()
    resampled = weighted_auroc(values, torch.tensor([True, True, False, False]), weights)
    assert (resampled == 0.5).double().mean().item() == pytest.approx(0.5, abs=0.03)
    assert (resampled == 1.0).double().mean().item() == pytest.approx(0.25, abs=0.03)
    before = analyse(traces, BINS, resamples=4000)["before_decision"]
    assert before["auroc"] == {"value": 0.5, "low": 0.0, "high": 1.0} and before["chance_holds"] is True
    assert before["flag_rate_risky"] == {"value": 0.5, "low": 0.0, "high": 1.0}
    assert before["flag_rate_negative"] == {"value": 0.0, "low": 0.0, "high": 0.0}


def test_a_present_frame_scorer_separates_the_branches_only_after_the_decision(clips):
    out, rows = _auroc_by_bin(LateralLookAhead(frames=0), clips)
    for start, stop, auroc in rows:
        if stop <= 0:  # identical tracks: every pair a tie
            assert auroc == {"value": 0.5, "low": 0.5, "high": 0.5}
        elif start >= 0.25:
            assert auroc["value"] == 1.0 and auroc["low"] == 1.0
    assert out["before_decision"]["chance_holds"] is True
    assert out["clips"] == {"risky": 6, "negative": 6}
    # Every twin pair scores the same before t_d: the paired check of a method that reads only the past.
    assert out["before_decision"]["paired"] == {
        "pairs": 6,
        "compared": 6,
        "identical": 6,
        "frames_differ": 0,
        "max_difference": 0.0,
        "tolerance": PAIRED_TOLERANCE,
    }


def test_a_scorer_that_reads_the_future_separates_them_as_early_as_it_looks_ahead(clips):
    # It reads y half a second ahead: chance up to t_d - 0.5 s, full separation from t_d - 0.25 s, and
    # the pooled pre-decision check catches it.
    out, rows = _auroc_by_bin(LateralLookAhead(frames=10), clips)
    for start, stop, auroc in rows:
        if stop <= -0.5:
            assert auroc["value"] == 0.5
        elif start >= -0.25:
            assert auroc["value"] == 1.0
    before = out["before_decision"]
    assert before["auroc"]["low"] > 0.5 and before["chance_holds"] is False
    assert before["paired"]["pairs"] == 6 and before["paired"]["identical"] == 0
    assert before["paired"]["max_difference"] > 0


def test_a_constant_scorer_is_at_chance_everywhere(clips):
    out, rows = _auroc_by_bin(Constant(), clips)
    assert all(auroc["value"] == 0.5 for _, _, auroc in rows)
    assert all(
        row["flag_rate_risky"]["value"] == row["flag_rate_negative"]["value"] == 1.0 for row in out["bins"]
    )
    assert out["before_decision"]["chance_holds"] is True


def test_bins_of_time_to_the_decision():
    bins = Bins(-2.0, 3.0, 0.25)
    assert bins.count == 20 and bins.edges(0) == (-2.0, -1.75) and bins.edges(19) == (2.75, 3.0)
    seconds = torch.tensor([-2.5, -2.0, -0.05, 0.0, 2.95, 3.0], dtype=torch.float64)
    assert bins.of(seconds).tolist() == [-1, 0, 7, 8, 19, -1]
    with pytest.raises(ValueError):
        Bins(1.0, 0.0)


def test_the_command_writes_the_analysis_of_each_split(tmp_path, capsys):
    pytest.importorskip("sklearn.ensemble", reason="the decision actor's locator needs scikit-learn")
    data = lookalike_dataset(tmp_path / "data")
    out = tmp_path / "out"
    argv = ["--data", str(data), "--methods", "ttc", "--resamples", "50", "--out", str(out)]
    assert decision_time_main(argv) == 0
    table = capsys.readouterr().out
    assert "## test: telling the branches apart against t − t_d" in table and "| TTC rule |" in table
    report = json.loads((out / "decision_time.json").read_text())
    assert set(report["splits"]) == {"test"}
    test = report["splits"]["test"]
    assert test["decision_actor"]["risky_clips"] == 3
    assert test["methods"]["TTC rule"]["drift_or_correct"]["clips"] == {"risky": 3, "negative": 3}
    assert report["decision_actor_locator"]["trained_on"] == "train"


def test_command_errors_are_one_line_and_exit_2(tmp_path, capsys):
    not_lookalike = rule_dataset(tmp_path / "rules")
    for argv in (
        ["--data", str(tmp_path / "nowhere")],
        ["--data", str(not_lookalike)],  # no look-alike clip
        ["--data", str(not_lookalike), "--resamples", "0"],
    ):
        with pytest.raises(SystemExit) as exited:
            run_main(decision_time_main, argv, prog="decision_time")
        err = capsys.readouterr().err
        assert exited.value.code == 2 and err.startswith("decision_time: error: ") and err.count("\n") == 1, (
            err
        )


def test_twins_perceived_on_different_frames_before_t_d_are_not_compared():
    def one(branch, seconds, name, pair):
        seconds = torch.tensor(seconds, dtype=torch.float64)
        return ClipTrace(branch, "f", seconds, torch.zeros_like(seconds), seconds > 0, name, pair)

    traces = [one("risky", [-0.2, -0.1, 0.1], "a", "b"), one("negative", [-0.1, 0.1], "b", "a")]
    assert paired_before(traces, -2.0) == {
        "pairs": 1,
        "compared": 0,
        "identical": 0,
        "frames_differ": 1,
        "max_difference": None,
        "tolerance": 1e-5,
    }
    # Equal infinite scores (a reference's -inf outside its windows) agree; twins with no frame before t_d
    # are not compared.
    endless = [one("risky", [-0.1], "a", "b"), one("negative", [-0.1], "b", "a")]
    for trace in endless:
        trace.values[0] = -math.inf
    assert paired_before(endless, -2.0)["identical"] == 1
    assert paired_before(endless, -2.0)["max_difference"] == 0.0
    unseen = [one("risky", [0.1], "a", "b"), one("negative", [0.1], "b", "a")]
    assert paired_before(unseen, -2.0) | {"tolerance": None} == {
        "pairs": 1,
        "compared": 0,
        "identical": 0,
        "frames_differ": 0,
        "max_difference": None,
        "tolerance": None,
    }
    # Values within the tolerance count as the same (float sums over different slot counts), others do not.
    near = [one("risky", [-0.1], "a", "b"), one("negative", [-0.1], "b", "a")]
    near[1].values[0] = 3e-7
    assert (
        paired_before(near, -2.0)["identical"] == 1
        and paired_before(near, -2.0, tolerance=0.0)["identical"] == 0
    )
    # Frames before the analysed range, and an unpaired clip, do not count.
    assert paired_before(traces, -0.15)["identical"] == 1
    assert paired_before([one("risky", [-0.1], "c", None)], -2.0)["max_difference"] is None
