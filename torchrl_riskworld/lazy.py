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
import warnings
from collections.abc import Callable, Mapping, Sequence
from importlib import import_module
from types import ModuleType


def lazy_exports(
    package: str, exports: Mapping[str, Sequence[str]], moved: Mapping[str, Sequence[str]] | None = None
) -> tuple[list[str], Callable, Callable]:
    """``(__all__, __getattr__, __dir__)`` for ``package``, given ``{module: (name, ...)}`` (modules relative
    to it).

    A name is looked up in its module on first access and then kept in the package's namespace.
    ``moved`` maps absolute module names to names that used to be exported here: they still resolve,
    with a :class:`DeprecationWarning` naming the new place, but are not in ``__all__``.
    """
    module_of = {name: f"{package}.{module}" for module, names in exports.items() for name in names}
    public = sorted(module_of)
    moved_to = {name: module for module, names in (moved or {}).items() for name in names}

    def __getattr__(name: str):
        if name in moved_to and name not in module_of:
            warnings.warn(
                f"{package}.{name} moved to {moved_to[name]}.{name}; import it from there",
                DeprecationWarning,
                stacklevel=2,
            )
            return getattr(import_module(moved_to[name]), name)
        if name not in module_of:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(module_of[name]), name)
        namespace = sys.modules.get(package)
        if namespace is not None:
            setattr(namespace, name, value)  # looked up once
        return value

    def __dir__() -> list[str]:
        namespace = sys.modules.get(package)
        return sorted({*(vars(namespace) if namespace is not None else ()), *public})

    return public, __getattr__, __dir__


def alias_module(old: str, new: str) -> ModuleType:
    """Make the module ``old`` an alias of ``new`` (a module that moved): warn, import ``new``, stand in for
    ``old``.

    The alias *is* the new module (``sys.modules[old]`` is replaced), so attributes, private names and
    monkeypatching behave as before. Run as ``python -m old``, the caller runs the new module's ``main``,
    and a note on stderr says where it moved.
    """
    warnings.warn(
        f"{old} moved to {new}; this alias will be removed in 0.2", DeprecationWarning, stacklevel=3
    )
    module = import_module(new)
    if sys.modules.get(old) is not None:
        sys.modules[old] = module
    else:  # run as `python -m old`, where Python shows no DeprecationWarning: say it on stderr
        print(f"note: {old} moved to {new}; this alias will be removed in 0.2", file=sys.stderr)
    return module
