"""Data: RiskBench-like clip generation on highway-env, labels, clip storage, the RiskBench loader.

highway-env and transformers are imported lazily inside the functions that need them, so that
``import torchrl_riskworld`` works without either.
"""
