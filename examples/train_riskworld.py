"""Train RiskWorld with the paper's recipe on a RiskBench-like dataset.

    python examples/train_riskworld.py --data runs/demo/data --out runs/train             # paper recipe
    python examples/train_riskworld.py --data runs/demo/data --out runs/tiny --preset tiny  # ~1 min on CPU
    python examples/train_riskworld.py ... --resume                                      # continue last.pt
    python examples/train_riskworld.py ... --overwrite                                   # replace OUT's run
    python examples/train_riskworld.py ... --device cuda --amp bf16                      # GPU, bf16 autocast
    torchrun --nproc_per_node=2 examples/train_riskworld.py ...                          # DDP (docs/training.md)

The recipe itself (AdamW, auxiliary warm-up, per-epoch validation choosing η, best/last
checkpoints, TorchRL logger, distributed training under torchrun) is
:func:`torchrl_riskworld.training.main`; every field of
:class:`torchrl_riskworld.training.TrainArgs` is a flag (``--help``). Then evaluate with
``python -m torchrl_riskworld.evaluation --checkpoint OUT/best.pt --data DIR --split test --out DIR``.
"""

from torchrl_riskworld.cli import run_main
from torchrl_riskworld.training import (  # noqa: F401 (re-exported)
    NonFiniteTrainingError,
    TrainArgs,
    main,
    make_config,
    parse_args,
)

if __name__ == "__main__":
    # A user error (no such --data, a bad option, a checkpoint in --out): one line, exit status 2;
    # NaN/inf stopping training: one line naming the step and clips, exit status 1; --debug: tracebacks.
    print(run_main(main, failures=(NonFiniteTrainingError,)))
