"""Deprecated alias of :mod:`torchrl_riskworld.experiments.calibration` (moved there in 0.1; removed in
0.2)."""

from torchrl_riskworld.lazy import alias_module

_moved = alias_module("torchrl_riskworld.evaluation.calibration", "torchrl_riskworld.experiments.calibration")

if __name__ == "__main__":
    import sys

    from torchrl_riskworld.cli import run_main

    sys.exit(run_main(_moved.main))
