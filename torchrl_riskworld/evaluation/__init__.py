"""Evaluation core: RiskBench metrics, pairs, baselines, causal prediction and the tables of their results.

The names below are imported on first use (``from torchrl_riskworld.evaluation import
predict_clips``): most modules here are also commands (``python -m torchrl_riskworld.evaluation.metrics``),
and ``python -m`` must not find a command imported by its package before it runs it. The paper's
analyses, calibration, planning study, figures and reports are in :mod:`torchrl_riskworld.experiments`.
"""

from torchrl_riskworld.lazy import lazy_exports

_EXPORTS = {
    "metrics": (
        "MetricsArgs",
        "run_metrics",
        "brier_score",
        "evaluate_directory",
        "evaluate_type",
        "load_metadata",
        "load_predictions",
        "persistence_forecast",
        "precision_recall_f1",
    ),
    "pairs": ("DEFAULT_GRID", "Pairs", "threshold_sweep"),  # and pairs.pairs
    "baselines": (
        "BaselinesArgs",
        "run_baselines",
        "BASELINES",
        "KalmanBaseline",
        "RandomBaseline",
        "RangeBaseline",
        "evaluate_methods",
    ),
    "predict": (
        "NonFiniteScoreError",
        "candidate_scores",
        "choose_threshold",
        "model_inputs",
        "model_outputs",
        "predict_clips",
        "threshold_predictions",
    ),
    "forecasting": (
        "ForecastRows",
        "TrainStatistics",
        "collect_rows",
        "fit_train_statistics",
        "forecast_split",
        "report_steps",
        "score_forecasts",
    ),
    "forecast_metrics": (
        "bootstrap_weights",
        "clip_bootstrap",
        "displacement_errors",
        "min_distance_error",
        "sampled_errors",
        "time_to_risk_errors",
        "true_time_to_risk",
    ),
    "forecast_baselines": ("KalmanSettings", "kalman_track"),
    "tables": (
        "anticipation_table",
        "forecast_table",
        "forecast_tables",
        "metrics_by_split",
        "parameters_lines",
        "riskbench_table",
        "riskbench_tables",
    ),
    # the commands, each an Args dataclass and the function that takes it (options shared: arguments)
    "arguments": ("BenchmarkArgs", "DataArgs", "FigureArgs", "ForceArgs", "ModelArgs", "ProgressArgs"),
    "__main__": ("EvaluateArgs", "evaluate", "evaluate_splits", "run_evaluation"),
    "forecast": ("ForecastArgs", "forecast_checkpoint", "run_forecast"),
}
# Exported here until 0.2, now in the experiment layer (a DeprecationWarning says where).
_MOVED = {
    "torchrl_riskworld.experiments.analysis": ("analyse",),
    "torchrl_riskworld.experiments.calibration": (
        "calibrate",
        "expected_calibration_error",
        "fit_temperature",
        "reliability_bins",
    ),
    "torchrl_riskworld.experiments.planning": ("evaluate_planning", "planning_table"),
    "torchrl_riskworld.experiments.figures": ("make_figures", "new_figure", "save_figure"),
    "torchrl_riskworld.experiments.report": (
        "ABLATION_LABELS",
        "ablation_table",
        "analysis_summary",
        "brier_phase_table",
        "brier_table",
        "calibration_table",
        "distance_table",
        "reliability_table",
        "separation_table",
        "targets_table",
        "threshold_table",
        "uncertainty_table",
    ),
}
__all__, __getattr__, __dir__ = lazy_exports(__package__, _EXPORTS, _MOVED)
