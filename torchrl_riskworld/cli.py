"""Command-line helpers: parsers from dataclasses, ``--verbose``, one way to report a user's error, refusing
to overwrite.

Every command describes its options as a dataclass, one :func:`option` per flag;
:func:`dataclass_parser` turns one into an :class:`argparse.ArgumentParser`, :func:`parse_dataclass`
a command line into an instance (:func:`dataclass_argv` back).
Every command's ``__main__`` runs its ``main`` through :func:`run_main`: an error the user's input
causes is one line ``prog: error: message`` and exit status 2, not a traceback (``--debug`` shows
it). :func:`refuse_existing` is the one check of an output that must not be replaced silently.
:func:`add_verbose_flag` gives a parser ``--verbose``: torchrl's INFO log lines (``Initialized
LazyMemmapStorage...``) are off unless it is given.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import importlib.util
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

_TYPES = {"str": str, "int": int, "float": float, "Path": Path}
T = TypeVar("T")

#: What a command reports as a user error (one line, exit status 2): a missing or unreadable path
#: (``OSError``: FileNotFoundError, FileExistsError, NotADirectoryError, ...), a value the library
#: refuses (``ValueError``: a bad option, a bad JSON file; the library's own ``CorruptClipError``,
#: ``ExportError``, ``CheckpointError``, ``NonFiniteInputError`` derive from it) and a missing optional
#: dependency (``ImportError``). Anything else is a bug and keeps its traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, ImportError)
#: The flag that turns the one-line report back into the traceback; :func:`run_main` takes it out of argv.
DEBUG_FLAG = "--debug"


def option(default=dataclasses.MISSING, help: str = "", **kwargs):
    """A dataclass field that :func:`dataclass_parser` turns into a flag; no ``default``: a required flag.

    ``kwargs`` are further :meth:`~argparse.ArgumentParser.add_argument` keywords (``choices``,
    ``nargs``, ``metavar``, ``action``, ``type``) or ``exclusive=NAME`` (the flags of one mutually
    exclusive group; ``exclusive_required=True``: one of them must be given). A list default is copied
    for each instance.
    """
    metadata = {"help": help, **kwargs}
    if isinstance(default, list):
        return dataclasses.field(default_factory=default.copy, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


class CommandParser(argparse.ArgumentParser):
    """argparse's parser with the rules of this package's command lines.

    Flags are taken by their whole name only (``allow_abbrev=False``: ``--epoch 3`` is not ``--epochs 3``),
    and a wrong command line is one line ``prog: error: message (see prog --help)`` with exit status 2,
    not the whole usage block; an unknown flag names the closest known one (``did you mean --epochs?``).
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but an argument it does not know is reported by :meth:`unrecognized`."""
        parsed, extra = self.parse_known_args(args, namespace)
        if extra:
            self.error(self.unrecognized(extra))
        return parsed

    def unrecognized(self, extra: Sequence[str]) -> str:
        """The message for arguments nobody takes: the unknown flags (their values left out), each with the
        known flag closest to it, or else the stray values."""
        known = [flag for flag in self._option_string_actions if flag.startswith("--")]
        flags = [arg for arg in extra if arg.startswith("-") and arg != "-"]
        shown = []
        for arg in flags or extra:
            close = difflib.get_close_matches(arg.split("=", 1)[0], known, n=1) if arg in flags else []
            shown.append((arg, close[0] if close else None))
        if len(shown) == 1:
            ((arg, close),) = shown
            return f"unrecognized argument {arg}" + (f"; did you mean {close}?" if close else "")
        return "unrecognized arguments " + ", ".join(
            arg + (f" (did you mean {close}?)" if close else "") for arg, close in shown
        )

    def error(self, message: str):
        """Print ``prog: error: message (see prog --help)`` on stderr and exit with status 2."""
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _kind(annotation) -> str:
    # The command-line type of a field's annotation: "X | None" parses as X, "list[X]" (nested too) as X.
    kind = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    kind = kind.removesuffix(" | None")
    while kind.startswith("list[") and kind.endswith("]"):
        kind = kind[len("list[") : -1]
    return kind


def _shown(default) -> str:
    return repr(str(default)) if isinstance(default, Path) else repr(default)


def dataclass_parser(
    cls: type,
    *,
    prog: str,
    description: str | None = None,
    epilog: str | None = None,
    formatter_class: type[argparse.HelpFormatter] = argparse.RawDescriptionHelpFormatter,
) -> argparse.ArgumentParser:
    """A :class:`CommandParser` with one ``--field-name`` option per field of the dataclass ``cls`` (its
    bases' fields first).

    Each field's ``metadata`` (:func:`option`) holds its ``help`` and any further
    :meth:`~argparse.ArgumentParser.add_argument` keywords (``choices``, ``nargs``, ``metavar``,
    ``action``, ``type``: a parser of the text); ``exclusive`` names a mutually exclusive group, which
    ``exclusive_required=True`` on one of its fields makes required. A field without a default is a
    required flag. ``bool`` fields become ``--name/--no-name`` (unless ``action`` says otherwise);
    ``X | None`` fields parse as ``X``; ``list[X]`` fields parse their items as ``X`` (give ``nargs``);
    ``str``, ``int``, ``float`` and ``Path`` are the types. The help shows each default but None,
    unless it speaks of the default itself. The parser also has ``--verbose`` (:func:`add_verbose_flag`),
    which
    adds no field.

    Examples:
        >>> from dataclasses import dataclass, field
        >>> @dataclass
        ... class Args:
        ...     steps: int = field(default=3, metadata={"help": "optimiser steps"})
        ...     quiet: bool = field(default=False, metadata={"help": "no output"})
        >>> vars(dataclass_parser(Args, prog="demo").parse_args(["--steps", "5", "--quiet"]))
        {'steps': 5, 'quiet': True}
    """
    parser = CommandParser(prog=prog, description=description, epilog=epilog, formatter_class=formatter_class)
    add_verbose_flag(parser)
    groups: dict[str, argparse._MutuallyExclusiveGroup] = {}
    for f in dataclasses.fields(cls):
        flag, meta = "--" + f.name.replace("_", "-"), dict(f.metadata)
        group, one_required = meta.pop("exclusive", None), meta.pop("exclusive_required", False)
        if group is not None and group not in groups:
            groups[group] = parser.add_mutually_exclusive_group()
        target = parser if group is None else groups[group]
        if one_required:
            target.required = True
        kind = _kind(f.type)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            meta["required"] = True
        else:
            meta["default"] = f.default_factory() if f.default is dataclasses.MISSING else f.default
            if meta["default"] is not None and "default" not in meta.get("help", ""):
                meta["help"] = f"{meta.get('help', '')} (default: {_shown(meta['default'])})"
        if kind == "bool":
            meta.setdefault("action", argparse.BooleanOptionalAction)
        elif kind in _TYPES or "type" in meta:
            meta.setdefault("type", _TYPES.get(kind))
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no command-line type for {f.type!r}")
        target.add_argument(flag, **meta)
    return parser


def parse_dataclass(cls: type[T], argv: Sequence[str] | None = None, **parser_kwargs) -> T:
    """``cls(**options)`` from the command line ``argv`` (default ``sys.argv[1:]``), by
    :func:`dataclass_parser`.

    ``parser_kwargs`` go to :func:`dataclass_parser` (``prog``, ``description``, ``epilog``).
    """
    return cls(**vars(dataclass_parser(cls, **parser_kwargs).parse_args(argv)))


def dataclass_argv(args) -> list[str]:
    """The flags that give the dataclass instance ``args`` back: its required fields and those off their
    default.

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Args:
        ...     data: str = option(help="dataset")
        ...     split: list[str] = option(["test"], "splits", nargs="+")
        ...     force: bool = option(False, "replace")
        >>> dataclass_argv(Args(data="D", split=["val", "test"], force=True))
        ['--data', 'D', '--split', 'val', 'test', '--force']
    """
    argv = []
    for f in dataclasses.fields(args):
        value, flag = getattr(args, f.name), "--" + f.name.replace("_", "-")
        if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
            if value == (f.default_factory() if f.default is dataclasses.MISSING else f.default):
                continue
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + flag[2:])
        elif f.metadata.get("action") == "append":
            for item in value:
                argv += [flag, *map(str, item if isinstance(item, list) else [item])]
        elif isinstance(value, list):
            argv += [flag, *map(str, value)]
        elif value is not None:
            argv += [flag, str(value)]
    return argv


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


#: torchrl's log line without its colour codes (torchrl writes ``\033[92m...\033[0m`` around these fields).
_PLAIN_LOG_FORMAT = "%(asctime)s [%(name)s][%(levelname)s] %(message)s"


def plain_torchrl_logs() -> None:
    """Write torchrl's console log lines without terminal colour codes where they go to a file or a pipe.

    torchrl's console handler wraps every line in ANSI colour escapes, terminal or not, so a log
    file or ``| less`` shows ``^[[92m``; a handler whose stream is not a terminal gets the same fields
    plainly. A terminal keeps torchrl's colours. Acts on the handlers torchrl has set up: call it once
    torchrl is imported (the commands do, in :func:`run_main`; ``torchrl_riskworld.rl`` on import).
    """
    for handler in logging.getLogger("torchrl").handlers:
        stream = getattr(handler, "stream", None)
        try:
            terminal = stream is not None and stream.isatty()
        except (AttributeError, ValueError):  # no isatty, or a closed stream
            terminal = False
        if stream is not None and not terminal:
            handler.setFormatter(logging.Formatter(_PLAIN_LOG_FORMAT))


class _Verbose(argparse.Action):
    # A flag that acts when parsed and stores nothing (default SUPPRESS): dataclass parsers keep their fields.
    def __call__(self, parser, namespace, values, option_string=None) -> None:
        set_torchrl_verbosity(True)


def add_verbose_flag(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Give ``parser`` a ``--verbose`` flag and quiet torchrl's INFO logging until it is given; returns
    ``parser``.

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
    parser.add_argument(
        "--verbose",
        action=_Verbose,
        nargs=0,
        default=argparse.SUPPRESS,
        help="show torchrl's INFO log lines (default: warnings and errors only)",
    )
    return parser


def module_docstring(module: str) -> str:
    """The docstring of the module named ``module``, read from its source without importing it.

    A command's ``--help`` description is its module's docstring; a command line parsed before the
    command's module is imported (its torch and all) reads it this way.
    """
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise ImportError(f"no module named {module!r}")
    return ast.get_docstring(ast.parse(Path(spec.origin).read_text()), clean=False) or ""


def prog_name() -> str:
    """How the running command is called: ``python -m package.module`` or the script's file name."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        return f"python -m {spec.name.removesuffix('.__main__')}"
    return os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "python"


def error_message(error: BaseException) -> str:
    """One line for a user error: an :class:`OptionError` worded with flags, an ``OSError`` from the system
    as ``path: reason``, else its message."""
    if isinstance(error, OptionError):
        return error.worded(flags=True)
    if isinstance(error, OSError) and error.strerror and error.filename is not None:
        return f"{error.filename}: {error.strerror}"
    return str(error) or type(error).__name__


def run_main(
    main: Callable[[list[str]], T],
    argv: Sequence[str] | None = None,
    *,
    prog: str | None = None,
    failures: tuple[type[BaseException], ...] = (),
) -> T:
    """``main(argv)`` as a command line: a user error becomes one line on stderr and exit status 2.

    ``--debug`` anywhere in ``argv`` (default ``sys.argv[1:]``) is removed before ``main`` sees it
    and lets every error through with its traceback. Errors of :data:`USER_ERRORS` print
    ``prog: error: message`` and exit with status 2; ``failures`` (errors of a run, not of its
    input, e.g. training that met NaN) print the same line and exit with status 1. ``main``'s own
    ``SystemExit`` (argparse's errors, ``--help``) passes unchanged.

    Returns:
        what ``main`` returns (a command passes it to ``sys.exit`` or prints it).

    Examples:
        >>> def main(argv):
        ...     raise FileNotFoundError(f"{argv[0]}: no such dataset directory")
        >>> run_main(main, ["data/none"], prog="demo")
        Traceback (most recent call last):
        SystemExit: 2
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = DEBUG_FLAG in argv
    argv = [arg for arg in argv if arg != DEBUG_FLAG]
    plain_torchrl_logs()
    try:
        return main(argv)
    except (*USER_ERRORS, *failures) as error:
        if debug:
            raise
        print(f"{prog or prog_name()}: error: {error_message(error)}", file=sys.stderr)
        if isinstance(error, failures) and not isinstance(error, USER_ERRORS):
            raise SystemExit(1) from None
        raise SystemExit(2) from None


#: The files a writer's lock keeps in its ``--out`` (``data.lock``: ``.writer.lock``, a shard's
#: ``.generate-shard-I-of-N.lock``, each with its ``.holder`` record): not results of a run.
LOCK_FILE_PATTERNS = (".*.lock", ".*.lock.holder")


class OptionError(Exception):
    """Base of an error about a command's options, worded for whoever set them.

    The message is a template whose fields are the options' dataclass fields: ``str(error)`` names them as
    the Python API takes them (``out='runs/eval'``, ``force=True``), and :func:`error_message`, which
    :func:`run_main` prints, as the command line does (``--out runs/eval``, ``--force``). A subclass adds
    the builtin error it is (``FileExistsError``, ``ValueError``), so callers catch it as before.

    Examples:
        >>> class TooFew(OptionError, ValueError):
        ...     pass
        >>> error = TooFew("{epochs} is too few: pass {resume} to go on", epochs=0, resume=True)
        >>> str(error), error.worded(flags=True)
        ('epochs=0 is too few: pass resume=True to go on', '--epochs 0 is too few: pass --resume to go on')
    """

    def __init__(self, template: str, **options: object):
        self.template, self.options = template, options
        super().__init__(self.worded(flags=False))

    def worded(self, *, flags: bool) -> str:
        """The message naming each option as a flag (``flags``) or as a Python argument."""
        spelled = {name: _spell(name, value, flags=flags) for name, value in self.options.items()}
        return self.template.format(**spelled)


def _spell(name: str, value: object, *, flags: bool) -> str:
    # One option set to value: "--name value" / "--name" / "--no-name" on the command line, "name=value" in
    # Python (the dataclass field, as the Args dataclasses take it).
    if not flags:
        return f"{name}={str(value) if isinstance(value, os.PathLike) else value!r}"
    flag = "--" + name.replace("_", "-")
    if isinstance(value, bool):
        return flag if value else "--no-" + flag[2:]
    return f"{flag} {value}"


class ExistingOutputError(OptionError, FileExistsError):
    """An output that holds earlier results, refused without ``force`` (:func:`refuse_existing`)."""


def refuse_existing(path: str | os.PathLike | None, *, force: bool, option: str = "out") -> None:
    """Refuse to write into ``path`` when it already holds something, unless ``force``.

    A missing path, an empty directory (lock files aside: :data:`LOCK_FILE_PATTERNS`, the command's own
    lock taken just before) or ``force=True`` pass; an existing file or a directory with anything else in
    it raises, naming ``option`` (the field that holds ``path``) and ``force`` as the caller spells them:
    ``out='runs/eval' ... pass force=True`` from Python, ``--out runs/eval ... pass --force`` printed by
    :func:`run_main`.

    Raises:
        ExistingOutputError: a ``FileExistsError``; ``path`` holds earlier results and ``force`` is False.
    """
    if path is None or force:
        return
    path = Path(path)
    if path.is_dir() and all(
        any(entry.match(pattern) for pattern in LOCK_FILE_PATTERNS) for entry in path.iterdir()
    ):
        return
    if path.exists():
        what = "is not empty" if path.is_dir() else "exists"
        raise ExistingOutputError(
            f"{{{option}}} {what}: pass {{force}} to replace what is there", **{option: str(path)}, force=True
        )
