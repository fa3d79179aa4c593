"""Deprecated alias of :mod:`torchrl_riskworld.experiments.decision_space` (moved there in 0.1; removed in
0.2)."""

from torchrl_riskworld.lazy import alias_module

_moved = alias_module(
    "torchrl_riskworld.evaluation.decision_space", "torchrl_riskworld.experiments.decision_space"
)

if __name__ == "__main__":
    import sys

    from torchrl_riskworld.cli import run_main

    sys.exit(run_main(_moved.main))
