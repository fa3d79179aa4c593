"""The benchmarks the generator makes: which scenario types and road families a dataset's plan holds.

- ``default``: RiskBench's four scenario types on all four road families, every manoeuvre family of the
  type modules (docs/data.md, "Manoeuvre families").
- ``lookalike``: only look-alike families (:mod:`~torchrl_riskworld.data.scenarios.lookalike`): a risky
  manoeuvre and its hard negative that start the same way and part at a decision frame t_d. Its
  ``interactive`` clips take the risky branch, its ``non-interactive`` ones the negative branch, so the
  two types hold the same families with the same pre-t_d draws; it has no collision or obstacle clips.

Importable without torch or highway-env (the command's ``--help`` and the dataset checks read it).

Examples:
    >>> benchmark_types("lookalike")
    ('interactive', 'non-interactive')
"""

from __future__ import annotations

from torchrl_riskworld.keys import SCENARIO_TYPES

DEFAULT_BENCHMARK = "default"
LOOKALIKE_BENCHMARK = "lookalike"
#: benchmark -> (scenario types, road families), in the order the plan visits them.
BENCHMARKS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    DEFAULT_BENCHMARK: (tuple(SCENARIO_TYPES), ("highway", "merge", "roundabout", "intersection")),
    LOOKALIKE_BENCHMARK: (("interactive", "non-interactive"), ("highway", "intersection", "roundabout")),
}


def _known(benchmark: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    if benchmark not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {benchmark!r}; known: {', '.join(BENCHMARKS)}")
    return BENCHMARKS[benchmark]


def benchmark_types(benchmark: str) -> tuple[str, ...]:
    """The scenario types a benchmark's datasets hold (each ``clips_per_type`` clips)."""
    return _known(benchmark)[0]


def benchmark_road_families(benchmark: str) -> tuple[str, ...]:
    """The road families a benchmark's plan alternates over."""
    return _known(benchmark)[1]
