"""The evaluation's command line, importable without torch: :class:`EvaluateArgs`, :func:`parse_args`.

``python -m torchrl_riskworld.evaluation --help`` (and a wrong flag) is answered from here before
:mod:`torchrl_riskworld.evaluation.__main__`, which loads the checkpoint and imports torch; the description
is that module's docstring, read from its source.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchrl_riskworld.cli import module_docstring, option, parse_dataclass
from torchrl_riskworld.evaluation.arguments import BenchmarkArgs, ModelArgs
from torchrl_riskworld.evaluation.baselines_args import METHODS

__all__ = ["PROG", "EvaluateArgs", "parse_args"]

PROG = "python -m torchrl_riskworld.evaluation"


@dataclass(kw_only=True)
class EvaluateArgs(BenchmarkArgs, ModelArgs):
    """The evaluation's options; every field is a command-line flag (``--field-name``)."""

    out: Path | None = option(None, "write predictions and metrics.json here")
    baselines: list[str] | None = option(
        None,
        "baselines evaluated next to RiskWorld (default: all, the probe only with scikit-learn; none: "
        "--baselines)",
        nargs="*",
        choices=METHODS,
    )
    compile: bool = option(
        False,
        "torch.compile the model (fullgraph, every candidate slot computed; the first batches wait for the "
        "compiler)",
    )
    int8: bool = option(
        False,
        "run the model int8 dynamically quantised (linear layers and GRU cells; CPU): its accuracy change",
    )


def parse_args(argv: list[str] | None = None) -> EvaluateArgs:
    """An :class:`EvaluateArgs` from the command line ``argv`` (default ``sys.argv[1:]``)."""
    return parse_dataclass(
        EvaluateArgs, argv, prog=PROG, description=module_docstring("torchrl_riskworld.evaluation.__main__")
    )
