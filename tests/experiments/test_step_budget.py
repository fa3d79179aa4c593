"""--max-steps: a run's budget of optimiser steps, whatever epoch they fall in.

The epoch that reaches the budget is cut short and checkpointed like a full one; it counts as done, so a
resumed run never repeats it, finds nothing to do under the same budget, and under a larger one takes the
very steps a straight run with that budget takes (the windows are drawn in one sequence across epochs).
"""

import pytest

from torchrl_riskworld.checkpoint import load_checkpoint
from torchrl_riskworld.experiments import train as training
from torchrl_riskworld.testing import make_dummy_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_dummy_dataset(tmp_path_factory.mktemp("budget") / "data", num_frames=24)


def _train(data, out, *extra):
    argv = ["--data", str(data), "--out", str(out), "--preset", "tiny", "--batch-size", "4"]
    return training.main([*argv, "--steps-per-epoch", "3", "--no-progress", "--logger", "", *extra])


def _where(out):
    state = load_checkpoint(out / "last.pt")
    return state["epoch"], state["step"]


@pytest.mark.slow
def test_the_budget_cuts_the_last_epoch_and_resuming_goes_on_from_its_end(data, tmp_path, capsys):
    cut = tmp_path / "cut"
    _train(data, cut, "--epochs", "3", "--max-steps", "5")
    assert _where(cut) == (2, 5)  # 3 + 2 steps: the second epoch cut short, checkpointed, counted
    printed = capsys.readouterr().out
    assert "training budget: 3 epochs x 3 steps = 9 optimiser steps, capped at 5 by --max-steps" in printed
    assert "epoch 1/3: train loss" in printed
    assert "epoch 2/3 (cut at the step budget: 2 of 3 steps): train loss" in printed
    assert "epoch 3/3" not in printed

    before = (cut / "last.pt").read_bytes()
    _train(data, cut, "--epochs", "3", "--max-steps", "5", "--resume")  # the same budget: nothing left
    assert (cut / "last.pt").read_bytes() == before
    assert "5 taken, 0 to go" in capsys.readouterr().out

    _train(data, cut, "--epochs", "3", "--max-steps", "7", "--resume")  # 2 more: the third epoch, cut
    assert _where(cut) == (3, 7)
    straight = tmp_path / "straight"
    _train(data, straight, "--epochs", "3", "--max-steps", "7")  # 3 + 3 + 1
    assert _where(straight) == (3, 7)
    resumed, once = load_checkpoint(cut / "last.pt")["model"], load_checkpoint(straight / "last.pt")["model"]
    for name, value in once.items():  # the same 7 steps on the same windows
        assert (resumed[name] == value).all(), name


@pytest.mark.slow
def test_the_learning_rate_schedule_spans_the_budget(data, tmp_path):
    # cosine: lr / 10 at the budget's last step, not at the last step of the uncut epochs
    out = tmp_path / "cosine"
    _train(data, out, "--epochs", "2", "--max-steps", "4", "--lr", "1e-3", "--lr-schedule", "cosine")
    (group,) = load_checkpoint(out / "last.pt")["optimizer"]["param_groups"]
    assert group["lr"] == pytest.approx(1e-4)


def test_a_budget_above_the_epochs_changes_nothing_and_a_run_of_more_steps_prints_its_pace(
    data, tmp_path, capsys
):
    out = tmp_path / "long"
    _train(data, out, "--epochs", "1", "--steps-per-epoch", "12", "--max-steps", "100")
    assert _where(out) == (1, 12)
    printed = capsys.readouterr().out
    assert "training budget: 1 epoch x 12 steps = 12 optimiser steps\n" in printed
    assert (
        " s per step over steps 2-11: about " in printed
        and "for the 1 step left (validation not included)" in printed
    )


def test_a_budget_below_one_step_is_refused_before_the_data_is_read(tmp_path):
    with pytest.raises(ValueError, match="--max-steps must be >= 1, got 0"):
        _train(tmp_path / "no-data", tmp_path / "out", "--max-steps", "0")
