"""DESIGN §3's import rules, enforced by parsing every module of the package."""

import ast
import importlib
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
    "runtime": set(),
    "distributed": set(),
    "cli": set(),
    "lazy": set(),
    "modules": {"keys", "geometry", "modules"},
    "objectives": {"keys", "objectives"},
    "data": {"cli", "keys", "geometry", "lazy", "data"},  # cli: only the __main__ blocks
    "cache_backbones": {"keys", "geometry", "modules", "data"},  # loaded by name by data.features.main
    "testing": {"keys", "geometry", "data"},
    "checkpoint": {"keys", "config", "geometry", "modules", "objectives", "data"},
    "evaluation": {
        "cli",
        "lazy",
        "keys",
        "config",
        "geometry",
        "runtime",
        "modules",
        "objectives",
        "data",
        "checkpoint",
        "evaluation",
    },
    "rl": {
        "keys",
        "config",
        "geometry",
        "runtime",
        "modules",
        "objectives",
        "data",
        "checkpoint",
        "evaluation",
        "rl",
    },
    # The experiment layer, on top: it may import the whole library, and nothing in the library imports it.
    "experiments": {
        "cli",
        "lazy",
        "keys",
        "config",
        "geometry",
        "runtime",
        "distributed",
        "modules",
        "objectives",
        "data",
        "checkpoint",
        "evaluation",
        "rl",
        "testing",
        "experiments",
    },
    # Deprecated aliases of moved modules (DEPRECATED_ALIASES): they name their new place in a string.
    "training": {"lazy"},
    "demo": {"lazy", "cli"},
}
#: The library's parts: everything but the experiment layer (and the aliases that point into it).
LIBRARY = set(ALLOWED) - {"experiments", "training", "demo"}
#: Modules left at an old path as aliases of their new place (lazy.alias_module), for one release.
DEPRECATED_ALIASES = {
    "training.py": "torchrl_riskworld.experiments.train",
    "demo.py": "torchrl_riskworld.experiments.demo",
    **{
        f"evaluation/{m}.py": f"torchrl_riskworld.experiments.{m}"
        for m in (
            "analysis",
            "calibration",
            "uncertainty",
            "decision_space",
            "planning",
            "figures",
            "report",
            "visualize",
        )
    },
}
# `cli` imports nothing, so every part with a command line may use it (cli.add_verbose_flag).
for _with_a_command_line in ("data", "evaluation"):
    ALLOWED[_with_a_command_line] = ALLOWED[_with_a_command_line] | {"cli"}
# rl has no command line, but prints torchrl's log lines as the commands do (cli.plain_torchrl_logs).
ALLOWED["rl"] = ALLOWED["rl"] | {"cli"}
# The subpackages, each with a face: an `__all__` of what users import.
FACES = ("data", "evaluation", "modules", "objectives", "rl", "experiments")
LAZY_ONLY = {
    "highway_env",
    "transformers",
    "matplotlib",
    "tensorboard",
    "tqdm",
    "pygame",
    "sklearn",
    "threadpoolctl",
}
# Imports that break ALLOWED on purpose, as (file relative to the package, imported module); each must
# sit inside a function, so importing the file never pulls the other part in.
EXCEPTIONS = {
    # `--stats DIR` prints the Range rules' F1/FA next to the data card (the issue asks for it);
    # docs/data.md, "Dataset card".
    ("data/generate.py", "torchrl_riskworld.evaluation.card"),
}


def test_the_library_never_imports_the_experiment_layer():
    # the rules above say it part by part; this says it in one line, for every library part
    for part in LIBRARY:
        assert "experiments" not in ALLOWED[part], part
        assert not {"training", "demo"} & ALLOWED[part], part


def test_deprecated_aliases_are_aliases_only():
    found = {
        p.relative_to(PACKAGE).as_posix() for p in PACKAGE.rglob("*.py") if "alias_module(" in p.read_text()
    }
    assert found - {"lazy.py"} == set(DEPRECATED_ALIASES)
    for relative, new in DEPRECATED_ALIASES.items():
        source = (PACKAGE / relative).read_text()
        assert f'"{new}"' in source and len(source.splitlines()) <= 16, relative
        old = f"{NAME}." + relative.removesuffix(".py").replace("/", ".")
        sys.modules.pop(old, None)  # import the alias afresh, so that it warns again
        with pytest.warns(DeprecationWarning, match="moved to"):
            module = importlib.import_module(old)
        assert module.__name__ == new and sys.modules[old] is module, relative


def _part(path: Path) -> str:
    return path.relative_to(PACKAGE).with_suffix("").parts[0]


def _module_files():
    return sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE)


def _imported_modules(node) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if isinstance(node, ast.ImportFrom) and node.module:
        return [node.module]
    return []


def _inside_functions(tree) -> set[int]:
    # ids of the nodes in the body of some function (imports there run only when it is called)
    functions = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)
    return {id(n) for f in ast.walk(tree) if isinstance(f, functions) for n in ast.walk(f) if n is not f}


def _excepted(path: Path, node, inside: set[int]) -> bool:
    relative = path.relative_to(PACKAGE).as_posix()
    modules = _imported_modules(node)
    if not modules or not all((relative, module) in EXCEPTIONS for module in modules):
        return False
    assert id(node) in inside, f"{relative}: the excepted import of {modules} must be inside a function"
    return True


@pytest.mark.parametrize("path", _module_files(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_import_rules(path):
    part = _part(path)
    assert part in ALLOWED, f"{part} is not a known part of the package; add it to the rules"
    tree = ast.parse(path.read_text())
    top_level = {id(node) for node in tree.body}
    inside = _inside_functions(tree)
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{path}: relative import"
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        if names and _excepted(path, node, inside):
            continue
        for name in names:
            root = name.split(".")[0]
            if root == NAME and name != NAME:
                target = name.split(".")[1]
                if (PACKAGE / target).is_dir() or (PACKAGE / f"{target}.py").exists():
                    assert target in ALLOWED[part], f"{path.name} ({part}) imports {name}"
            if root in LAZY_ONLY:
                assert id(node) not in top_level, f"{path.name}: import {root} lazily, inside the function"
            assert root != "examples", f"{path.name} imports examples"


def test_every_exception_is_used_and_lazy():
    for relative, module in EXCEPTIONS:
        tree = ast.parse((PACKAGE / relative).read_text())
        inside = _inside_functions(tree)
        found = [node for node in ast.walk(tree) if module in _imported_modules(node)]
        assert found, f"{relative} no longer imports {module}: drop the exception"
        assert all(id(node) in inside for node in found), f"{relative}: import {module} inside a function"


def test_an_exception_covers_only_its_own_import():
    relative, module = next(iter(EXCEPTIONS))
    path = PACKAGE / relative
    inside_a_function = ast.parse(
        f"def f():\n    from {module} import x\n    from {NAME}.evaluation import metrics\n"
    )
    function = inside_a_function.body[0]
    excepted, other = function.body
    assert _excepted(path, excepted, _inside_functions(inside_a_function))
    assert not _excepted(path, other, _inside_functions(inside_a_function))
    at_top_level = ast.parse(f"from {module} import x\n")
    with pytest.raises(AssertionError, match="inside a function"):
        _excepted(path, at_top_level.body[0], _inside_functions(at_top_level))
    assert not _excepted(PACKAGE / "data" / "clips.py", excepted, _inside_functions(inside_a_function))


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict[str, dict[str, int]]:
    # module -> {imported module of the package: line of the first such import}, imports inside
    # functions included (a circle hidden by a function-local import is still a circle).
    modules = {_module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        edges: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                # `from pkg import sub` imports the module pkg.sub when there is one
                targets = [
                    f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                    for a in node.names
                ]
            for target in targets:
                while target not in modules and "." in target:
                    target = target.rsplit(".", 1)[0]
                if target in modules and target != name:
                    edges.setdefault(target, node.lineno)
        graph[name] = edges
    return graph


def _find_cycle(graph: dict[str, dict]) -> list[str] | None:
    # A cycle [a, b, ..., a] of the directed graph, or None (iterative depth-first search).
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for root in sorted(graph):
        if root in state:
            continue
        path, stack = [root], [iter(sorted(graph[root]))]
        state[root] = 1
        while stack:
            child = next(stack[-1], None)
            if child is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(child) == 1:
                return path[path.index(child) :] + [child]
            elif child not in state:
                state[child] = 1
                path.append(child)
                stack.append(iter(sorted(graph.get(child, ()))))
    return None


def test_no_import_circle():
    graph = _import_graph()
    cycle = _find_cycle(graph)
    where = (
        [f"{a} (line {graph[a][b]}) -> {b}" for a, b in zip(cycle, cycle[1:], strict=False)] if cycle else []
    )
    assert cycle is None, "import circle: " + " -> ".join(cycle) + "\n  " + "\n  ".join(where)


def test_the_circle_finder_finds_circles():
    assert _find_cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {}}) is None
    assert _find_cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {"b": 1}}) == ["b", "c", "b"]
    assert (
        "torchrl_riskworld.evaluation.predict" in _import_graph()["torchrl_riskworld.experiments.calibration"]
    )


def test_the_package_is_imported_at_the_top():
    # A function-local import of the package hides an order (or a circle) that belongs in the
    # import graph; only the excepted imports of EXCEPTIONS, which the rules require to be lazy, stay inside.
    for path in _module_files():
        tree = ast.parse(path.read_text())
        inside = _inside_functions(tree)
        for node in ast.walk(tree):
            modules = [m for m in _imported_modules(node) if m.split(".")[0] == NAME]
            if modules and id(node) in inside:
                relative = path.relative_to(PACKAGE).as_posix()
                assert all((relative, m) in EXCEPTIONS for m in modules), (
                    f"{relative}:{node.lineno}: import {modules} at the top"
                )


def test_moved_names_keep_their_old_place():
    # deprecated aliases (CHANGELOG, Unreleased), kept for one release
    from torchrl_riskworld.data import clip, clips, feature_cache, features, generate, metadata
    from torchrl_riskworld.evaluation import calibration, predict

    assert clips.find_clips is clip.find_clips
    assert calibration.candidate_scores is predict.candidate_scores
    for name in (
        "FEATURES_DIR",
        "CACHE_VERSION",
        "CorruptFeatureCacheError",
        "feature_dir",
        "has_features",
        "load_feature_meta",
        "load_features",
    ):
        assert getattr(features, name) is getattr(feature_cache, name), name
    for name in ("METADATA_DIRS", "WINDOWED", "annotations", "metadata_files", "write_metadata"):
        assert getattr(generate, name) is getattr(metadata, name), name


def _commands() -> list[str]:
    # modules run with `python -m` (an `if __name__ == "__main__":` block)
    return sorted(
        _module_name(path)
        for path in PACKAGE.rglob("*.py")
        if path.name != "__main__.py" and 'if __name__ == "__main__":' in path.read_text()
    )


def test_no_command_is_imported_with_its_package():
    # `python -m pkg.command` imports pkg first; a command already imported then runs as a second
    # copy (runpy's RuntimeWarning). So no package __init__ may pull a command in, not even through
    # the modules it imports: helpers that both a command and the package need live below the command.
    commands = _commands()
    assert "torchrl_riskworld.data.features" in commands
    packages = sorted({command.rsplit(".", 1)[0] for command in commands})
    code = (
        f"import sys\nfor p in {packages}: __import__(p)\nprint([m for m in {commands} if m in sys.modules])"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_importing_the_package_pulls_no_optional_dependency():
    optional = sorted(LAZY_ONLY - {"tqdm"})  # torchrl itself imports tqdm
    faces = "; ".join(f"from {NAME}.{face} import *" for face in FACES)  # every public name, resolved
    code = f"import sys, torchrl_riskworld; {faces}; print(sorted(m for m in {optional} if m in sys.modules))"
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


@pytest.mark.parametrize("face", FACES)
def test_each_subpackage_has_a_face(face):
    package = __import__(f"{NAME}.{face}", fromlist=["__all__"])
    names = package.__all__
    assert names and len(set(names)) == len(names), f"{face}.__all__ is empty or repeats a name"
    submodules = {
        p.stem for p in (PACKAGE / face).iterdir() if p.suffix == ".py" or (p / "__init__.py").exists()
    }
    for name in names:
        assert not name.startswith("_"), f"{face}.__all__ lists the private {name}"
        assert name not in submodules, (
            f"{face}.{name} is also a module: `from {face} import {name}` is ambiguous"
        )
        assert getattr(package, name) is not None, name


# Imports of examples that are not public names, each with why (a command's entry point is not a
# face name: a package __init__ cannot import its own __main__).
EXAMPLE_EXCEPTIONS = {("ablations.py", f"{NAME}.evaluation.__main__")}


def _example_imports():
    for path in sorted((PACKAGE.parent / "examples").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == NAME:
                yield path.name, node
            elif isinstance(node, ast.Import):
                assert all(a.name.split(".")[0] != NAME for a in node.names), (
                    f"{path.name}: use `from {NAME}... import`"
                )


def test_examples_import_only_public_names():
    # From the top-level package, a subpackage's face, or a flat module of the top level (checkpoint,
    # cli, training, ...), never from a file inside a subpackage and never a private name.
    for example, node in _example_imports():
        module, names = node.module, [alias.name for alias in node.names]
        where = f"{example}:{node.lineno}: from {module} import {', '.join(names)}"
        if (example, module) in EXAMPLE_EXCEPTIONS:
            continue
        parts = module.split(".")[1:]
        assert all(not name.startswith("_") for name in names), where
        if not parts:
            public = set(torchrl_riskworld.__all__) | {p.stem for p in PACKAGE.glob("*.py")}
            assert set(names) <= public, where
        elif parts[0] in FACES:
            assert len(parts) == 1, f"{where}: import from {NAME}.{parts[0]} (its __all__)"
            face = __import__(module, fromlist=["__all__"])
            assert set(names) <= set(face.__all__), f"{where}: not in {module}.__all__"
        else:
            assert len(parts) == 1 and (PACKAGE / f"{parts[0]}.py").exists(), where


def test_every_example_exception_is_used():
    used = {(example, node.module) for example, node in _example_imports()}
    assert EXAMPLE_EXCEPTIONS <= used, EXAMPLE_EXCEPTIONS - used
