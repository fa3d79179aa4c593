"""Model speed on this machine: eval forward latency and train-step throughput.

Run by hand (not a test) and record the figures in benchmarks/RESULTS.md:

    python benchmarks/bench_model.py            # all figures, defaults below
    python benchmarks/bench_model.py --repeats 5 --train-steps 3

Prints medians over ``--repeats`` timed runs after ``--warmup`` untimed ones.
"""

from __future__ import annotations

import argparse
import platform

import torch
from timing import median_seconds  # benchmarks/timing.py (the script's folder is on sys.path)

from torchrl_riskworld import RiskWorldConfig, RiskWorldLoss, make_dummy_batch, make_riskworld


def eval_latency(cfg: RiskWorldConfig, batch_size: int, repeats: int, warmup: int) -> float:
    model = make_riskworld(cfg).eval()
    td = make_dummy_batch(cfg, batch_size, generator=torch.Generator().manual_seed(0))
    td.set(("objects", "mask"), torch.ones_like(td.get(("objects", "mask"))))  # every candidate valid

    def run():
        with torch.no_grad():
            model(td.clone(False))

    return median_seconds(run, repeats, warmup)


def train_step_time(cfg: RiskWorldConfig, batch_size: int, repeats: int, warmup: int) -> float:
    model = make_riskworld(cfg)
    loss = RiskWorldLoss.from_config(model, cfg)
    optim = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    td = make_dummy_batch(cfg, batch_size, generator=torch.Generator().manual_seed(0))

    def run():
        out = loss(td)
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()

    return median_seconds(run, repeats, warmup)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per figure (median reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs before timing")
    parser.add_argument("--train-steps", type=int, default=5, help="timed train steps per width")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.processor() or platform.machine()}")

    paper = RiskWorldConfig.paper()
    latency = eval_latency(paper, 1, args.repeats, args.warmup)
    print(f"eval forward, paper widths, batch 1 x N={paper.max_objects} (all valid), H={paper.horizon}: "
          f"{latency * 1e3:.1f} ms (median of {args.repeats})")
    for name, cfg in (("tiny", RiskWorldConfig.tiny()), ("paper", paper)):
        seconds = train_step_time(cfg, 64, args.train_steps, 1)
        print(f"train step (fwd+bwd+AdamW), {name} widths, batch 64 x N<={cfg.max_objects}, H={cfg.horizon}: "
              f"{seconds * 1e3:.0f} ms/step = {64 / seconds:.1f} windows/s (median of {args.train_steps})")


if __name__ == "__main__":
    main()
