import json

import pytest
import torch

from torchrl_riskworld import RiskWorldConfig, keys, make_riskworld
from torchrl_riskworld.checkpoint import CheckpointError, dataset_hash, load_checkpoint, save_checkpoint
from torchrl_riskworld.cli import run_main
from torchrl_riskworld.evaluation.__main__ import main
from torchrl_riskworld.testing import make_dummy_dataset


@pytest.fixture
def checkpoint(tmp_path):
    data = make_dummy_dataset(tmp_path / "data", num_frames=24)
    cfg = RiskWorldConfig.tiny(use_world_features=False)
    torch.manual_seed(0)
    path = save_checkpoint(
        tmp_path / "ckpt.pt",
        model=make_riskworld(cfg),
        optimizer=None,
        config=cfg,
        epoch=0,
        step=0,
        best_metric=None,
        threshold=0.5,
        data_hash=dataset_hash(data),
        extra={"args": {"features": "none"}},
    )
    return path, data


def test_cli_writes_predictions_metrics_and_table(checkpoint, tmp_path, capsys):
    path, data = checkpoint
    out = tmp_path / "out"
    # test_novel has no clip in this dataset: it is skipped.
    assert (
        main(["--checkpoint", str(path), "--data", str(data), "--out", str(out), "--baselines", "range10"])
        == 0
    )
    table = capsys.readouterr().out
    assert "### test\n" in table and "test_novel" not in table
    assert "| RiskWorld |" in table and "| Range (10m) |" in table
    metrics = json.loads((out / "metrics.json").read_text())["splits"]
    assert list(metrics) == ["test"] and set(metrics["test"]) == {"RiskWorld", "Range (10m)"}
    assert json.loads((out / "test" / "metrics.json").read_text()) == metrics["test"]
    assert (
        set(keys.SCENARIO_TYPES) <= set(metrics["test"]["RiskWorld"])
        and "f1" in metrics["test"]["RiskWorld"]["all"]
    )
    for scenario_type in keys.SCENARIO_TYPES:
        predictions = json.loads((out / "test" / "RiskWorld" / f"{scenario_type}.json").read_text())
        assert len(predictions) == 1
        frames = next(iter(predictions.values()))
        assert len(frames) == 24
        assert all(isinstance(v, bool) for actors in frames.values() for v in actors.values())
        assert (out / "test" / "range10" / f"{scenario_type}.json").is_file()


def test_cli_reports_each_split_and_fitted_baselines_with_their_parameters(checkpoint, tmp_path, capsys):
    path, data = checkpoint
    out = tmp_path / "out"
    assert (
        main(
            [
                "--checkpoint",
                str(path),
                "--data",
                str(data),
                "--split",
                "val",
                "test",
                "--out",
                str(out),
                "--baselines",
                "ttc",
            ]
        )
        == 0
    )
    table = capsys.readouterr().out
    assert "### val\n" in table and "### test\n" in table and "- TTC rule: tau = " in table
    metrics = json.loads((out / "metrics.json").read_text())["splits"]
    assert set(metrics) == {"val", "test"}
    assert metrics["test"]["TTC rule"]["parameters"] == metrics["val"]["TTC rule"]["parameters"]
    assert metrics["test"]["TTC rule"]["parameters"]["chosen_on"] == "val"


def test_cli_errors_are_one_line(checkpoint, capsys):
    path, data = checkpoint
    with pytest.raises(SystemExit) as exited:  # as `python -m torchrl_riskworld.evaluation` runs it
        run_main(
            main, ["--checkpoint", str(path), "--data", str(data), "--split", "test_novel"], prog="evaluation"
        )
    err = capsys.readouterr().err
    assert exited.value.code == 2 and err.count("\n") == 1
    assert err.startswith("evaluation: error: ") and "no clip in the splits ['test_novel']" in err


def test_checkpoint_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_checkpoint(bad)


def test_dataset_hash_tracks_annotations(tmp_path):
    data = make_dummy_dataset(tmp_path, num_frames=10)
    before = dataset_hash(data)
    assert dataset_hash(data) == before
    (data / "split.json").write_text("{}")
    assert dataset_hash(data) != before


def test_an_earlier_evaluation_is_not_replaced_without_force(checkpoint, tmp_path):
    path, data = checkpoint
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text('{"earlier": true}')
    argv = [
        "--checkpoint",
        str(tmp_path / "missing.pt"),
        "--data",
        str(data),
        "--out",
        str(out),
        "--baselines",
    ]
    with pytest.raises(
        FileExistsError, match=r"out='.*out' is not empty: pass force=True"
    ):  # before the checkpoint
        main(argv)
    assert (out / "metrics.json").read_text() == '{"earlier": true}'
    argv[1] = str(path)
    assert main([*argv, "--force"]) == 0
    assert "RiskWorld" in json.loads((out / "metrics.json").read_text())["splits"]["test"]


def _compile_without_codegen(monkeypatch):
    # torch.compile as RiskWorldModel.compile calls it, with the tracing-only backend (seconds, not minutes);
    # the inductor backend's numbers are tested in tests/modules/test_compile.py.
    compiled, real = [], torch.compile

    def tracing_only(fn, *args, **kwargs):
        compiled.append(kwargs)
        return real(fn, *args, **{**kwargs, "backend": "eager"})

    monkeypatch.setattr(torch, "compile", tracing_only)
    torch._dynamo.reset()
    return compiled


def _score_pairs(first, second):
    # (score in first, score in second) of every candidate of two evaluations' test split; both list the
    # same scenarios, frames and actors.
    pairs = []
    for scenario_type in keys.SCENARIO_TYPES:
        a, b = (
            json.loads((out / "test" / "RiskWorld" / "scores" / f"{scenario_type}.json").read_text())
            for out in (first, second)
        )
        assert a.keys() == b.keys()
        for scenario, frames in a.items():
            for frame, actors in frames.items():
                assert b[scenario][frame].keys() == actors.keys()
                pairs += [(score, b[scenario][frame][actor]) for actor, score in actors.items()]
    return pairs


@pytest.mark.slow
def test_compile_gives_the_eager_scores(checkpoint, tmp_path, monkeypatch):
    path, data = checkpoint
    common = ["--checkpoint", str(path), "--data", str(data), "--baselines"]
    main([*common, "--out", str(tmp_path / "eager")])
    compiled = _compile_without_codegen(monkeypatch)
    main([*common, "--out", str(tmp_path / "compiled"), "--compile"])
    assert compiled == [{"fullgraph": True}]
    for eager, other in _score_pairs(tmp_path / "eager", tmp_path / "compiled"):
        assert other == pytest.approx(eager, abs=1e-5)
    torch._dynamo.reset()


def test_int8_scores_are_close_to_the_float_ones(checkpoint, tmp_path):
    path, data = checkpoint
    common = ["--checkpoint", str(path), "--data", str(data), "--baselines"]
    main([*common, "--out", str(tmp_path / "float")])
    main([*common, "--out", str(tmp_path / "int8"), "--int8"])
    differences = [abs(int8 - plain) for plain, int8 in _score_pairs(tmp_path / "float", tmp_path / "int8")]
    assert differences and max(differences) < 0.05 and max(differences) > 0.0  # close, and int8 did run
    with pytest.raises(ValueError, match="--compile and --int8"):
        main([*common, "--out", str(tmp_path / "both"), "--int8", "--compile"])
