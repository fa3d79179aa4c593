"""The RiskBench export's command line, importable without torch: :class:`ExportArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.data.export_riskbench --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.data.export_riskbench`, which writes the export and imports torch and tensordict.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import option, parse_dataclass
from torchrl_riskworld.data.clip_annotation import SPLITS

__all__ = ["MANIFEST_FILE", "PROG", "ExportArgs", "parse_args"]

#: The export's own record in ``--out`` (not a RiskBench file): the source dataset and each scenario's split.
MANIFEST_FILE = "riskworld_export.json"


DESCRIPTION = """\
Write a generated dataset (DIR/clips/{type}/{name}/ plus its GT_risk/, GT_critical_point/ and behavior/
metadata) in RiskBench's own layout, in CARLA's left-handed frame (y negated, yaw = -degrees(heading)):

  OUT/{type}/{basic}/variant_scenario/{variant}/   one clip (scenario key = basic_variant = the clip name)
      actors_data/%08d.json  ego_data/%08d.json    per clip frame (the clip's frame numbers)
      actor_attribute.json  bbox.json              ego_id, interactor_id; the actors a camera lists
      collision_frame.json | obstacle_info.json    collision | obstacle clips
  OUT/GT_risk/ OUT/GT_critical_point/ OUT/behavior/   the generator's entries of the exported clips
  OUT/riskworld_export.json                        the source, each scenario's split, look-alike decisions

bbox.json lists the detected actors (clips with perception keys), else those with a visible box; a clip
without any box (--no-render) lists every present actor with a [0, 0, 0, 0] box. No rgb/ folder is written.
Read it back: torchrl_riskworld.data.riskbench.iter_riskbench(OUT, OUT)."""


PROG = "python -m torchrl_riskworld.data.export_riskbench"
EPILOG = (
    "example:\n  python -m torchrl_riskworld.data.export_riskbench --data data/small "
    "--out data/small-riskbench --split test"
)


@dataclass(kw_only=True)
class ExportArgs:
    """The export command's options; every field is a command-line flag (``--field-name``)."""

    data: Path = option(help="the dataset (data.generate --out DIR)", metavar="DIR")
    out: Path = option(help="where to write (new or empty)", metavar="OUT")
    split: list[str] | None = option(
        None,
        f"export only the clips of these splits ({', '.join(SPLITS)}; default: every clip)",
        nargs="+",
        choices=SPLITS,
        metavar="S",
    )
    force: bool = option(
        False,
        "replace a previous export in a non-empty OUT (its type and metadata folders and "
        f"{MANIFEST_FILE}; nothing else there is touched)",
    )
    progress: bool = option(True, "progress bar (--no-progress: none)")


def parse_args(argv: list[str] | None = None) -> ExportArgs:
    """An :class:`ExportArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(ExportArgs, argv, prog=PROG, description=DESCRIPTION, epilog=EPILOG)
