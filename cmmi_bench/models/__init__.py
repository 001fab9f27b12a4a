"""The CMMI model, its components, ablation variants and baselines."""
