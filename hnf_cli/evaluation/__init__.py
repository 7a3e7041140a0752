"""Accuracy against ground truth: metrics, mesh ground truth, the evaluate job, sweeps and the paper's tables."""
