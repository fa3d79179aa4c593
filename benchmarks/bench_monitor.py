"""Online-monitor options (issue 17, item 5): per-frame latency of ``RiskMonitor``, float and int8.

Run by hand (not a test) and record the figures in benchmarks/RESULTS.md:

    python benchmarks/bench_monitor.py                          # 64 candidates, paper widths
    python benchmarks/bench_monitor.py --data runs/demo/data    # + the camera's candidate counts of a set

Each figure is one frame of ``rl.transforms.RiskMonitor`` at batch 1 (append the frame, build the
K-frame window, one model call: ``bench_rollout.monitor_step``), on the monitor's default one torch
thread, for three models: float; int8 linear layers
(``modules.quantization.quantize_int8(gru=False)``); int8 linear layers and GRU cells
(``quantize_int8()``). Candidate counts: ``--objects`` (default 64, the paper's N), and with
``--data`` the median and the 95th percentile of camera-detected candidates per frame over the set's
clips (capped at N): what the field-of-view restriction of the live env (its 120° camera's
detections) hands the monitor. Medians over interleaved rounds, so that load hits all alike.

The accuracy change of int8 is measured on a trained checkpoint's test split with the evaluation
command: ``python -m torchrl_riskworld.evaluation --checkpoint C --data D --out O [--int8]``.
"""

from __future__ import annotations

import argparse
import platform
import statistics

import torch
from bench_rollout import monitor_step  # benchmarks/bench_rollout.py
from timing import CLOCKS, interleaved_seconds, median_ratio  # benchmarks/timing.py

from torchrl_riskworld import RiskWorldConfig, keys
from torchrl_riskworld.cli import CommandParser, add_verbose_flag
from torchrl_riskworld.data.clip_format import find_clips, load_clip
from torchrl_riskworld.modules.quantization import quantize_int8

MODELS = {
    "float": None,
    "int8 linear": lambda model: quantize_int8(model, gru=False),
    "int8 linear+GRU": quantize_int8,
}


def camera_counts(data: str, limit: int) -> list[int]:
    """Camera-detected candidates per frame (at most ``limit``) over every clip of a generated set."""
    counts = []
    for directory, _ in find_clips(data):
        clip, _ = load_clip(directory, verify=False)
        detected = clip.get(keys.CLIP_ACTOR_DETECTED, None)
        if detected is None:
            raise SystemExit(
                f"{directory}: no camera detections (oracle perception): --data needs camera clips"
            )
        counts += detected.sum(-1).clamp_max(limit).tolist()
    if not counts:
        raise SystemExit(f"{data}: no clips")
    return counts


def monitor_figures(objects: list[int], *, data: str | None, rounds: int, warmup: int, clock) -> None:
    """Print the monitor's per-frame latency for each model of MODELS at each candidate count (and, with
    ``data``, at that set's median and 95th-percentile camera counts)."""
    cfg = RiskWorldConfig.paper()
    objects = sorted(set(objects))
    if data:
        counts = sorted(camera_counts(data, cfg.max_objects))
        median, p95 = statistics.median(counts), counts[min(len(counts) - 1, int(0.95 * len(counts)))]
        print(
            f"camera-detected candidates per frame in {data}: {len(counts)} frames, mean "
            f"{statistics.fmean(counts):.1f}, median {median:g}, 95th percentile {p95}, max {counts[-1]}"
        )
        objects = sorted(set(objects) | {max(1, int(median)), max(1, p95)})
    torch.manual_seed(0)
    figures = {
        (name, n): monitor_step(cfg, n, warmup + rounds, "cpu", prepare)
        for name, prepare in MODELS.items()
        for n in objects
    }
    times = interleaved_seconds(
        {f"{name} @ {n}": fn for (name, n), fn in figures.items()}, rounds, warmup, clock
    )
    for n in objects:
        for name in MODELS:
            figure = f"{name} @ {n}"
            line = (
                f"monitor, {n} candidates, {name}: {statistics.median(times[figure]) * 1e3:.1f} ms per frame"
            )
            if name != "float":
                line += f" = {median_ratio(times, figure, f'float @ {n}'):.2f} x float"
            print(line)


def main(argv: list[str] | None = None) -> None:
    parser = CommandParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--objects", type=int, nargs="+", default=[64], help="candidate counts (default 64)")
    parser.add_argument("--data", help="a generated set: add its median and 95th-percentile camera counts")
    parser.add_argument("--rounds", type=int, default=30, help="timed rounds (default 30)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls of each figure first")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall", help="wall or process CPU time")
    add_verbose_flag(parser)
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, {platform.processor() or platform.machine()}, monitor on 1 thread")
    monitor_figures(
        args.objects, data=args.data, rounds=args.rounds, warmup=args.warmup, clock=CLOCKS[args.clock]
    )


if __name__ == "__main__":
    main()
