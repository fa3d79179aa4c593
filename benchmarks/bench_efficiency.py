"""Issue 17's figures, each a ratio measured in this one run: FLOP efficiency of the forward and the train
step.

Run by hand (not a test) and record the figures in benchmarks/RESULTS.md:

    python benchmarks/bench_efficiency.py              # every figure at 1 and 2 threads (a few minutes)
    python benchmarks/bench_efficiency.py --quick      # fewer rounds, train batch 16 (about a minute)
    python benchmarks/bench_efficiency.py --threads 1 --clock cpu   # one thread, robust on a shared machine
    python benchmarks/bench_efficiency.py --device cuda --threads 1 --no-data --no-monitor   # a GPU

FLOPs come from ``torch.utils.flop_counter`` (matmuls; elementwise work counts as none); rates are FLOPs
over seconds. For each thread count the script times, interleaved round by round (timing.py), a dense
2048³ GEMM (the peak), the bound (H = 60 steps of ``GRUCell(64 -> 256)`` over 512 rows), the eval
forward at paper widths on 8 frames × 64 candidates, all valid and a quarter valid (with
``--compile-loop`` also with the rollout's loop compiled), and, in rounds of their own next to the GEMM,
a paper-width train step (forward + backward + AdamW). Every ratio is the median of its per-round
ratios, so that a change of load on a shared machine hits numerator and denominator alike. Last, at tiny
widths and the largest thread count: window building per batch of 64; and at every thread count,
interleaved, an epoch of train steps with the windows built in series, with them prefetched
(``data.Prefetcher``), built in a worker process (a forked ``DataLoader`` worker; anchors drawn in the
caller), and from ready batches (compute alone), each also against compute alone at the largest count
(torch's default). Then the online monitor's per-frame latency, float and int8, at 2, 5 and 64 candidates
(and, with ``--data``, at a generated set's camera-detected counts): ``bench_monitor.py``'s figures.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time

import torch
from timing import CLOCKS, interleaved_seconds, median_ratio, synchronizer  # benchmarks/timing.py
from torch.utils.flop_counter import FlopCounterMode

from torchrl_riskworld import RiskWorldConfig, RiskWorldLoss, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.cli import CommandParser, add_verbose_flag

GEMM_N = 2048
ROWS, OBJECTS = 8, 64  # frames × candidates of the eval forward: 512 rows


def _addmm_inplace_flops(self_shape, a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
    return 2 * a_shape[0] * a_shape[1] * b_shape[1]  # as flop_counter's addmm: the matmul, not the add


def flops(fn) -> int:
    """The FLOPs ``torch.utils.flop_counter`` counts in one call of ``fn`` (and in-place ``addmm_``, which it
    skips)."""
    with FlopCounterMode(
        display=False, custom_mapping={torch.ops.aten.addmm_: _addmm_inplace_flops}
    ) as counter:
        fn()
    return counter.get_total_flops()


def gemm(device="cpu"):
    a, b = (torch.randn(GEMM_N, GEMM_N, device=device) for _ in range(2))
    out, sync = torch.empty(GEMM_N, GEMM_N, device=device), synchronizer(device)

    def run():
        torch.mm(a, b, out=out)
        sync()

    return run


def bound(cfg: RiskWorldConfig, device="cpu"):
    """H steps of the bare GRUCell(Z -> D_h) over the eval forward's rows, no gradients."""
    cell = torch.nn.GRUCell(cfg.state_dim, cfg.belief_dim, device=device)
    z, sync = torch.randn(cfg.horizon, ROWS * OBJECTS, cfg.state_dim, device=device), synchronizer(device)

    def run():
        with torch.no_grad():
            h = z.new_zeros(z.shape[1], cfg.belief_dim)
            for z_k in z:
                h = cell(z_k, h)
        sync()

    return run


def eval_forward(cfg: RiskWorldConfig, valid: int, model=None, device="cpu"):
    """The paper-width eval forward on 8 frames × 64 candidates, the first ``valid`` of each frame valid (of
    ``model``, default a fresh paper-width model, on ``device``)."""
    torch.manual_seed(0)
    model = (make_riskworld(cfg).eval() if model is None else model).to(device)
    td = make_dummy_batch(cfg, ROWS, num_objects=OBJECTS, generator=torch.Generator().manual_seed(0))
    mask = torch.zeros(ROWS, OBJECTS, dtype=torch.bool)
    mask[:, :valid] = True
    td.set(keys.OBJECT_MASK, mask)
    td, sync = td.to(device), synchronizer(device)

    def run():
        with torch.no_grad():
            model(td.clone(False))
        sync()

    return run


def train_step(cfg: RiskWorldConfig, batch_size: int, batch=None, device="cpu"):
    """One forward + backward + AdamW step on a fixed dummy batch (or on the batch given at each call), on
    ``device``."""
    torch.manual_seed(0)
    model = make_riskworld(cfg).to(device)
    loss = RiskWorldLoss.from_config(model, cfg)
    optim = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    fixed = make_dummy_batch(cfg, batch_size, generator=torch.Generator().manual_seed(0)).to(device)
    sync = synchronizer(device)

    def run(td=None):
        out = loss(fixed if td is None else td.to(device))
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        sync()

    return run


def _rate_ratio(times, work: dict[str, int], a: str, b: str) -> float:
    """Median over rounds of (FLOP rate of a) / (FLOP rate of b)."""
    return (work[a] / work[b]) * median_ratio(times, b, a)


def model_figures(args, threads: int, clock) -> None:
    torch.set_num_threads(threads)
    cfg, device = RiskWorldConfig.paper(), torch.device(args.device)
    fns = {
        "gemm": gemm(device),
        "bound": bound(cfg, device),
        "eval all": eval_forward(cfg, OBJECTS, device=device),
        "eval quarter": eval_forward(cfg, OBJECTS // 4, device=device),
    }
    work = {name: flops(fn) for name, fn in fns.items()}
    if args.compile_loop:  # the rollout's H-step loop through inductor (fused elementwise kernels)
        torch.manual_seed(0)
        compiled = make_riskworld(cfg).eval()
        compiled.rollout.compile_loop(dynamic=True)
        for valid in (OBJECTS, OBJECTS // 4):
            fns[f"compiled loop {valid}"] = eval_forward(cfg, valid, compiled, device)
            fns[f"compiled loop {valid}"]()  # compiles (about a minute on this CPU), untimed
    times = interleaved_seconds(fns, args.rounds, 1, clock)
    ms = {name: statistics.median(t) * 1e3 for name, t in times.items()}
    peak = work["gemm"] / (ms["gemm"] / 1e3) / 1e9
    print(f"\n## {threads} thread(s)" + ("" if device.type == "cpu" else f", {device}"))
    print(f"GEMM {GEMM_N}^3 peak: {peak:.1f} GFLOP/s ({ms['gemm']:.1f} ms)")
    print(
        f"bound (60 x GRUCell(64->256) over 512 rows): {work['bound'] / 1e9:.2f} GFLOP, {ms['bound']:.1f} "
        "ms, "
        f"{_rate_ratio(times, work, 'bound', 'gemm'):.1%} of GEMM peak"
    )
    print(
        f"eval forward, all valid: {work['eval all'] / 1e9:.2f} GFLOP = "
        f"{work['eval all'] / work['bound']:.2f} x "
        f"bound's, {ms['eval all']:.1f} ms = {median_ratio(times, 'eval all', 'bound'):.2f} x bound's time: "
        f"FLOP rate {_rate_ratio(times, work, 'eval all', 'bound'):.3f} of the bound's (target >= 0.95), "
        f"{_rate_ratio(times, work, 'eval all', 'gemm'):.1%} of GEMM peak"
    )
    print(
        f"eval forward, quarter valid: {ms['eval quarter']:.1f} ms; quarter / all "
        f"{median_ratio(times, 'eval quarter', 'eval all'):.3f} (target <= 0.35); FLOPs quarter / all "
        f"{work['eval quarter'] / work['eval all']:.3f}"
    )
    if args.compile_loop:
        print(
            "eval forward, rollout loop compiled (compile_loop): all valid "
            f"{ms[f'compiled loop {OBJECTS}']:.1f} ms = "
            f"{median_ratio(times, f'compiled loop {OBJECTS}', 'eval all'):.2f} x eager; quarter / all "
            f"{median_ratio(times, f'compiled loop {OBJECTS // 4}', f'compiled loop {OBJECTS}'):.3f}"
        )
    if args.no_train:
        return
    step = train_step(cfg, args.train_batch, device=device)
    work["train"] = flops(step)  # forward + backward (AdamW's elementwise work counts as none)
    times = interleaved_seconds({"gemm": fns["gemm"], "train": step}, args.train_rounds, 1, clock)
    seconds = statistics.median(times["train"])
    print(
        f"train step, paper widths, batch {args.train_batch}: {work['train'] / 1e9:.1f} GFLOP "
        f"({work['train'] / work['eval all']:.2f} x the eval forward's), {seconds * 1e3:.0f} ms = "
        f"{args.train_batch / seconds:.1f} windows/s, {_rate_ratio(times, work, 'train', 'gemm'):.1%} of "
        "GEMM peak "
        "(target >= 65 %)"
    )


def data_figures(args, thread_counts: list[int], clock) -> None:
    from torchrl_riskworld.data import ClipDataset, Prefetcher
    from torchrl_riskworld.runtime import intra_op_threads
    from torchrl_riskworld.testing import make_dummy_dataset

    # As the training recipe without a feature cache (its default): no world features.
    cfg, batch_size, steps = (
        RiskWorldConfig.tiny().replace(use_world_features=False, batch_size=64),
        64,
        args.epoch_steps,
    )
    with tempfile.TemporaryDirectory() as root:
        make_dummy_dataset(root, per_split=2, num_frames=60, num_actors=cfg.max_objects)
        data = ClipDataset.from_config(root, cfg, split="train", seed=0, progress=False)
        step = train_step(cfg, batch_size)
        ready = [data.sample(batch_size) for _ in range(steps)]

        def compute():
            for batch in ready:
                step(batch)

        def serial():
            for _ in range(steps):
                step(data.sample(batch_size))

        def prefetched():
            with Prefetcher((data.sample(batch_size) for _ in range(steps)), depth=2) as batches:
                for batch in batches:
                    step(batch)

        def in_a_process():
            # Anchors drawn here, windows built in a forked DataLoader worker and sent back as one
            # consolidated shared-memory TensorDict.
            draws = torch.Generator().manual_seed(0)
            anchors = (torch.randint(len(data), (batch_size,), generator=draws) for _ in range(steps))
            loader = torch.utils.data.DataLoader(
                _AnchorWindows(data),
                sampler=anchors,
                batch_size=None,
                num_workers=1,
                collate_fn=_same,
                multiprocessing_context="fork",
                prefetch_factor=2,
            )
            for batch in loader:
                step(batch)

        def at(threads, fn):
            def run():
                with intra_op_threads(threads):
                    fn()

            return run

        with intra_op_threads(max(thread_counts)):
            build = statistics.median(
                _seconds(lambda: data.sample(batch_size), clock) for _ in range(2 * steps)
            )
        epochs = {"compute": compute, "serial": serial, "prefetch": prefetched, "process": in_a_process}
        times = interleaved_seconds(
            {f"{name} @ {t}": at(t, fn) for t in thread_counts for name, fn in epochs.items()},
            args.rounds,
            1,
            clock,
        )
    print(f"\n## data, tiny widths, batch {batch_size}, epochs of {steps} steps")
    print(f"window building: {build * 1e3:.1f} ms per batch at {max(thread_counts)} thread(s)")
    default = f"compute @ {max(thread_counts)}"  # torch's default: a thread per core
    for t in thread_counts:
        compute_ms = statistics.median(times[f"compute @ {t}"]) / steps * 1e3
        print(
            f"{t} thread(s): train step alone {compute_ms:.1f} ms; epoch, windows built in series / compute "
            f"alone: {median_ratio(times, f'serial @ {t}', f'compute @ {t}'):.2f}; prefetched / compute "
            f"alone: {median_ratio(times, f'prefetch @ {t}', f'compute @ {t}'):.2f} (target <= 1.1); built "
            f"in a worker process / compute alone: "
            f"{median_ratio(times, f'process @ {t}', f'compute @ {t}'):.2f}; "
            f"prefetched / compute alone at {max(thread_counts)} thread(s): "
            f"{median_ratio(times, f'prefetch @ {t}', default):.2f}"
        )


class _AnchorWindows(torch.utils.data.Dataset):
    """A DataLoader dataset whose items are the windows at a batch of anchors (drawn by the caller)."""

    def __init__(self, data):
        self.data = data

    def __getitem__(self, anchor):
        return self.data.windows(anchor).consolidate(share_memory=True)

    def __len__(self) -> int:
        return len(self.data)


def _same(batch):
    return batch


def _seconds(fn, clock) -> float:
    start = clock()
    fn()
    return clock() - start


def main() -> None:
    parser = CommandParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="3 rounds, train batch 16, 2 train rounds")
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts (default 1 2)"
    )
    parser.add_argument("--rounds", type=int, default=9, help="interleaved rounds of the forward figures")
    parser.add_argument("--train-batch", type=int, default=64, help="windows per paper-width train step")
    parser.add_argument("--train-rounds", type=int, default=3, help="interleaved rounds of the train step")
    parser.add_argument("--epoch-steps", type=int, default=20, help="train steps per tiny-width epoch")
    parser.add_argument(
        "--clock", choices=sorted(CLOCKS), default="wall", help="wall, or process CPU (1 thread)"
    )
    parser.add_argument(
        "--device",
        default="cpu",
        help="device of the GEMM, bound, forward and train-step figures (e.g. cuda; the data and monitor "
        "figures stay on the CPU)",
    )
    parser.add_argument("--no-train", action="store_true", help="skip the paper-width train step")
    parser.add_argument(
        "--compile-loop",
        action="store_true",
        help="also time the eval forward with the rollout loop compiled (compile_loop; compiles first)",
    )
    parser.add_argument("--no-data", action="store_true", help="skip the tiny-width data figures")
    parser.add_argument(
        "--no-monitor", action="store_true", help="skip the monitor figures (bench_monitor.py)"
    )
    parser.add_argument(
        "--data", help="a generated set: also time the monitor at its camera-detected candidate counts"
    )
    add_verbose_flag(parser)
    args = parser.parse_args()
    if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: no CUDA device here")
    if args.quick:
        args.rounds, args.train_batch, args.train_rounds, args.epoch_steps = 3, 16, 2, 10
    clock = CLOCKS[args.clock]
    print(
        f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}, clock {args.clock}, rounds {args.rounds}"
    )
    for threads in args.threads:
        model_figures(args, threads, clock)
    if not args.no_data:
        data_figures(args, sorted(set(args.threads)), clock)
    if not args.no_monitor:
        from bench_monitor import monitor_figures  # benchmarks/bench_monitor.py

        print("\n## online monitor (item 5), paper widths, batch 1, its one thread")
        monitor_figures([2, 5, 64], data=args.data, rounds=3 * args.rounds, warmup=3, clock=clock)


if __name__ == "__main__":
    main()
