"""Collection for the whole tree (``testpaths`` holds the package, for its doctests).

The deprecated alias modules (``lazy.alias_module``) are not collected: importing one gives its new
module, which pytest collects where it lives. Doctests that need an optional extra skip without it.
"""

import importlib.util
from pathlib import Path

import pytest

_ROOT = Path(__file__).parent
collect_ignore = sorted(
    str(path.relative_to(_ROOT))
    for path in (_ROOT / "torchrl_riskworld").rglob("*.py")
    if path.name != "lazy.py" and "alias_module(" in path.read_text()
)

#: Doctests (pytest's item name) that need an optional extra, and the module it provides.
DOCTESTS_NEEDING = {"torchrl_riskworld.experiments.decision_space.silhouette": "sklearn"}


def pytest_collection_modifyitems(items):
    for item in items:
        module = DOCTESTS_NEEDING.get(item.name)
        if module is not None and importlib.util.find_spec(module) is None:
            item.add_marker(pytest.mark.skip(reason=f"needs {module} (an optional extra)"))
