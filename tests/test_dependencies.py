"""Honest dependencies: every run-time import is declared in pyproject.toml, every extra is used.

The package, the examples and the benchmarks are parsed (imports inside functions included). A
third-party module must belong to a distribution of ``[project] dependencies`` or of an extra; one
that only an extra provides must be imported lazily (tests/test_imports.py's ``LAZY_ONLY``); every
distribution of an extra must be imported somewhere, or be named below with what uses it.
"""

import ast
import functools
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

from tests.test_imports import LAZY_ONLY

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
SOURCES = ("torchrl_riskworld", "examples", "benchmarks")
# Modules of the project itself: the package, the tests and the benchmark scripts, which import each other
# by file name (benchmarks/timing.py, bench_rollout.monitor_step).
LOCAL = {"torchrl_riskworld", "tests"} | {path.stem for path in (ROOT / "benchmarks").glob("*.py")}
# Distributions of an extra that no import names, with the code that needs them.
USED_WITHOUT_IMPORT = {
    "tensorboard": "training's --logger tensorboard (torchrl.record.loggers imports it)",
    "pytest": "the test suite",
    "pytest-xdist": "make test runs the suite in TEST_WORKERS processes",
    "ruff": "make lint",
}


def _name(requirement: str) -> str:
    return re.sub(r"[-_.]+", "-", Requirement(requirement).name).lower()


@functools.cache
def _imported_roots() -> dict[str, set[str]]:
    # top-level module -> files importing it
    roots: dict[str, set[str]] = {}
    for source in SOURCES:
        for path in sorted((ROOT / source).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    roots.setdefault(name.split(".")[0], set()).add(str(path.relative_to(ROOT)))
    return {
        root: files
        for root, files in roots.items()
        if root not in sys.stdlib_module_names and root not in LOCAL and root != "__future__"
    }


@functools.cache
def _installed() -> dict[str, list[str]]:
    return importlib.metadata.packages_distributions()


def _distributions(module: str) -> set[str]:
    return {re.sub(r"[-_.]+", "-", d).lower() for d in _installed().get(module, [])}


CORE = {_name(r) for r in PYPROJECT["dependencies"]}
EXTRAS = {extra: {_name(r) for r in reqs} for extra, reqs in PYPROJECT["optional-dependencies"].items()}


@pytest.mark.parametrize("module", sorted(_imported_roots()))
def test_every_import_is_declared(module):
    files = sorted(_imported_roots()[module])
    distributions = _distributions(module)
    assert distributions, f"{module} (imported by {files}) is not installed: declare it and install it"
    if distributions & CORE:
        return
    extras = [extra for extra, names in EXTRAS.items() if distributions & names]
    assert extras, f"{module} (distribution {sorted(distributions)}, imported by {files}) is declared nowhere"
    assert module in LAZY_ONLY, f"{module} comes only with the extra {extras}: import it lazily (LAZY_ONLY)"


def test_every_extra_is_used():
    imported = set().union(*(_distributions(module) for module in _imported_roots()))
    for extra, names in EXTRAS.items():
        for name in names:
            assert name in imported or name in USED_WITHOUT_IMPORT, f"extra {extra!r}: nothing uses {name}"


def test_installed_versions_meet_the_floors():
    # The floors are the versions the suite is run against: a raised floor must be installed here.
    for requirement in map(Requirement, PYPROJECT["dependencies"]):
        installed = importlib.metadata.version(requirement.name)
        assert requirement.specifier.contains(installed, prereleases=True), (str(requirement), installed)


def test_the_makefile_installs_every_extra_the_readme_uses():
    makefile = (ROOT / "Makefile").read_text()
    installed = set(re.search(r'pip install --quiet -e "\.\[([a-z,]+)\]"', makefile).group(1).split(","))
    assert set(EXTRAS) <= installed, sorted(set(EXTRAS) - installed)


def test_figures_without_matplotlib_say_how_to_install_it(monkeypatch):
    from torchrl_riskworld.experiments.figures import figure_class

    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # `import` of it now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'torchrl_riskworld\[analysis\]'"):
        figure_class()
