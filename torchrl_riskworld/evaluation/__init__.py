"""Evaluation: RiskBench metrics, baselines, planning-aware evaluation and reports.

The names below are imported on first use (``from torchrl_riskworld.evaluation import
predict_clips``): most modules here are also commands (``python -m torchrl_riskworld.evaluation.metrics``),
and ``python -m`` must not find a command imported by its package before it runs it.
"""

from torchrl_riskworld.lazy import lazy_exports

# The public names, by the module that defines them: the evaluation core first (metrics, pairs,
# baselines, causal prediction), then the paper's experiment layer built on it.
_EXPORTS = {
    "metrics": ("brier_score", "evaluate_directory", "evaluate_type", "load_metadata", "load_predictions",
                "persistence_forecast", "precision_recall_f1"),
    "pairs": ("DEFAULT_GRID", "Pairs", "threshold_sweep"),  # and pairs.pairs
    "baselines": ("BASELINES", "KalmanBaseline", "RandomBaseline", "RangeBaseline", "evaluate_methods"),
    "predict": ("NonFiniteScoreError", "candidate_scores", "choose_threshold", "model_inputs", "model_outputs",
                "predict_clips", "threshold_predictions"),
    "analysis": ("analyse",),
    "calibration": ("calibrate", "expected_calibration_error", "fit_temperature", "reliability_bins"),
    "planning": ("evaluate_planning", "planning_table"),
    "figures": ("make_figures", "new_figure", "save_figure"),
    "report": ("ABLATION_LABELS", "ablation_table", "analysis_summary", "brier_phase_table", "brier_table",
               "calibration_table", "distance_table", "metrics_by_split", "reliability_table", "riskbench_tables",
               "separation_table", "targets_table", "threshold_table", "uncertainty_table"),
}
__all__, __getattr__, __dir__ = lazy_exports(__package__, _EXPORTS)
