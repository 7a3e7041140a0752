"""hnf: accurate differential operators for hybrid neural fields.

Python API entry points: :func:`load_field` (a checkpoint as a ready torch module in
the original mesh frame) and the operators in :mod:`hnf_cli.operators`.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "load_field", "load_checkpoint", "FieldConfig", "HybridField"]


def __getattr__(name: str):
    # Lazy imports keep `hnf --help` and `import hnf_cli` fast (torch loads on first use).
    if name == "load_field":
        from hnf_cli.interop.sources import load_field

        return load_field
    if name == "load_checkpoint":
        from hnf_cli.fields.checkpoint import load_checkpoint

        return load_checkpoint
    if name == "FieldConfig":
        from hnf_cli.fields.config import FieldConfig

        return FieldConfig
    if name == "HybridField":
        from hnf_cli.fields.field import HybridField

        return HybridField
    raise AttributeError(name)
