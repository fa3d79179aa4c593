"""RiskWorld inside TorchRL pipelines: the online risk monitor and model-based use of the object RSSM."""
