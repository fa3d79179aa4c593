"""Every command's ``--help`` works and exits 0: each ``python -m`` module of the package, the experiment
dispatcher's commands, the old (deprecated) command paths and the example scripts."""

import runpy
import sys
import warnings
from pathlib import Path

import pytest

import torchrl_riskworld
from torchrl_riskworld.experiments.__main__ import COMMANDS

PACKAGE = Path(torchrl_riskworld.__file__).parent
ROOT = PACKAGE.parent


def _commands() -> list[str]:
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if 'if __name__ == "__main__":' in path.read_text():
            parts = path.relative_to(ROOT).with_suffix("").parts
            found.append(".".join(parts[:-1] if parts[-1] == "__main__" else parts))
    return found


def _help(run, argv: list[str], capsys) -> str:
    # run() as a command line with `argv`; returns what it printed. In one process for all commands
    # (runpy), so the imports are paid once; runpy's note that a module is already imported is moot here.
    old_argv = sys.argv
    sys.argv = argv
    try:
        with pytest.raises(SystemExit) as exited, warnings.catch_warnings():
            warnings.filterwarnings("ignore", "'.*' found in sys.modules", RuntimeWarning)
            warnings.filterwarnings("ignore", ".* moved to ", DeprecationWarning)
            run()
    finally:
        sys.argv = old_argv
    assert exited.value.code in (0, None), f"{argv}: exit {exited.value.code}"
    out = capsys.readouterr().out
    assert "usage:" in out and "--" in out, f"{argv}: no help printed"
    return out


def test_every_command_prints_its_help(capsys):
    commands = _commands()
    assert "torchrl_riskworld.experiments" in commands and "torchrl_riskworld.data.generate" in commands
    runs = [(name, ["--help"]) for name in commands]
    runs += [("torchrl_riskworld.experiments", [command, "--help"]) for command in COMMANDS]
    assert len(runs) >= 25
    for name, argv in runs:
        module = f"{name}.__main__" if (ROOT / name.replace(".", "/") / "__main__.py").exists() else name
        # From its file (runpy.run_path): a module already imported may stand in sys.modules as another one
        # (an
        # alias as its new module) or with pytest's loader (a file given to pytest for its doctests).
        path = ROOT / (module.replace(".", "/") + ".py")
        _help(lambda path=path: runpy.run_path(str(path), run_name="__main__"), [module, *argv], capsys)


def test_every_example_prints_its_help(capsys):
    scripts = sorted((ROOT / "examples").glob("*.py"))
    assert len(scripts) >= 6
    for script in scripts:
        _help(
            lambda script=script: runpy.run_path(str(script), run_name="__main__"),
            [str(script), "--help"],
            capsys,
        )
