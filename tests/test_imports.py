"""DESIGN §3's import rules, enforced by parsing every module of the package."""

import ast
import inspect
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import torchrl_riskworld

PACKAGE = Path(torchrl_riskworld.__file__).parent
NAME = "torchrl_riskworld"

# Which parts of the package each part may import ("*" = anything below it).
ALLOWED = {
    "keys": set(),
    "config": set(),
    "geometry": set(),
    "modules": {"keys", "geometry", "modules"},
    "objectives": {"keys", "objectives"},
    "data": {"keys", "geometry", "data"},
    "cache_backbones": {"keys", "geometry", "modules", "data"},  # loaded by name by data.features.main
    "testing": {"keys", "geometry", "data"},
    "checkpoint": {"keys", "config", "geometry", "modules", "objectives", "data"},
    "evaluation": {"keys", "config", "geometry", "modules", "objectives", "data", "checkpoint", "evaluation"},
    "rl": {"keys", "config", "geometry", "modules", "objectives", "data", "checkpoint", "evaluation", "rl"},
    "training": {"keys", "config", "geometry", "modules", "objectives", "data", "checkpoint", "evaluation", "rl"},
    "demo": {"keys", "config", "geometry", "modules", "objectives", "data", "checkpoint", "evaluation", "rl", "training"},
}
LAZY_ONLY = {"highway_env", "transformers", "matplotlib", "hydra", "tensorboard", "tqdm", "pygame"}


def _part(path: Path) -> str:
    return path.relative_to(PACKAGE).with_suffix("").parts[0]


def _module_files():
    return sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE)


@pytest.mark.parametrize("path", _module_files(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_import_rules(path):
    part = _part(path)
    assert part in ALLOWED, f"{part} is not a known part of the package; add it to the rules"
    tree = ast.parse(path.read_text())
    top_level = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{path}: relative import"
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        for name in names:
            root = name.split(".")[0]
            if root == NAME and name != NAME:
                target = name.split(".")[1]
                if (PACKAGE / target).is_dir() or (PACKAGE / f"{target}.py").exists():
                    assert target in ALLOWED[part], f"{path.name} ({part}) imports {name}"
            if root in LAZY_ONLY:
                assert id(node) not in top_level, f"{path.name}: import {root} lazily, inside the function"
            assert root != "examples", f"{path.name} imports examples"


def test_importing_the_package_pulls_no_optional_dependency():
    optional = sorted(LAZY_ONLY - {"tqdm"})  # torchrl itself imports tqdm
    code = f"import sys, torchrl_riskworld; print(sorted(m for m in {optional} if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_no_module_takes_a_config():
    for path in _module_files():
        module_name = ".".join((NAME, *path.relative_to(PACKAGE).with_suffix("").parts))
        module = __import__(module_name, fromlist=["_"])
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if issubclass(cls, torch.nn.Module) and cls.__module__ == module_name:
                params = inspect.signature(cls.__init__).parameters
                assert not {"cfg", "config"} & set(params), f"{cls.__name__} takes a config"


def test_public_api():
    for name in torchrl_riskworld.__all__:
        assert hasattr(torchrl_riskworld, name), name
    from torchrl_riskworld import RiskWorldConfig, RiskWorldLoss, make_dummy_batch, make_riskworld  # noqa: F401
