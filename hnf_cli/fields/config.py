"""Typed configuration of a hybrid neural field (saved inside every checkpoint)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from hnf_cli.errors import HnfUsageError

ARCHITECTURES = ("ngp", "dense", "triplane")

SIZE_LIMITS = {
    "out_dim": 1024,
    "levels": 64,
    "features": 1024,
    "min_res": 2**24,
    "max_res": 2**24,
    "hidden": 16384,
    "layers": 64,
}
"""Upper bound of each integer size of a :class:`FieldConfig` (far above any real field:
Instant NGP uses 16 levels of 2 features, resolutions up to a few thousand, 64-wide MLPs)."""


@dataclass(frozen=True)
class FieldConfig:
    """Architecture of a hybrid field: a feature grid followed by a small ReLU MLP.

    Use :meth:`preset` for the paper's settings of each architecture.
    """

    arch: str = "ngp"
    """Grid type: ``ngp`` (multi-resolution hash grid), ``dense`` (multi-resolution
    dense grid) or ``triplane`` (three axis-aligned 2D planes; one plane in 2D)."""
    dim: int = 3
    """Input dimension m (2 or 3); points live in [-1, 1]^m."""
    out_dim: int = 1
    """Output channels; 1 for a signed distance field."""
    levels: int = 16
    """Number of grid levels L (ngp, dense)."""
    features: int = 2
    """Features per grid vertex F (ngp, dense) or per plane texel (triplane)."""
    log2_table_size: int = 19
    """log2 of the hash table size T per level (ngp). Levels with (N_l+1)^m <= T are
    indexed densely instead of hashed."""
    min_res: int = 16
    """Coarsest grid resolution N_min (cells per axis)."""
    max_res: int = 2048
    """Finest grid resolution N_max (cells per axis); for triplane the plane resolution
    in texels per side."""
    hidden: int = 64
    """Width of each hidden MLP layer."""
    layers: int = 2
    """Number of hidden MLP layers (ReLU)."""
    init_scale: float = 1e-4
    """Grid features are initialised uniformly in [-init_scale, init_scale]."""

    @staticmethod
    def preset(arch: str, dim: int = 3, **overrides: Any) -> FieldConfig:
        """The paper's configuration for ``arch`` (DESIGN.md section 2), with overrides."""
        if arch == "ngp":
            base = FieldConfig(arch="ngp", dim=dim)
        elif arch == "dense":
            base = FieldConfig(arch="dense", dim=dim, levels=4, min_res=16, max_res=256)
        elif arch == "triplane":
            base = FieldConfig(arch="triplane", dim=dim, levels=1, features=32,
                               max_res=512, hidden=128, layers=2)
        else:
            raise HnfUsageError(f"unknown architecture {arch!r}; choose one of {', '.join(ARCHITECTURES)}")
        return replace(base, **overrides).validated()

    def validated(self) -> FieldConfig:
        """Return self after checking every value; raise HnfUsageError otherwise.

        Sizes are checked against :data:`SIZE_LIMITS` too, so a crafted config cannot make
        anything allocate or loop without bound; the memory of the whole field is checked
        separately against a budget (:func:`hnf_cli.fields.field.field_memory_bytes`).
        """
        if not isinstance(self.arch, str) or self.arch not in ARCHITECTURES:
            raise HnfUsageError(f"unknown architecture {self.arch!r}; choose one of {', '.join(ARCHITECTURES)}")
        if self.dim not in (2, 3):
            raise HnfUsageError(f"field dimension must be 2 or 3, got {self.dim}")
        for name in ("dim", "log2_table_size", *SIZE_LIMITS):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise HnfUsageError(f"field setting {name} must be an integer, got {value!r}")
        for name, limit in SIZE_LIMITS.items():
            if not 1 <= getattr(self, name) <= limit:
                raise HnfUsageError(f"field setting {name} must be in 1..{limit}, got {getattr(self, name)}")
        if isinstance(self.init_scale, bool) or not isinstance(self.init_scale, (int, float)) or not (
                math.isfinite(self.init_scale) and self.init_scale >= 0):
            raise HnfUsageError(f"field setting init_scale must be a finite number >= 0, got {self.init_scale!r}")
        if self.arch != "triplane" and self.max_res < self.min_res:
            raise HnfUsageError(f"max_res ({self.max_res}) must be >= min_res ({self.min_res})")
        if not 4 <= self.log2_table_size <= 30:
            raise HnfUsageError(f"log2_table_size must be in 4..30, got {self.log2_table_size}")
        return self

    def resolutions(self) -> list[int]:
        """Grid resolution N_l of each level: floor(N_min * b^l), b = (N_max/N_min)^(1/(L-1))."""
        if self.arch == "triplane":
            return [self.max_res]
        if self.levels == 1:
            return [self.min_res]
        growth = math.exp((math.log(self.max_res) - math.log(self.min_res)) / (self.levels - 1))
        return [int(math.floor(self.min_res * growth**level + 1e-9)) for level in range(self.levels)]

    @property
    def encoding_width(self) -> int:
        """Width of the feature vector fed to the MLP."""
        return self.features if self.arch == "triplane" else self.levels * self.features

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> FieldConfig:
        known = {f.name for f in fields(FieldConfig)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise HnfUsageError(f"field config has unknown keys {unknown}; was it written by a newer hnf?")
        return FieldConfig(**data).validated()
