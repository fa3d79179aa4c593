"""Model speed and memory on this machine: eval forward latency, train-step throughput, peak memory.

Run by hand (not a test) and record the figures in benchmarks/RESULTS.md:

    python benchmarks/bench_model.py            # all figures, defaults below
    python benchmarks/bench_model.py --repeats 5 --train-steps 3
    python benchmarks/bench_model.py --threads 1 --clock cpu   # robust on a shared machine

Prints medians over ``--repeats`` timed runs after ``--warmup`` untimed ones; the train steps of
the two widths are interleaved, one of each per round. The rollout's own figures (against the
bare recurrent bound and TorchRL) are in bench_rollout.py.

Peak memory of a paper-width train step (batch 64): measured in a fresh process, one step after
building the model, loss, optimizer and batch. On a CPU it is the process's peak resident memory
(``VmHWM`` of /proc/self/status, reset just before the step) and its growth over the resident
memory before the step: activations kept for backward, gradients, AdamW's state (created by the
first step) and temporaries, as the allocator holds them. On CUDA it is
``torch.cuda.max_memory_allocated`` (tensors only, no allocator cache).
"""

from __future__ import annotations

import argparse
import multiprocessing
import platform
import statistics
from pathlib import Path

import torch
from timing import CLOCKS, interleaved_seconds, median_seconds, synchronizer  # benchmarks/timing.py

from torchrl_riskworld import RiskWorldConfig, RiskWorldLoss, make_dummy_batch, make_riskworld
from torchrl_riskworld.cli import CommandParser, add_verbose_flag


def eval_latency(cfg: RiskWorldConfig, batch_size: int, repeats: int, warmup: int, clock, device) -> float:
    model = make_riskworld(cfg).eval().to(device)
    td = make_dummy_batch(cfg, batch_size, generator=torch.Generator().manual_seed(0)).to(device)
    td.set(("objects", "mask"), torch.ones_like(td.get(("objects", "mask"))))  # every candidate valid
    sync = synchronizer(device)

    def run():
        with torch.no_grad():
            model(td.clone(False))
        sync()

    return median_seconds(run, repeats, warmup, clock)


def train_step(cfg: RiskWorldConfig, batch_size: int, device):
    """One forward + backward + AdamW step of RiskWorld on a fixed dummy batch: a function doing it."""
    model = make_riskworld(cfg).to(device)
    loss = RiskWorldLoss.from_config(model, cfg)
    optim = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    td = make_dummy_batch(cfg, batch_size, generator=torch.Generator().manual_seed(0)).to(device)
    sync = synchronizer(device)

    def run():
        out = loss(td)
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        sync()

    return run


def _resident_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])  # "VmHWM:   123456 kB"
    raise RuntimeError(f"{field} not in /proc/self/status")


def peak_memory(batch_size: int, device: str, threads: int | None) -> tuple[float, float]:
    """(peak, growth over the memory before the step) [MiB] of one paper-width train step; run in a fresh
    process."""
    if threads:
        torch.set_num_threads(threads)
    step = train_step(RiskWorldConfig.paper(), batch_size, device)
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)
        before = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        step()
        peak = torch.cuda.max_memory_allocated(device)
        return peak / 2**20, (peak - before) / 2**20
    before = _resident_kib("VmRSS")
    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current resident size
    step()
    peak = _resident_kib("VmHWM")
    return peak / 1024, (peak - before) / 1024


def main() -> None:
    parser = CommandParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per figure (median reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs before timing")
    parser.add_argument(
        "--train-steps", type=int, default=5, help="timed train steps per width (interleaved)"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="wall time, or process CPU time (see timing.py)",
    )
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory figure")
    add_verbose_flag(parser)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    clock = CLOCKS[args.clock]
    print(
        f"# torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{platform.processor() or platform.machine()}, "
        f"device {args.device}, clock {args.clock}"
    )

    paper = RiskWorldConfig.paper()
    latency = eval_latency(paper, 1, args.repeats, args.warmup, clock, args.device)
    print(
        f"eval forward, paper widths, batch 1 x N={paper.max_objects} (all valid), H={paper.horizon}: "
        f"{latency * 1e3:.1f} ms (median of {args.repeats})"
    )
    widths = {"tiny": RiskWorldConfig.tiny(), "paper": paper}
    steps = {name: train_step(cfg, 64, args.device) for name, cfg in widths.items()}
    times = interleaved_seconds(steps, args.train_steps, 1, clock)
    for name, cfg in widths.items():
        seconds = statistics.median(times[name])
        print(
            f"train step (fwd+bwd+AdamW), {name} widths, batch 64 x N<={cfg.max_objects}, H={cfg.horizon}: "
            f"{seconds * 1e3:.0f} ms/step = {64 / seconds:.1f} windows/s (median of {args.train_steps})"
        )
    if not args.no_memory:
        with multiprocessing.get_context("spawn").Pool(1) as pool:  # a fresh process: nothing held from above
            peak, growth = pool.apply(peak_memory, (64, args.device, args.threads))
        what = (
            "max_memory_allocated"
            if torch.device(args.device).type == "cuda"
            else "peak resident memory (VmHWM)"
        )
        print(
            f"peak memory, paper-width train step, batch 64: {what} {peak:,.0f} MiB, "
            f"{growth:,.0f} MiB above the memory before the step"
        )


if __name__ == "__main__":
    main()
