"""torchrl's INFO logging is off in every command line; ``--verbose`` brings it back
(cli.add_verbose_flag)."""

import ast
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# A command line in a fresh process: the flag's state and torchrl's logger are per process.
SCRIPT = """
import argparse, sys
from torchrl_riskworld.cli import add_verbose_flag
from torchrl.data import LazyTensorStorage
args = add_verbose_flag(argparse.ArgumentParser()).parse_args(sys.argv[1:])
import torchrl._utils
torchrl._utils.logger.info("an INFO line")
torchrl._utils.logger.warning("a WARNING line")
print(sorted(vars(args)))
"""


def _run(*argv: str, level: str | None = None) -> str:
    env = {
        k: v for k, v in os.environ.items() if k != "RL_LOGGING_LEVEL"
    }  # an earlier CLI here may have set it
    if level is not None:
        env["RL_LOGGING_LEVEL"] = level
    result = subprocess.run(
        [sys.executable, "-c", SCRIPT, *argv], capture_output=True, text=True, check=True, env=env, cwd=ROOT
    )
    return result.stdout + result.stderr


def test_info_lines_are_off_by_default_and_verbose_brings_them_back():
    quiet = _run()
    assert "a WARNING line" in quiet and "an INFO line" not in quiet
    assert "[]" in quiet  # the flag stores nothing
    verbose = _run("--verbose")
    assert "a WARNING line" in verbose and "an INFO line" in verbose


def test_a_level_the_user_set_is_kept():
    out = _run(level="ERROR")
    assert "a WARNING line" not in out and "an INFO line" not in out
    assert "an INFO line" in _run("--verbose", level="ERROR")


def test_a_dataclass_parser_has_the_flag_and_no_extra_field(monkeypatch):
    from torchrl_riskworld.experiments import train as training

    logger = logging.getLogger("torchrl")
    monkeypatch.setenv("RL_LOGGING_LEVEL", os.environ.get("RL_LOGGING_LEVEL", "INFO"))  # restored afterwards
    monkeypatch.setattr(logger, "level", logger.level)
    args = training.parse_args(["--data", "d", "--out", "o", "--verbose"])
    assert not hasattr(args, "verbose")
    assert logger.level == logging.INFO


def _command_lines():
    for source in ("torchrl_riskworld", "examples", "benchmarks"):
        for path in sorted((ROOT / source).rglob("*.py")):
            text = path.read_text()
            if "parse_args(" in text and path.name != "cli.py":
                yield path


@pytest.mark.parametrize("path", list(_command_lines()), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_line_has_the_flag(path):
    # Each parser is built by dataclass_parser (which adds the flag) or passed to add_verbose_flag, or
    # the file parses another module's arguments (training.parse_args).
    names = {
        node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", None)
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Call)
    }
    builds_a_parser = "ArgumentParser" in names or "dataclass_parser" in names
    assert not builds_a_parser or {"add_verbose_flag", "dataclass_parser"} & names, path
