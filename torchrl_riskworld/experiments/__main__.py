"""One entry point for the experiment layer: ``python -m torchrl_riskworld.experiments COMMAND [options]``.

python -m torchrl_riskworld.experiments demo --out runs/demo
python -m torchrl_riskworld.experiments train --data runs/demo/data --out runs/tiny --preset tiny
python -m torchrl_riskworld.experiments clips --data runs/demo/data
python -m torchrl_riskworld.experiments analysis --help
"""

from __future__ import annotations

import difflib
import sys
from importlib import import_module

from torchrl_riskworld.cli import run_main

#: Command name -> (module of this package, what it does).
COMMANDS = {
    "demo": ("demo", "the main job end to end on a small default: generate, train, evaluate, print Table 2"),
    "train": ("train", "the training recipe (single process or torchrun DDP)"),
    "analysis": (
        "analysis",
        "horizon Brier, temporal separation, distance bins, threshold sweep of a checkpoint",
    ),
    "calibration": ("calibration", "temperature scaling on val, reliability and rollout-spread analysis"),
    "decision-space": ("decision_space", "t-SNE of the decision states (Figure 5)"),
    "planning": ("planning", "closed-loop planning study: selectors in front of an IDM/MOBIL ego"),
    "visualize": ("visualize", "per-clip risk views, panels and animations"),
    "clips": ("clips", "the clip names of a dataset (visualize --clip NAME), with type, split and frames"),
}
#: Command name -> module of this package whose ``parse_args(argv)`` reads its command line without importing
#: torch: ``--help`` and a wrong flag are answered before the command's own imports.
ARGUMENTS = {
    "demo": "demo_args",
    "train": "train_args",
    "analysis": "analysis_args",
    "calibration": "calibration_args",
    "decision-space": "decision_space_args",
    "visualize": "visualize_args",
    "planning": "planning_args",
    "clips": "clips_args",
}
_PROG = "python -m torchrl_riskworld.experiments"


def usage() -> str:
    """The command list ``--help`` prints."""
    width = max(map(len, COMMANDS))
    lines = [f"usage: {_PROG} COMMAND [options]   ({_PROG} COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run ``COMMAND``'s ``main`` on the remaining arguments; exit status 2 for an unknown command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        close = difflib.get_close_matches(name, COMMANDS, n=1)
        guess = f"; did you mean {close[0]!r}?" if close else ""
        print(f"{_PROG}: error: unknown command {name!r}{guess} (see {_PROG} --help)", file=sys.stderr)
        return 2
    if name in ARGUMENTS:  # parsed twice (here, then by the command): cheap, and nothing runs in between
        run_main(import_module(f"torchrl_riskworld.experiments.{ARGUMENTS[name]}").parse_args, rest)
    module = import_module(f"torchrl_riskworld.experiments.{COMMANDS[name][0]}")
    result = run_main(module.main, rest, prog=f"{_PROG} {name}", failures=getattr(module, "FAILURES", ()))
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
