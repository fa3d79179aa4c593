"""Safe output paths: a command creates, replaces and removes files inside its output directory only.

One rule for every writer under an output directory (``--out``):

* a name read from data (a clip, scenario, actor or variant name) becomes a path only when it matches
  :data:`SAFE_NAME` (:func:`check_name`): no ``/``, no ``..``, no absolute path, no hidden name;
* every path written is built by :func:`output_path`: it lies inside the resolved output directory, and no
  folder or file between the two is a symbolic link (a link is refused, never followed or written through);
* no symbolic link lies inside an output directory when a command claims it (:func:`refuse_links_inside`,
  which :func:`~torchrl_riskworld.data.lock.writing_into` runs for every writer): a file written under a
  linked folder would land wherever the link points;
* ``--force`` removes only the command's own entries (:func:`remove_owned`), refusing a link where one of
  them should be, and an output directory that overlaps the command's source once both are resolved is
  refused (:func:`refuse_overlap`).

The rules and what each command owns: ``docs/data.md``, "Where commands write".

Examples:
    >>> check_name("10_i-1_1_c_f_f_1_rl_ClearSunset_low_", "GT_risk/interactive.json")
    '10_i-1_1_c_f_f_1_rl_ClearSunset_low_'
    >>> try:
    ...     check_name("../x_a_b_", "clips/interactive/x/annotation.json")
    ... except UnsafePathError as err:
    ...     print(str(err)[:64])
    clips/interactive/x/annotation.json: the name '../x_a_b_' cannot
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterable
from pathlib import Path

__all__ = [
    "SAFE_NAME",
    "UnsafePathError",
    "check_name",
    "output_path",
    "refuse_links_inside",
    "refuse_overlap",
    "remove_owned",
]

#: What a name read from data must match to become a file or folder name: ASCII letters and digits, ``_``,
#: ``-`` and ``.``, not starting with ``.`` or ``-`` (no ``..``, no hidden file, no option-like name), at
#: most 128 characters.
SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")


class UnsafePathError(ValueError):
    """A name that cannot become a path, or a path that would leave the output directory, pass through a
    symbolic link or touch the command's source; the message names the file the name came from or the
    path."""


def check_name(name: object, source: str | os.PathLike) -> str:
    """``name``, checked to match :data:`SAFE_NAME` before it becomes a file or folder name.

    Args:
        name: a name read from data (a clip's, scenario's, actor's or variant's).
        source: the file it was read from, named in the error.

    Raises:
        UnsafePathError: ``name`` is not a string matching :data:`SAFE_NAME`.
    """
    if not isinstance(name, str) or not SAFE_NAME.fullmatch(name):
        raise UnsafePathError(
            f"{source}: the name {name!r:.200} cannot name a file or folder (ASCII letters, digits, '_', '-' "
            "and '.', not starting with '.' or '-', at most 128 characters)"
        )
    return name


def output_path(out: str | os.PathLike, *parts: str) -> Path:
    """``out / parts[0] / parts[1] / ...``, checked to stay inside ``out`` without passing a symbolic link.

    ``out`` itself may be a link (a results folder on another disk); below it, every part must be one plain
    component (no ``/``, not ``.`` or ``..``, not empty), and every existing entry from ``out`` down to the
    path must be no symbolic link. The resolved path is then checked to lie inside the resolved ``out``.

    Returns:
        the path, spelled from ``out`` as given.

    Raises:
        UnsafePathError: a part is not one component, or an entry on the way is a symbolic link.
    """
    top = Path(out)
    path = top
    for part in parts:
        if part in ("", ".", "..") or "/" in part or "\0" in part or (os.altsep and os.altsep in part):
            raise UnsafePathError(f"{top}: {part!r:.200} is not a file or folder name inside it")
        path = path / part
        if path.is_symlink():
            raise UnsafePathError(
                f"{path} is a symbolic link (to {os.readlink(path)}): refusing to write through it or remove "
                f"what it points to; remove the link or choose another output directory than {top}"
            )
    resolved, root = path.resolve(), top.resolve()
    if resolved != root and root not in resolved.parents:
        raise UnsafePathError(f"{path} resolves to {resolved}, outside the output directory {root}")
    return path


def remove_owned(out: str | os.PathLike, names: Iterable[str]) -> list[Path]:
    """Remove the command's own entries ``out / name`` (folders with their content, files), nothing else.

    An entry that is a symbolic link is refused (:func:`output_path`), so that ``--force`` never deletes or
    writes into what a link points to; a folder's content is removed without following the links in it.
    Errors are raised, not ignored.

    Returns:
        the entries removed.

    Raises:
        UnsafePathError: an entry is a symbolic link.
        OSError: an entry cannot be removed.
    """
    paths = [output_path(out, name) for name in names]  # every link refused before anything is removed
    removed = []
    for path in paths:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        else:
            continue
        removed.append(path)
    return removed


def refuse_overlap(
    out: str | os.PathLike,
    source: str | os.PathLike,
    owned: Iterable[str],
    *,
    flag: str = "--out",
    source_flag: str = "--data",
) -> None:
    """Refuse an output directory whose writing could touch the command's source, once both are resolved.

    Refused: ``out`` is ``source`` or lies inside it, or one of the entries the command writes or replaces
    (``out / name`` for ``name`` in ``owned``, resolved through any link) is ``source``, lies inside it or
    contains it. An ``out`` holding the source beside the command's own entries (``--out .`` for
    ``--data ./data``) passes.

    Raises:
        UnsafePathError: naming both paths.
    """
    source_path = Path(source).resolve()
    out_path = Path(out).resolve()

    def overlaps(path: Path) -> bool:
        return path == source_path or source_path in path.parents or path in source_path.parents

    touched = [(Path(out) / name).resolve() for name in owned]
    if out_path == source_path or source_path in out_path.parents or any(map(overlaps, touched)):
        raise UnsafePathError(
            f"{flag} {out} overlaps {source_flag} {source} (resolved: {out_path}, {source_path}): choose a "
            "directory outside it"
        )


def refuse_links_inside(out: str | os.PathLike) -> None:
    """Raise :class:`UnsafePathError` naming the first symbolic link found anywhere inside ``out`` (``out``
    itself may be one: it is where the user chose to write). Links are not followed."""
    for folder, dirs, files in os.walk(out, followlinks=False):
        for name in sorted(dirs) + sorted(files):
            path = Path(folder) / name
            if path.is_symlink():
                raise UnsafePathError(
                    f"{path} is a symbolic link inside the output directory {out}; a command never writes "
                    "through one (remove the link, or write into another --out)"
                )
