"""Evaluation: RiskBench metrics, baselines, planning-aware evaluation and reports."""
