"""Eager against ``torch.compile``: the eval forward at tiny and paper widths, and the time to compile.

Run by hand (not a test) and record the figures in benchmarks/RESULTS.md:

    python benchmarks/bench_compile.py                       # tiny and paper widths, defaults below
    python benchmarks/bench_compile.py --widths tiny --threads 1 --clock cpu   # robust on a shared machine
    python benchmarks/bench_compile.py --device cuda --mode reduce-overhead    # CUDA graphs on a GPU

Three forwards of one model (eval mode, ``set_exploration_type(DETERMINISTIC)``: the means, no
gradients) on the same batch: ``packed`` (the default eager path: compute follows the valid
candidates), ``dense`` (eager, every candidate slot computed and masked: what gets compiled) and
``compiled`` (``RiskWorldModel.compile()``: ``torch.compile(fullgraph=True)`` of the dense path,
inductor). Two batches per width: every candidate valid, and a quarter valid (the first N/4 of
each row), where the dense path pays for the padding the packed one skips. Times are medians over
``--rounds`` interleaved rounds (timing.py); the compile time is the wall time of the first call.
The largest output difference of compiled from packed is printed as a check.
"""

from __future__ import annotations

import argparse
import copy
import platform
import statistics
import time

import torch
from timing import CLOCKS, interleaved_seconds, median_ratio, synchronizer  # benchmarks/timing.py
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.cli import CommandParser, add_verbose_flag

#: width -> (config, batch size): the paper batch is bench_rollout.py's (8 frames × 64 candidates).
WIDTHS = {"tiny": (RiskWorldConfig.tiny, 64), "paper": (RiskWorldConfig.paper, 8)}


def _batch(cfg: RiskWorldConfig, batch_size: int, valid: int, device) -> object:
    td = make_dummy_batch(cfg, batch_size, generator=torch.Generator().manual_seed(0))
    mask = torch.zeros(batch_size, cfg.max_objects, dtype=torch.bool)
    mask[:, :valid] = True
    td.set(keys.OBJECT_MASK, mask)
    return td.to(device)


def bench_width(name: str, args, clock) -> None:
    make_cfg, batch_size = WIDTHS[name]
    cfg = make_cfg()
    device = torch.device(args.device)
    torch.manual_seed(0)
    packed = make_riskworld(cfg).eval().to(device)
    dense = copy.deepcopy(packed).set_dense(True)
    compiled = copy.deepcopy(packed)
    kwargs = {} if args.mode == "default" else {"mode": args.mode}
    compiled.compile(**kwargs)
    sync = synchronizer(device)
    N = cfg.max_objects
    for valid in (N, max(1, N // 4)):
        td = _batch(cfg, batch_size, valid, device)

        def forward(model, td=td):
            def run():
                with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                    out = model(td.clone(False))
                sync()
                return out

            return run

        started = time.perf_counter()
        first = forward(
            compiled
        )()  # compiles at the first batch; the second has the same shape (no recompile)
        first_call = time.perf_counter() - started
        reference = forward(packed)()
        diff = max(
            float((first.get(key) - reference.get(key)).abs().nan_to_num().max())
            for key in (keys.RISK_LOGIT, keys.PRED_XY, keys.PRED_DIST, keys.CURVE_LOGIT, keys.BELIEF)
        )
        runs = {"packed": forward(packed), "dense": forward(dense), "compiled": forward(compiled)}
        times = interleaved_seconds(runs, args.rounds, args.warmup, clock)
        what = f"{name} widths, batch {batch_size} x N={N} ({valid} valid), H={cfg.horizon}"
        print(f"{what}: first compiled call {first_call:.1f} s (wall); max |compiled - packed| {diff:.1e}")
        for label in runs:
            print(f"  {label:>8}: {statistics.median(times[label]) * 1e3:9.2f} ms")
        print(
            f"  compiled / packed {median_ratio(times, 'compiled', 'packed'):.2f}x, "
            f"compiled / dense {median_ratio(times, 'compiled', 'dense'):.2f}x, "
            f"dense / packed {median_ratio(times, 'dense', 'packed'):.2f}x (medians of per-round ratios)"
        )


def main() -> None:
    parser = CommandParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--widths", nargs="+", choices=list(WIDTHS), default=list(WIDTHS), help="model widths"
    )
    parser.add_argument("--rounds", type=int, default=7, help="interleaved timed rounds (medians reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs of each forward before timing")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="wall time, or process CPU time (see timing.py)",
    )
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    parser.add_argument(
        "--mode",
        default="default",
        choices=("default", "reduce-overhead", "max-autotune"),
        help="torch.compile mode (reduce-overhead: CUDA graphs on a GPU)",
    )
    add_verbose_flag(parser)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(
        f"# torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{platform.processor() or platform.machine()}, "
        f"device {args.device}, clock {args.clock}, compile mode {args.mode}"
    )
    for name in args.widths:
        bench_width(name, args, CLOCKS[args.clock])


if __name__ == "__main__":
    main()
