"""Fitting fields: SDF training (and, later, fine-tuning)."""
