"""The one timing rule of the benchmarks: the median of repeated runs after untimed warm-up runs.

For comparisons (ratios) on a shared machine, :func:`interleaved_seconds` times every candidate
in turn, round after round, so that a change of load hits all of them alike, and
:func:`median_ratio` takes the median of the per-round ratios.

Clocks (``--clock`` of the scripts): ``wall`` is ``time.perf_counter``; ``cpu`` is
``time.process_time``, the CPU time of the whole process. With one torch thread the CPU clock is
the compute time itself, whatever share of the cores other people's processes take; with more
threads it also counts OpenMP workers spin-waiting, so read it with ``--threads 1`` only.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.process_time}


def median_seconds(
    fn, repeats: int, warmup: int = 1, clock: Callable[[], float] = time.perf_counter
) -> float:
    """Median seconds of ``fn()`` on ``clock`` over ``repeats`` runs, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append(clock() - start)
    return statistics.median(times)


def interleaved_seconds(
    fns: dict[str, Callable[[], object]],
    rounds: int,
    warmup: int = 1,
    clock: Callable[[], float] = time.perf_counter,
) -> dict[str, list[float]]:
    """Seconds of each ``fn()`` per round: ``warmup`` untimed calls of each, then ``rounds`` rounds timing
    each once, in turn.

    Round r starts at the r-th function (the order rotates), so that no function always runs
    right after the same other one (whose memory and cache state it would inherit).
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    names = list(fns)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        shift = r % len(names)
        for name in names[shift:] + names[:shift]:
            times[name].append(median_seconds(fns[name], 1, 0, clock))
    return times


def median_ratio(times: dict[str, list[float]], numerator: str, denominator: str) -> float:
    """Median over rounds of ``times[numerator][r] / times[denominator][r]``."""
    return statistics.median(a / b for a, b in zip(times[numerator], times[denominator], strict=True))


def synchronizer(device) -> Callable[[], None]:
    """A function that waits for the device's queued work (CUDA), or does nothing (CPU): call it inside timed
    code."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return lambda: torch.cuda.synchronize(device)
    return lambda: None
