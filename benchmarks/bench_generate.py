"""Clip generation speed: clips per minute for one worker, with and without rendering.

Run by hand and record the figures in benchmarks/RESULTS.md:

    python benchmarks/bench_generate.py --clips-per-type 3

Each scenario type on each road family, one process, the same seeds for both settings;
rejected scenes (redrawn by the generator) are part of the cost.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

from torchrl_riskworld import keys
from torchrl_riskworld.cli import CommandParser, add_verbose_flag
from torchrl_riskworld.data.scenarios.episode import generate_clip
from torchrl_riskworld.data.scenarios.roads import FAMILIES, LAYOUTS


def main() -> None:
    parser = CommandParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clips-per-type", type=int, default=3, help="clips per type and family")
    add_verbose_flag(parser)
    args = parser.parse_args()
    for render in (False, True):
        seconds, frames, attempts = defaultdict(float), defaultdict(int), defaultdict(int)
        for family in FAMILIES:
            for scenario_type in keys.SCENARIO_TYPES:
                for seed in range(args.clips_per_type):
                    layout = LAYOUTS[family][seed % len(LAYOUTS[family])]
                    start = time.perf_counter()
                    clip, annotation = generate_clip(scenario_type, layout, seed, render=render)
                    seconds[scenario_type] += time.perf_counter() - start
                    frames[scenario_type] += clip.batch_size[0]
                    attempts[scenario_type] += annotation.extra["attempts"]
        n = args.clips_per_type * len(FAMILIES)
        total = sum(seconds.values())
        print(f"render={render}: {60 * n * len(keys.SCENARIO_TYPES) / total:.1f} clips/min/worker overall")
        for scenario_type in keys.SCENARIO_TYPES:
            print(
                f"  {scenario_type:16s} {60 * n / seconds[scenario_type]:6.1f} clips/min, "
                f"{frames[scenario_type] / n:5.0f} frames/clip, {attempts[scenario_type] / n:.1f} scenes "
                "drawn per clip"
            )


if __name__ == "__main__":
    main()
