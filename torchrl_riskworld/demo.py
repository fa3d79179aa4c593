"""The main job end to end on a small default: generate a RiskBench-like set, evaluate, print the table.

    python -m torchrl_riskworld.demo --out runs/demo [--seed 0] [--clips-per-type 12]

Generates the set (resumable: rerun to complete an interrupted run), runs the rule-based
baselines on the map-held-out test split and writes ``OUT/metrics.json`` as
``{method: {type: {...}, "all": {"f1": ...}}}``. Training and evaluating RiskWorld itself joins
this job with the training recipe; until then the demo says so.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from torchrl_riskworld.data.generate import generate, stats
from torchrl_riskworld.evaluation.baselines import BASELINES, predict, score
from torchrl_riskworld.evaluation.report import riskbench_table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m torchrl_riskworld.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory (default runs/demo)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--clips-per-type", type=int, default=12, help="clips per scenario type (default 12)")
    parser.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1), help="generation workers")
    parser.add_argument("--render", action=argparse.BooleanOptionalAction, default=False,
                        help="also store RGB frames (default: off; the baselines do not read them)")  # fmt: skip
    args = parser.parse_args(argv)
    data = args.out / "data"
    print(f"1/3 generating {args.clips_per_type} clips per type in {data} ...")
    generate(data, args.clips_per_type, args.seed, workers=args.workers, render=args.render)
    print(stats(data))
    print("\n2/3 training RiskWorld: not yet available in this version (the training recipe is the next step).")
    print("\n3/3 evaluating on the map-held-out test split ...")
    results = {}
    for baseline in BASELINES.values():
        results[baseline.name] = score(predict(baseline, data, split="test"), data)
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / ".metrics.json.tmp"
    tmp.write_text(json.dumps(results, indent=1, sort_keys=True))
    os.replace(tmp, args.out / "metrics.json")
    print(riskbench_table(results))
    print(f"\nmetrics: {args.out / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
