"""The clips of a dataset, one a line: the names ``visualize --clip NAME`` takes, with type, split, critical
frame and whether the clip has rendered frames (which ``visualize`` draws).

    python -m torchrl_riskworld.experiments clips --data runs/demo/data
    python -m torchrl_riskworld.experiments clips --data runs/demo/data --split test --rendered
"""

from __future__ import annotations

import sys
from pathlib import Path

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.experiments.clips_args import parse_args

if __name__ == "__main__":  # python -m: --help and a wrong flag answered before torch is imported
    run_main(parse_args)

from torchrl_riskworld.data.clip_format import find_clips, has_frames


def clip_table(data: str | Path, *, split: str | None = None, rendered: bool = False) -> list[dict]:
    """One row per clip of ``data`` (in path order): ``name``, ``type``, ``split``, ``critical_frame``
    (None without one) and ``rendered`` (the clip stores RGB frames).

    Raises:
        ValueError: no such dataset, no clip (of ``split``); ``IncompleteDatasetError``: an interrupted one.
    """
    rows = [
        {
            "name": annotation.name,
            "type": annotation.scenario_type,
            "split": annotation.split,
            "critical_frame": annotation.critical_frame,
            "rendered": has_frames(path),
        }
        for path, annotation in find_clips(data, split)
    ]
    return [row for row in rows if row["rendered"]] if rendered else rows


def format_table(rows: list[dict]) -> str:
    """The rows of :func:`clip_table` as aligned text, a header first and a count last."""
    header = {
        "name": "clip",
        "type": "type",
        "split": "split",
        "critical_frame": "critical",
        "rendered": "frames",
    }
    cells = [header] + [
        {
            **row,
            "critical_frame": "-" if row["critical_frame"] is None else str(row["critical_frame"]),
            "rendered": "rendered" if row["rendered"] else "none",
        }
        for row in rows
    ]
    widths = {key: max(len(str(cell[key])) for cell in cells) for key in header}
    lines = ["  ".join(f"{str(cell[key]):<{widths[key]}}" for key in header).rstrip() for cell in cells]
    drawable = sum(row["rendered"] for row in rows)
    return "\n".join([*lines, f"{len(rows)} clip(s), {drawable} with rendered frames"])


def main(argv: list[str] | None = None) -> int:
    """The command line: prints the table; returns 0 (a user error raises: ``cli.run_main``)."""
    args = parse_args(argv)
    print(format_table(clip_table(args.data, split=args.split, rendered=args.rendered)))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
