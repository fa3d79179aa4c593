"""What every command line shares: parsers from dataclasses, and ``--verbose``.

The training recipe and the examples describe their options as a dataclass (a docstring per
field, cleanrl style); :func:`dataclass_parser` turns one into an :class:`argparse.ArgumentParser`.
:func:`add_verbose_flag` gives a parser ``--verbose``: torchrl's INFO log lines (``Initialized
LazyMemmapStorage...``) are off unless it is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os

_TYPES = {"str": str, "int": int, "float": float}


def dataclass_parser(cls: type, *, prog: str, description: str | None = None) -> argparse.ArgumentParser:
    """A parser with one ``--field-name`` option per field of the dataclass ``cls``.

    Each field's ``metadata`` holds its ``help`` and any further :meth:`~argparse.ArgumentParser.add_argument`
    keywords (``choices``, ``nargs``, ...). ``bool`` fields become ``--name/--no-name``; ``X | None``
    fields parse as ``X``; ``list[X]`` fields parse their items as ``X`` (give ``nargs``). The help
    shows each default. The parser also has ``--verbose`` (:func:`add_verbose_flag`), which adds no field.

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
    add_verbose_flag(parser)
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


#: torchrl's own switch for its log level (read when torchrl is imported, so worker processes inherit it).
_TORCHRL_LEVEL_VARIABLE = "RL_LOGGING_LEVEL"
_USER_TORCHRL_LEVEL = os.environ.get(_TORCHRL_LEVEL_VARIABLE)  # the user's own choice, if any
_verbosity_chosen = False


def set_torchrl_verbosity(verbose: bool) -> None:
    """Show (``INFO``) or hide (``WARNING`` and above only) torchrl's log lines, here and in child processes.

    Quiet means the level ``RL_LOGGING_LEVEL`` names when the user set that variable, else ``WARNING``;
    verbose means ``INFO``. The variable is set too, so that workers started later (a ``ParallelEnv``,
    DDP ranks, generation workers) import torchrl at the same level.
    """
    global _verbosity_chosen
    _verbosity_chosen = True
    level = "INFO" if verbose else (_USER_TORCHRL_LEVEL or "WARNING")
    os.environ[_TORCHRL_LEVEL_VARIABLE] = level
    logger = logging.getLogger("torchrl")
    logger.setLevel(level)
    for handler in logger.handlers:  # torchrl gives its console handler the level it was imported with
        handler.setLevel(level)


class _Verbose(argparse.Action):
    # A flag that acts when parsed and stores nothing (default SUPPRESS): dataclass parsers keep their fields.
    def __call__(self, parser, namespace, values, option_string=None) -> None:
        set_torchrl_verbosity(True)


def add_verbose_flag(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Give ``parser`` a ``--verbose`` flag and quiet torchrl's INFO logging until it is given; returns ``parser``.

    Call it where a command line builds its parser. The first call quiets torchrl
    (:func:`set_torchrl_verbosity`); ``--verbose`` on the command line brings the INFO lines back. A
    parser built later (a command line running another one's parser) changes nothing. The flag adds
    no attribute to the parsed namespace.

    Examples:
        >>> parser = add_verbose_flag(argparse.ArgumentParser(prog="demo"))
        >>> vars(parser.parse_args([]))  # torchrl logs warnings and errors only; ["--verbose"]: INFO too
        {}
    """
    if not _verbosity_chosen:
        set_torchrl_verbosity(False)
    parser.add_argument("--verbose", action=_Verbose, nargs=0, default=argparse.SUPPRESS,
                        help="show torchrl's INFO log lines (default: warnings and errors only)")  # fmt: skip
    return parser
