"""Hybrid neural fields (hash grid, dense grid, tri-plane + MLP) and their checkpoints."""

from hnf_cli.fields.config import ARCHITECTURES, FieldConfig
from hnf_cli.fields.field import HybridField, NormalizedField

__all__ = ["ARCHITECTURES", "FieldConfig", "HybridField", "NormalizedField"]
