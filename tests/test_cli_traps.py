"""The command line's traps, each closed: no long run on a guessed path, whole flag names only, a typo
answered in one line with the flag meant, the checkpoint's path at the end of training, an interrupted
dataset named as such, ``--help`` without torch, piped output without terminal codes, outputs ignored by
git."""

import argparse
import ast
import json
import logging
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import torchrl_riskworld
from torchrl_riskworld import keys
from torchrl_riskworld.cli import CommandParser, dataclass_parser, option, plain_torchrl_logs, run_main
from torchrl_riskworld.data import ClipDataset, IncompleteDatasetError, check_complete
from torchrl_riskworld.data.dataset_dir import MANIFEST_FILE, SPLIT_FILE
from torchrl_riskworld.evaluation.ground_truth import load_metadata
from torchrl_riskworld.experiments import train as training
from torchrl_riskworld.experiments.__main__ import main as experiments_main
from torchrl_riskworld.testing import make_dummy_dataset

PACKAGE = Path(torchrl_riskworld.__file__).parent
ROOT = PACKAGE.parent
TRAIN = "python -m torchrl_riskworld.experiments train"


def _exit_2(call, capsys) -> str:
    # call() must exit with status 2 and print one line on stderr; returns that line
    with pytest.raises(SystemExit) as exited:
        call()
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1, err
    return err.strip()


# --- no long run on a guessed path ---------------------------------------------------------------------


def test_train_without_data_is_refused_not_started_on_a_default(capsys):
    line = _exit_2(lambda: training.parse_args(["--out", "runs/z"]), capsys)
    assert line == f"{TRAIN}: error: the following arguments are required: --data (see {TRAIN} --help)"
    with pytest.raises(TypeError, match="data"):
        training.TrainArgs(out="runs/z")  # from Python too


def _default_of(call: ast.Call):
    # the default a field's option(...) / _arg(...) / field(default=...) gives, as an AST node (None: none)
    for keyword in call.keywords:
        if keyword.arg == "default":
            return keyword.value
    return call.args[0] if call.args else None


def test_no_command_reads_data_or_a_checkpoint_from_a_default_path():
    # Every Args dataclass of the package: a --data or --checkpoint is required, or off by default (None).
    found = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ClassDef):
                continue
            for item in node.body:
                if (
                    isinstance(item, ast.AnnAssign)
                    and isinstance(item.target, ast.Name)
                    and item.target.id in ("data", "checkpoint")
                    and isinstance(item.value, ast.Call)
                ):
                    default = _default_of(item.value)
                    found.append(f"{path.relative_to(ROOT)}:{node.name}.{item.target.id}")
                    assert not (
                        isinstance(default, ast.Constant) and isinstance(default.value, str) and default.value
                    ), f"{found[-1]} defaults to the path {default.value!r}"
    assert any("TrainArgs.data" in name for name in found) and any("ModelArgs.checkpoint" in n for n in found)


# --- whole flag names, a typo in one line ---------------------------------------------------------------


def test_a_prefix_of_a_flag_is_not_that_flag(capsys):
    line = _exit_2(lambda: training.parse_args(["--data", "D", "--epoch", "3"]), capsys)
    assert (
        line == f"{TRAIN}: error: unrecognized argument --epoch; did you mean --epochs? (see {TRAIN} --help)"
    )
    assert training.parse_args(["--data", "D", "--epochs", "3"]).epochs == 3


def test_every_error_is_one_line_with_the_flags_meant(capsys):
    from dataclasses import dataclass

    @dataclass
    class Args:
        data: str = option(help="dataset")
        batch_size: int = option(4, "windows")

    parser = dataclass_parser(Args, prog="cmd")
    assert not parser.allow_abbrev
    line = _exit_2(lambda: parser.parse_args(["--data", "D", "--batch-sise=8", "--colour", "x"]), capsys)
    assert line == (
        "cmd: error: unrecognized arguments --batch-sise=8 (did you mean --batch-size?), --colour "
        "(see cmd --help)"
    )
    line = _exit_2(lambda: parser.parse_args(["--data", "D", "stray"]), capsys)
    assert line == "cmd: error: unrecognized argument stray (see cmd --help)"
    line = _exit_2(lambda: parser.parse_args(["--data", "D", "--batch-size", "many"]), capsys)
    assert line == "cmd: error: argument --batch-size: invalid int value: 'many' (see cmd --help)"


def test_an_unknown_command_names_the_one_meant(capsys):
    assert experiments_main(["trian", "--data", "D"]) == 2
    err = capsys.readouterr().err
    prog = "python -m torchrl_riskworld.experiments"
    assert err == f"{prog}: error: unknown command 'trian'; did you mean 'train'? (see {prog} --help)\n"


def test_every_parser_of_the_package_and_examples_is_a_command_parser():
    # argparse.ArgumentParser takes prefixes of flags and prints its whole usage on an error: only
    # cli.CommandParser is built (through cli.dataclass_parser).
    for path in [*PACKAGE.rglob("*.py"), *(ROOT / "examples").glob("*.py")]:
        if path == PACKAGE / "cli.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                name = getattr(node.func, "attr", getattr(node.func, "id", None))
                assert name != "ArgumentParser", (
                    f"{path.relative_to(ROOT)}:{node.lineno} builds an ArgumentParser"
                )
    assert issubclass(CommandParser, argparse.ArgumentParser)


# --- train says where its checkpoints are -----------------------------------------------------------------


def test_train_ends_with_the_path_of_its_best_checkpoint(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    monkeypatch.setattr(training, "train_riskworld", lambda args: Path(args.out) / "best.pt")
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert experiments_main(["train", "--data", "D", "--out", str(out)]) == 0
    last_line = capsys.readouterr().out.strip().splitlines()[-1]
    assert last_line == f"best checkpoint: {out / 'best.pt'} (last: {out / 'last.pt'})"


# --- an interrupted dataset ---------------------------------------------------------------------------


@pytest.fixture
def interrupted(tmp_path):
    """A generator's dataset (manifest: 3 clips of each of the 4 types) cut short: 10 of its 12 clips on
    disk and no metadata or split.json yet, as an interrupted `data.generate --out` leaves it."""
    root = make_dummy_dataset(tmp_path / "data", per_split=1, num_frames=24)
    manifest = {"clips_per_type": 3, "seed": 7, "render": False, "lead": 20, "generator": "x"}
    (root / MANIFEST_FILE).write_text(json.dumps(manifest))
    check_complete(root)  # complete as written
    for clip in sorted((root / "clips" / "collision").iterdir())[:2]:
        shutil.rmtree(clip)
    for written_last in (SPLIT_FILE, "GT_risk", "GT_critical_point", "behavior"):
        target = root / written_last
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    return root


RESUME = "python -m torchrl_riskworld.data.generate --out {} --clips-per-type 3 --seed 7 --no-render --lead 1"


def test_an_interrupted_dataset_says_so_and_how_to_resume(interrupted):
    expected = (
        f"{interrupted}: incomplete dataset: 10 of 12 clips; rerun `{RESUME.format(interrupted)}` to resume"
    )
    for open_it in (
        lambda: ClipDataset.from_directory(
            interrupted, "train", history_len=4, horizon=2, max_objects=4, curve_decay=10.0
        ),
        lambda: load_metadata(interrupted, "interactive"),
    ):
        with pytest.raises(IncompleteDatasetError) as error:
            open_it()
        assert str(error.value) == expected


def test_all_clips_without_metadata_is_incomplete_too(tmp_path):
    root = make_dummy_dataset(tmp_path / "data", per_split=1, num_frames=24)
    (root / MANIFEST_FILE).write_text(json.dumps({"clips_per_type": 3, "seed": 0, "render": True}))
    (root / SPLIT_FILE).unlink()
    with pytest.raises(IncompleteDatasetError, match="12 of 12 clips, its metadata not written"):
        check_complete(root)


def test_a_command_on_an_interrupted_dataset_is_one_line(interrupted, tmp_path, capsys):
    with pytest.raises(SystemExit) as exited:
        run_main(training.main, ["--data", str(interrupted), "--out", str(tmp_path / "run")], prog="train")
    assert exited.value.code == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"train: error: {interrupted}: incomplete dataset: 10 of 12 clips; rerun "
        f"`{RESUME.format(interrupted)}` to resume"
    ]


# --- piped output -------------------------------------------------------------------------------------


def test_torchrl_log_lines_are_plain_when_piped():
    import io

    stream = io.StringIO()  # not a terminal
    handler = logging.StreamHandler(stream)
    coloured = logging.Formatter("\033[92m%(levelname)s\033[0m %(message)s")
    handler.setFormatter(coloured)
    logger = logging.getLogger("torchrl")
    logger.addHandler(handler)
    try:
        plain_torchrl_logs()
        logger.warning("check_env_specs succeeded!")
    finally:
        logger.removeHandler(handler)
    assert "\033" not in stream.getvalue() and "check_env_specs succeeded!" in stream.getvalue()


def test_importing_the_rl_package_makes_torchrl_logs_plain_in_a_pipe():
    code = (
        "import torchrl_riskworld.rl\n"
        "from torchrl._utils import logger\n"
        "logger.warning('check_env_specs succeeded!')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert "check_env_specs succeeded!" in result.stdout + result.stderr
    assert "\033" not in result.stdout + result.stderr


# --- outputs out of git ---------------------------------------------------------------------------------


def test_the_readmes_output_paths_are_ignored_by_git():
    readme = (ROOT / "README.md").read_text()
    outputs = {
        path.rstrip("/").split("/")[0]
        for flag in ("--out", "--data")
        for path in re.findall(rf"{flag}[ =]([\w./-]+)", readme)
        if not path.startswith(("/", "$", "<"))
    }
    assert {"runs", "data"} <= outputs
    ignored = subprocess.run(
        ["git", "check-ignore", "--no-index", *(f"{name}/x" for name in sorted(outputs))],
        capture_output=True,
        text=True,
        cwd=ROOT,
    ).stdout.split()
    assert sorted(ignored) == sorted(f"{name}/x" for name in outputs)


# --- visualize: the demo's clips drawable, the road framed, the ego marked, the clip names listed ----------


def test_the_demo_stores_the_frames_visualize_draws():
    from torchrl_riskworld.experiments.demo import DemoArgs

    assert DemoArgs().render


def test_a_straight_road_is_framed():
    from torchrl_riskworld.experiments.visualize import FRAME_MARGIN, picture_size, road_window

    frames = torch.full((3, 256, 256, 3), 100, dtype=torch.uint8)  # the renderer's grey ground
    frames[:, [94, 153]] = 255  # the road's edges
    frames[1, 120:126, 30:45] = 200  # a car
    assert road_window(frames) == (0, 256, 94 - FRAME_MARGIN, 154 + FRAME_MARGIN)
    width, height = picture_size(road_window(frames))
    assert width > 1.9 * height  # a strip, as wide as two square pictures


def _unscored(directory):
    # ClipScores with no candidate (the view's frame, the ego and the curves, no model needed)
    from torchrl_riskworld.data.clip_format import load_clip
    from torchrl_riskworld.experiments.visualize import ClipScores

    clip, annotation = load_clip(directory)
    T = clip.batch_size[0]
    return ClipScores(
        directory=directory,
        annotation=annotation,
        frame=clip.get(keys.CLIP_FRAME).clone(),
        mask=torch.zeros(T, 1, dtype=torch.bool),
        ids=torch.full((T, 1), -1),
        box=torch.zeros(T, 1, 4),
        state_xy=torch.zeros(T, 1, 2),
        score=torch.zeros(T, 1),
        pred_xy=torch.zeros(T, 1, 2, 2),
        threshold=0.5,
    )


def test_the_animation_marks_the_ego_and_fits_the_road(rendered_dataset, tmp_path):
    from PIL import Image

    from torchrl_riskworld.experiments.visualize import VIEW_SIZE, find_clip, write_animation

    scores = _unscored(find_clip(rendered_dataset, "dummy-8_00000_s8_clear_"))
    gif = write_animation(scores, tmp_path / "clip.gif", stride=20, dpi=40)
    with Image.open(gif) as image:
        size = image.size
        frame = torch.tensor(np.array(image.convert("RGB")))
    # the dummy's vehicles take a band of the frame: the picture is cut to it, wider than the square one
    assert size[0] > VIEW_SIZE[0] * 40 and size[1] < VIEW_SIZE[1] * 40
    lime = (frame[..., 1] > 200) & (frame[..., 0] < 80) & (frame[..., 2] < 80)
    assert int(lime.sum()) > 10  # the ego's outline


def test_a_command_lists_the_clip_names(rendered_dataset, tmp_path, capsys):
    assert experiments_main(["clips", "--data", str(rendered_dataset), "--split", "test"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split() == ["clip", "type", "split", "critical", "frames"]
    assert lines[-1] == "4 clip(s), 4 with rendered frames"
    assert any(line.startswith("dummy-8_00000_s8_clear_") and "rendered" in line for line in lines)
    plain = make_dummy_dataset(tmp_path / "plain", per_split=1, num_frames=24)  # no frames
    assert experiments_main(["clips", "--data", str(plain), "--rendered"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "0 clip(s), 0 with rendered frames"


def test_visualize_says_how_to_find_a_drawable_clip(tmp_path, capsys):
    from torchrl_riskworld.experiments.visualize import VisualizeArgs, _clip_directories, find_clip

    plain = make_dummy_dataset(tmp_path / "plain", per_split=1, num_frames=24)
    with pytest.raises(
        ValueError, match=r"`python -m torchrl_riskworld.experiments clips --data .*` lists them"
    ):
        find_clip(plain, "no-such-clip")
    args = VisualizeArgs(
        data=plain, checkpoint=tmp_path / "x.pt", out=tmp_path / "a.gif", clip=["dummy-8_00000_s8_clear_"]
    )
    with pytest.raises(ValueError, match=r"no rendered frames .*clips --data .* --rendered` lists"):
        _clip_directories(args)


# --- --help at once -----------------------------------------------------------------------------------


def test_help_and_a_wrong_flag_are_answered_without_importing_torch():
    # `import torch` alone takes seconds: the command list, every command's --help, and
    # a typo in train's flags are answered from modules that import neither it nor tensordict nor
    # torchrl (experiments.*_args)
    code = (
        "import sys\n"
        "from torchrl_riskworld.experiments.__main__ import ARGUMENTS, main\n"
        "runs = [['--help'], ['train', '--data', 'D', '--epoch', '3']]\n"
        "runs += [[name, '--help'] for name in ARGUMENTS]\n"
        "for argv in runs:\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit as exited:\n"
        "        print('exit', exited.code)\n"
        "print(sorted(m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    lines = result.stdout.strip().splitlines()
    from torchrl_riskworld.experiments.__main__ import ARGUMENTS, COMMANDS

    assert set(ARGUMENTS) == set(COMMANDS)
    assert lines[-1] == "[]", result.stdout + result.stderr
    assert lines.count("exit 0") == len(ARGUMENTS) and lines.count("exit 2") == 1
    assert "did you mean --epochs?" in result.stderr
    assert "--data DATA" in result.stdout and "best.pt" in result.stdout  # train's own help was printed


def _command_modules() -> list[str]:
    # every module run with `python -m` (an `if __name__ == "__main__":` block, or a package's __main__),
    # the deprecated aliases of moved modules left out (they run the module they name)
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        source = path.read_text()
        if 'if __name__ == "__main__":' in source and "alias_module(" not in source:
            parts = path.relative_to(ROOT).with_suffix("").parts
            found.append(".".join(parts[:-1] if parts[-1] == "__main__" else parts))
    return found


def test_every_command_module_answers_help_without_importing_torch():
    # `python -m torchrl_riskworld.data.generate --help` and the like: a command module run as the
    # program parses its command line (from its torch-free *_args module) before its own imports; a
    # wrong flag is refused there too. All in one process, so each module's imports add up: none of
    # them may bring torch, tensordict or torchrl.
    commands = _command_modules()
    generate = "torchrl_riskworld.data.generate"
    library = [generate, "torchrl_riskworld.data.features", "torchrl_riskworld.data.export_riskbench"]
    library += [
        f"torchrl_riskworld.evaluation{m}"
        for m in ("", ".baselines", ".metrics", ".forecast", ".decision_time", ".family_scores")
    ]
    experiments = [
        "demo",
        "train",
        "analysis",
        "calibration",
        "decision_space",
        "planning",
        "visualize",
        "clips",
    ]
    expected = {*library, "torchrl_riskworld.experiments"} | {
        f"torchrl_riskworld.experiments.{m}" for m in experiments
    }
    assert set(commands) == expected
    runs = [(name, ["--help"]) for name in commands] + [(generate, ["--out", "D", "--clips-per-typ", "3"])]
    code = (
        "import runpy, sys\n"
        f"for name, argv in {runs!r}:\n"
        "    sys.argv = [name, *argv]\n"
        "    try:\n"
        "        runpy.run_module(name, run_name='__main__', alter_sys=True)\n"
        "    except SystemExit as exited:\n"
        "        print('exit', name, exited.code)\n"
        "print(sorted(m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    lines = result.stdout.strip().splitlines()
    assert lines[-1] == "[]", result.stdout + result.stderr
    exits = [line for line in lines if line.startswith("exit ")]
    assert exits == [f"exit {name} 0" for name in commands] + [f"exit {generate} 2"], result.stderr
    for name in library:  # each printed its own usage
        assert re.search(rf"usage: python -m {re.escape(name)}\s", result.stdout), name  # long names wrap
    assert "unrecognized argument --clips-per-typ; did you mean --clips-per-type?" in result.stderr


def test_the_command_line_modules_define_what_their_commands_export():
    # One definition of each option set: the command module's Args is its *_args module's, and the
    # method names the baselines command offers are the methods it runs.
    from torchrl_riskworld.data import (
        export_riskbench,
        export_riskbench_args,
        features,
        features_args,
        generate,
        generate_args,
        generation,
    )
    from torchrl_riskworld.evaluation import __main__ as evaluation_main
    from torchrl_riskworld.evaluation import (
        baselines,
        baselines_args,
        evaluate_args,
        forecast,
        forecast_args,
        metrics,
        metrics_args,
    )
    from torchrl_riskworld.experiments import demo, demo_args

    assert demo.DemoArgs is demo_args.DemoArgs and generate.GenerateArgs is generate_args.GenerateArgs
    assert features.FeaturesArgs is features_args.FeaturesArgs
    assert export_riskbench.ExportArgs is export_riskbench_args.ExportArgs
    assert evaluation_main.EvaluateArgs is evaluate_args.EvaluateArgs
    assert (
        baselines.BaselinesArgs is baselines_args.BaselinesArgs
        and metrics.MetricsArgs is metrics_args.MetricsArgs
    )
    assert forecast.ForecastArgs is forecast_args.ForecastArgs
    assert generation.parse_shard is generate_args.parse_shard
    assert baselines.METHODS == (*baselines.BASELINES, *baselines.FITTED)
