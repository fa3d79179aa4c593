"""Collection for the whole tree (``testpaths`` holds the package, for its doctests).

The deprecated alias modules (``lazy.alias_module``) are not collected: importing one gives its new
module, which pytest collects where it lives.
"""

from pathlib import Path

_ROOT = Path(__file__).parent
collect_ignore = sorted(
    str(path.relative_to(_ROOT))
    for path in (_ROOT / "torchrl_riskworld").rglob("*.py")
    if path.name != "lazy.py" and "alias_module(" in path.read_text()
)
