"""The benchmarks the generator makes: which scenario types and road families a dataset's plan holds.

- ``default``: RiskBench's four scenario types on all four road families, every manoeuvre family of the
  type modules (docs/data.md, "Manoeuvre families").
- ``lookalike``: only look-alike families (:mod:`~torchrl_riskworld.data.scenarios.lookalike`,
  :mod:`~torchrl_riskworld.data.scenarios.lookalike_obstacle`): a risky behaviour and its hard negative that
  start the same way and part at a decision frame t_d. Its ``interactive`` and ``obstacle`` clips take the
  risky branch, its ``non-interactive`` ones the negative branch (twice as many: one twin per risky clip),
  so the types hold the same families with the same pre-t_d draws; it has no collision clips.

Importable without torch or highway-env (the command's ``--help`` and the dataset checks read it).

A non-default dataset's ``manifest.json`` records the road families its plan alternated over
(``road_families``), so a set written before a family joined its benchmark is still checked against
its own plan (:func:`manifest_road_families`), and whether its plan pairs clips (``pairs``,
:func:`manifest_paired`): a look-alike set's i-th risky and i-th negative clip are one scene's two
branches.

Examples:
    >>> benchmark_types("lookalike")
    ('interactive', 'obstacle', 'non-interactive')
    >>> manifest_types({"benchmark": "lookalike", "pairs": True})  # written before the obstacle family
    ('interactive', 'non-interactive')
    >>> manifest_road_families({"benchmark": "lookalike"})
    ('highway', 'intersection')
    >>> manifest_paired({"benchmark": "lookalike", "pairs": True}), manifest_paired({"seed": 0})
    (True, False)
"""

from __future__ import annotations

from torchrl_riskworld.keys import SCENARIO_TYPES

DEFAULT_BENCHMARK = "default"
LOOKALIKE_BENCHMARK = "lookalike"
#: benchmark -> (scenario types, road families), in the order the plan visits them.
BENCHMARKS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    DEFAULT_BENCHMARK: (tuple(SCENARIO_TYPES), ("highway", "merge", "roundabout", "intersection")),
    LOOKALIKE_BENCHMARK: (
        ("interactive", "obstacle", "non-interactive"),
        ("highway", "intersection", "roundabout"),
    ),
}
#: benchmark -> risky type -> the road families its pairs take in turn, where not all of the benchmark's
#: (the obstacle look-alike family is a highway one).
PAIR_ROAD_FAMILIES: dict[str, dict[str, tuple[str, ...]]] = {LOOKALIKE_BENCHMARK: {"obstacle": ("highway",)}}
#: benchmark -> the scenario types of its datasets whose manifest records none (the look-alike benchmark
#: before its obstacle family).
EARLIER_TYPES: dict[str, tuple[str, ...]] = {LOOKALIKE_BENCHMARK: ("interactive", "non-interactive")}


#: benchmark -> the road families of its datasets whose manifest records none (written before the
#: manifest did: the look-alike benchmark before its roundabout family).
EARLIER_ROAD_FAMILIES: dict[str, tuple[str, ...]] = {LOOKALIKE_BENCHMARK: ("highway", "intersection")}


#: The benchmarks whose plan draws each index's clips of its two types from one scene, as its two
#: branches (``episode.generate_pair``).
PAIRED_BENCHMARKS = frozenset({LOOKALIKE_BENCHMARK})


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


def manifest_road_families(manifest: dict) -> tuple[str, ...] | None:
    """The road families a dataset's plan alternated over, from its manifest: the recorded
    ``road_families``, or for a non-default benchmark's set that records none the families it had then
    (:data:`EARLIER_ROAD_FAMILIES`); None for a default dataset (its plan's own)."""
    benchmark = manifest.get("benchmark", DEFAULT_BENCHMARK)
    if "road_families" in manifest:
        families = manifest["road_families"]
        if not isinstance(families, list) or not all(isinstance(f, str) for f in families) or not families:
            raise ValueError(f"the manifest's road_families must be a list of family names, got {families!r}")
        return tuple(families)
    if benchmark == DEFAULT_BENCHMARK:
        return None
    return EARLIER_ROAD_FAMILIES.get(benchmark, benchmark_road_families(benchmark))


def manifest_paired(manifest: dict) -> bool:
    """Whether a dataset's plan pairs its clips, from its manifest's ``pairs`` (False where it records none:
    a default set, or a look-alike set written before its clips were paired)."""
    paired = manifest.get("pairs", False)
    if not isinstance(paired, bool):
        raise ValueError(f"the manifest's pairs must be true or false, got {paired!r}")
    return paired


def manifest_types(manifest: dict) -> tuple[str, ...]:
    """The scenario types a dataset's plan holds, from its manifest: the recorded ``types``, or for a
    non-default benchmark's set that records none the types it had then (:data:`EARLIER_TYPES`)."""
    benchmark = manifest.get("benchmark", DEFAULT_BENCHMARK)
    if "types" in manifest:
        types = manifest["types"]
        known = benchmark_types(benchmark)
        if not isinstance(types, list) or not types or not all(t in known for t in types):
            raise ValueError(f"the manifest's types must be a list of the benchmark's types, got {types!r}")
        return tuple(types)
    if benchmark == DEFAULT_BENCHMARK:
        return benchmark_types(benchmark)
    return EARLIER_TYPES.get(benchmark, benchmark_types(benchmark))


def pair_road_families(benchmark: str, risky_type: str, road_families: tuple[str, ...]) -> tuple[str, ...]:
    """The road families a paired plan's pairs of ``risky_type`` take in turn: those of ``road_families``
    its family drives on (:data:`PAIR_ROAD_FAMILIES`)."""
    only = PAIR_ROAD_FAMILIES.get(benchmark, {}).get(risky_type)
    families = tuple(f for f in road_families if only is None or f in only)
    if not families:
        raise ValueError(f"no road family of {road_families} holds {benchmark} {risky_type} pairs")
    return families


def planned_clips(manifest: dict) -> int:
    """How many clips a dataset's plan holds: ``clips_per_type`` of each type, and in a paired plan one
    negative twin per risky clip (the last type, ``non-interactive``, holds as many as the others
    together)."""
    per_type, types = manifest["clips_per_type"], manifest_types(manifest)
    return per_type * 2 * (len(types) - 1) if manifest_paired(manifest) else per_type * len(types)
