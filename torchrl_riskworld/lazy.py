"""A package face whose names are imported on first use (PEP 562 ``__getattr__``).

``python -m pkg.command`` must not find ``pkg.command`` already imported by ``pkg/__init__``, so a
face over modules that are also commands cannot import them eagerly.

Examples:
    >>> __all__, __getattr__, __dir__ = lazy_exports("json", {"decoder": ("JSONDecoder",)})
    >>> __all__, __getattr__("JSONDecoder").__name__
    (['JSONDecoder'], 'JSONDecoder')
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence
from importlib import import_module


def lazy_exports(package: str, exports: Mapping[str, Sequence[str]]) -> tuple[list[str], Callable, Callable]:
    """``(__all__, __getattr__, __dir__)`` for ``package``, given ``{module: (name, ...)}`` (modules relative to it).

    A name is looked up in its module on first access and then kept in the package's namespace.
    """
    module_of = {name: module for module, names in exports.items() for name in names}
    public = sorted(module_of)

    def __getattr__(name: str):
        if name not in module_of:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(f"{package}.{module_of[name]}"), name)
        namespace = sys.modules.get(package)
        if namespace is not None:
            setattr(namespace, name, value)  # looked up once
        return value

    def __dir__() -> list[str]:
        namespace = sys.modules.get(package)
        return sorted({*(vars(namespace) if namespace is not None else ()), *public})

    return public, __getattr__, __dir__
