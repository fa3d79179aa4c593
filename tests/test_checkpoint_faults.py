"""Hostile and damaged checkpoints: refused on load, with the file and what is wrong on one line.

Non-finite weights are refused by every reader (``model_from_checkpoint``, ``RiskMonitor.from_checkpoint``,
training's ``--resume``), naming the tensor; an empty, foreign, truncated or malformed file is a
``CheckpointError`` (a ``ValueError``: exit status 2 at the command line); a stored config is checked
against the stored weights before its model is allocated.
"""

import math
import os
import re
import shutil
import zipfile

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, make_riskworld
from torchrl_riskworld.checkpoint import (
    CheckpointError,
    checkpoint_temperature,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
)
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.__main__ import main as evaluation_main
from torchrl_riskworld.experiments import train as training
from torchrl_riskworld.rl.transforms import RiskMonitor

POSTERIOR = "module.2.module.posterior.net.net.0.weight"  # a weight of the RSSM's posterior


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    path = tmp_path_factory.mktemp("good") / "good.pt"
    model = make_riskworld(RiskWorldConfig.tiny())
    return save_checkpoint(
        path,
        model=model,
        optimizer=torch.optim.AdamW(model.parameters()),
        config=RiskWorldConfig.tiny(),
        epoch=1,
        step=3,
        best_metric=0.5,
        threshold=0.4,
        data_hash="abc",
        extra={"args": {"features": "none"}},
    )


def _edited(good, tmp_path, edit, name="edited.pt"):
    """``good``'s payload, changed by ``edit(payload)`` and written with ``torch.save`` (no checks)."""
    payload = torch.load(good, weights_only=True)
    edit(payload)
    torch.save(payload, tmp_path / name)
    return tmp_path / name


# --- non-finite weights --------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_weights_are_refused_by_every_reader_naming_the_tensor(good, tmp_path, value):
    edited = _edited(good, tmp_path, lambda payload: payload["model"][POSTERIOR].view(-1)[3].fill_(value))
    match = rf"edited.pt: non-finite weights \(NaN or inf\) in {POSTERIOR}; refused"
    for read in (load_checkpoint, model_from_checkpoint, RiskMonitor.from_checkpoint):
        with pytest.raises(CheckpointError, match=match):
            read(edited)
    model_from_checkpoint(good)  # the unedited one loads


def test_non_finite_optimizer_state_is_refused_on_load(good, tmp_path):
    def poison(payload):
        state = next(iter(payload["optimizer"]["state"].values()), None)
        assert state is None  # AdamW before its first step: no moments yet; plant one
        payload["optimizer"]["state"][0] = {"exp_avg": torch.tensor([math.nan]), "step": torch.tensor(1.0)}

    with pytest.raises(
        CheckpointError, match=r"non-finite optimiser state \(NaN or inf\) in state.0.exp_avg"
    ):
        load_checkpoint(_edited(good, tmp_path, poison))


@pytest.mark.slow
def test_resume_from_non_finite_weights_names_the_tensor_not_the_data(
    trained_checkpoint, rendered_dataset, tmp_path, capsys
):
    out = tmp_path / "run"
    shutil.copytree(trained_checkpoint.parent, out)
    payload = torch.load(out / "last.pt", weights_only=True)
    payload["model"][POSTERIOR].fill_(math.nan)
    torch.save(payload, out / "last.pt")
    argv = [
        *("--data", str(rendered_dataset), "--out", str(out), "--preset", "tiny", "--steps-per-epoch", "3"),
        *("--batch-size", "4", "--epochs", "2", "--no-progress", "--logger", "", "--resume"),
    ]
    with pytest.raises(SystemExit) as exited:
        run_main(training.main, argv, prog="train")
    err = capsys.readouterr().err
    assert exited.value.code == 2 and err.count("\n") == 1
    assert err.startswith(f"train: error: {out / 'last.pt'}: non-finite weights (NaN or inf) in {POSTERIOR}")


# --- damaged, foreign and malformed files -----------------------------------------------------------------


def _bytes(content):
    def write(good, path):
        path.write_bytes(content(good) if callable(content) else content)

    return write


def _payload(edit):
    def write(good, path):
        payload = torch.load(good, weights_only=True)
        edit(payload)
        torch.save(payload, path)

    return write


def _legacy(good, path):
    torch.save(torch.load(good, weights_only=True), path, _use_new_zipfile_serialization=False)


def _deflated(good, path):
    # The same records, compressed: the sizes a compressed record declares are not bounded by the file.
    with zipfile.ZipFile(good) as source, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as target:
        for record in source.infolist():
            target.writestr(record.filename, source.read(record))


# A model of 2**24 hidden units: petabytes if it were allocated before the stored weights are compared.
HUGE = {"hidden_dim": 2**24, "belief_dim": 2**24, "num_heads": 2}

CASES = {
    "empty": (_bytes(b""), r"checkpoint is empty \(0 bytes\)"),
    "random": (_bytes(os.urandom(4096)), r"not a checkpoint \(not the zip archive torch.save writes"),
    "text": (_bytes(b"epoch: 3\n"), r"not a checkpoint \(not the zip archive torch.save writes"),
    "truncated": (_bytes(lambda good: good.read_bytes()[:2000]), r"checkpoint is truncated or damaged"),
    "legacy": (_legacy, r"checkpoint is in the legacy torch.save format"),
    "compressed": (_deflated, r"checkpoint record '.*' is compressed; refused"),
    "a list": (lambda good, path: torch.save([1, 2], path), r"not a RiskWorld checkpoint \(it stores a list"),
    "no fields": (
        _payload(lambda p: p.clear()),
        r"not a RiskWorld checkpoint \(missing fields: format, model",
    ),
    "no extra": (_payload(lambda p: p.pop("extra")), r"not a RiskWorld checkpoint \(missing fields: extra\)"),
    "extra=[1]": (_payload(lambda p: p.update(extra=[1])), r"field 'extra' is a list \(\[1\]\), not a dict"),
    "model='abc'": (
        _payload(lambda p: p.update(model="abc")),
        r"field 'model' is a str \('abc'\), not a state",
    ),
    "format='1'": (
        _payload(lambda p: p.update(format="1")),
        r"checkpoint format is a str \('1'\), not a number",
    ),
    "epoch=-1": (_payload(lambda p: p.update(epoch=-1)), r"field 'epoch' is an int \(-1\), not an int >= 0"),
    "temperature='abc'": (
        _payload(lambda p: p["extra"].update(temperature="abc")),
        r"extra\['temperature'\] is a str \('abc'\), not a finite number > 0",
    ),
    "temperature=nan": (
        _payload(lambda p: p["extra"].update(temperature=math.nan)),
        r"extra\['temperature'\] is a float \(nan\), not a finite number > 0",
    ),
    "temperature=10**400": (
        _payload(lambda p: p["extra"].update(temperature=10**400)),
        r"extra\['temperature'\] is an int \(1000000000000000000000000000000000000000\.\.\.\), not a finite",
    ),
    "threshold=10**400": (
        _payload(lambda p: p.update(threshold=10**400)),
        r"threshold η=1000000000000000000000000000000000000000\.\.\. is not a finite number in \[0, 1\]",
    ),
    "an int of 5000 digits": (
        _payload(lambda p: p["extra"].update(seed=10**5000)),
        r"holds pickled objects that are not tensors; refused \(UnpicklingError: Unsupported operand",
    ),
    "args=[]": (_payload(lambda p: p["extra"].update(args=[])), r"extra\['args'\] is a list"),
    "huge config": (
        _payload(lambda p: p["config"].update(HUGE)),
        r"the stored config does not fit the stored weights: it builds a model of \d{15,} values, "
        r"the weights hold \d+; ",
    ),
    "config='abc'": (_payload(lambda p: p.update(config="abc")), r"field 'config' is a str"),
    "config of strings": (
        _payload(lambda p: p["config"].update(hidden_dim="32")),
        r"invalid stored config \(RiskWorldConfig.hidden_dim must be a positive int, got '32'\)",
    ),
}

CONFIG_CASES = ("huge config", "config of strings")


@pytest.mark.parametrize("case", list(CASES))
def test_a_damaged_or_malformed_checkpoint_is_a_checkpoint_error_naming_the_file(good, tmp_path, case):
    write, match = CASES[case]
    path = tmp_path / "bad.pt"
    write(good, path)
    readers = [model_from_checkpoint, RiskMonitor.from_checkpoint]
    if case not in CONFIG_CASES:  # a config is read when a model is built; the rest when the file is loaded
        readers += [load_checkpoint, checkpoint_temperature]
    for read in readers:
        with pytest.raises(CheckpointError, match=rf"^{path}: .*{match}"):
            read(path)


@pytest.mark.parametrize("case", ["empty", "random", "no extra", "model='abc'", "huge config"])
def test_a_command_reports_a_bad_checkpoint_on_one_line_with_exit_status_2(good, tmp_path, case, capsys):
    write, match = CASES[case]
    path = tmp_path / "bad.pt"
    write(good, path)
    with pytest.raises(SystemExit) as exited:
        run_main(evaluation_main, ["--checkpoint", str(path), "--data", str(tmp_path)], prog="evaluation")
    err = capsys.readouterr().err
    assert exited.value.code == 2
    assert err.count("\n") == 1 and err.startswith(f"evaluation: error: {path}: ")
    assert re.search(match, err), err
