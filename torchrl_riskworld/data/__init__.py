"""Data: RiskBench-like clip generation on highway-env, labels, clip storage, the RiskBench loader.

highway-env and transformers are imported lazily inside the functions that need them, so that
``import torchrl_riskworld`` works without either.

The names below are imported on first use (``from torchrl_riskworld.data import ClipDataset``):
``generate``, ``features`` and ``export_riskbench`` are also commands, and ``python -m`` must not
find a command imported by its package before it runs it.
"""

from torchrl_riskworld.lazy import lazy_exports

# The public names, by the module that defines them.
_EXPORTS = {
    "clip_format": (
        "SPLITS",
        "TEST_SPLITS",
        "ClipAnnotation",
        "CorruptClipError",
        "clip_from_rows",
        "find_clips",
        "load_annotation",
        "load_clip",
        "load_frames",
        "save_clip",
        "validate_clip",
    ),
    "clip_dataset": ("ClipDataset", "iterate_windows"),
    "frame_storage": ("WindowSampler",),
    "windows": ("WindowTransform", "build_windows", "observation_windows"),
    "labels": ("anticipation_window", "object_risk_target", "reaction_window", "temporal_risk_curve"),
    "perception": ("DEFAULT_CAMERA", "CameraConfig", "camera_perception", "perceived"),
    "feature_cache": ("CorruptFeatureCacheError", "feature_dir", "has_features", "load_features"),
    "features": ("FeaturesArgs", "cache_features", "cache_size_per_clip", "make_extractor", "run_features"),
    "metadata": ("write_metadata",),
    "generation": ("OutDirRefused", "plan"),  # and generation.generate
    "dataset_check": ("check",),
    "dataset_dir": ("IncompleteDatasetError", "check_complete"),
    "generate": ("GenerateArgs", "run_generate", "stats", "summary"),
    "riskbench_layout": ("MissingMetadataError", "load_riskbench_metadata"),
    "riskbench_scenario": ("load_riskbench_scenario",),
    "riskbench": ("RiskBenchScenario", "convert_riskbench", "iter_riskbench", "list_riskbench_scenarios"),
    "export_riskbench": ("ExportArgs", "ExportError", "run_export"),  # and export_riskbench.export_riskbench
    "atomic": ("write_json_atomic", "write_text_atomic"),
    "prefetch": ("Prefetcher", "prefetch_calls"),
    "lock": ("DirectoryLock", "LockHeld", "one_writer", "writing_into"),
    "scenarios.episode": ("SCENARIO_MODULES", "GenerationFailed", "generate_clip"),
    "scenarios.roads": ("FAMILIES", "layouts_in"),
}
__all__, __getattr__, __dir__ = lazy_exports(__package__, _EXPORTS)
