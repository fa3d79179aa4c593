"""The paper's experiment layer, built on the library's public API: the training recipe, the demo, the
analyses.

Nothing in the library imports this package. Every module here is a command, run by name through
one dispatcher (``python -m torchrl_riskworld.experiments --help`` lists them), or directly
(``python -m torchrl_riskworld.experiments.train --help``); the names below are imported on first use.
"""

from torchrl_riskworld.lazy import lazy_exports

_EXPORTS = {
    "train": (
        "NonFiniteTrainingError",
        "TrainArgs",
        "check_out",
        "make_config",
        "train_riskworld",
        "validate",
    ),
    "demo": ("DemoArgs", "run_demo"),
    "analysis": ("AnalysisArgs", "analyse", "run_analysis"),
    "calibration": (
        "CalibrationArgs",
        "calibrate",
        "expected_calibration_error",
        "fit_temperature",
        "reliability_bins",
        "run_calibration",
    ),
    "planning": ("PlanningArgs", "evaluate_planning", "planning_table", "run_planning"),
    "decision_space": (
        "DecisionSpaceArgs",
        "run_decision_space",
    ),  # the function: decision_space.decision_space
    "visualize": ("VisualizeArgs", "run_visualize"),
    "clips": ("clip_table",),
    "clips_args": ("ClipsArgs",),
    "figures": ("make_figures", "new_figure", "save_figure"),
    "report": (
        "ABLATION_LABELS",
        "ablation_table",
        "analysis_summary",
        "brier_phase_table",
        "brier_table",
        "calibration_table",
        "distance_table",
        "forecast_section",
        "reliability_table",
        "separation_table",
        "targets_table",
        "threshold_table",
        "uncertainty_table",
    ),
}
__all__, __getattr__, __dir__ = lazy_exports(__package__, _EXPORTS)
