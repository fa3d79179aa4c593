"""Command lines from dataclasses: one ``--flag`` per field, the help from the field's metadata.

The training recipe and the examples describe their options as a dataclass (a docstring per
field, cleanrl style); :func:`dataclass_parser` turns one into an :class:`argparse.ArgumentParser`.
"""

from __future__ import annotations

import argparse
import dataclasses

_TYPES = {"str": str, "int": int, "float": float}


def dataclass_parser(cls: type, *, prog: str, description: str | None = None) -> argparse.ArgumentParser:
    """A parser with one ``--field-name`` option per field of the dataclass ``cls``.

    Each field's ``metadata`` holds its ``help`` and any further :meth:`~argparse.ArgumentParser.add_argument`
    keywords (``choices``, ``nargs``, ...). ``bool`` fields become ``--name/--no-name``; ``X | None``
    fields parse as ``X``; ``list[X]`` fields parse their items as ``X`` (give ``nargs``). The help
    shows each default.

    Examples:
        >>> from dataclasses import dataclass, field
        >>> @dataclass
        ... class Args:
        ...     steps: int = field(default=3, metadata={"help": "optimiser steps"})
        ...     quiet: bool = field(default=False, metadata={"help": "no output"})
        >>> vars(dataclass_parser(Args, prog="demo").parse_args(["--steps", "5", "--quiet"]))
        {'steps': 5, 'quiet': True}
    """
    parser = argparse.ArgumentParser(prog=prog, description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    for f in dataclasses.fields(cls):
        flag, meta = "--" + f.name.replace("_", "-"), dict(f.metadata)
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        meta["help"] = f"{meta.get('help', '')} (default: {default!r})"
        kind = str(f.type).removesuffix(" | None")
        if kind == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, **meta)
            continue
        if kind.startswith("list[") and kind.endswith("]"):
            kind = kind[len("list[") : -1]
        if kind not in _TYPES:
            raise TypeError(f"{cls.__name__}.{f.name}: no command-line type for {f.type!r}")
        parser.add_argument(flag, type=_TYPES[kind], default=default, **meta)
    return parser
