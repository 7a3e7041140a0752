"""Typed configuration of a hybrid neural field (saved inside every checkpoint)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from hnf_cli.errors import HnfUsageError

ARCHITECTURES = ("ngp", "dense", "triplane")
LAYOUTS = ("native", "tcnn")
"""``native``: hnf's own grids and biased ReLU MLP; ``tcnn``: tiny-cuda-nn's GridEncoding and
bias-free MLP, evaluated as tiny-cuda-nn defines them (:mod:`hnf_cli.fields.tcnn`)."""
TCNN_GRID_TYPES = ("Hash", "Dense", "Tiled")
TCNN_INTERPOLATIONS = ("Linear", "Smoothstep", "Nearest")
TCNN_HASHES = ("CoherentPrime", "Prime", "ReversedPrime")
TCNN_ACTIVATIONS = ("None", "ReLU", "LeakyReLU", "Exponential", "Sine", "Sigmoid", "Squareplus", "Softplus", "Tanh")
TCNN_NETWORKS = ("FullyFusedMLP", "CutlassMLP")
TCNN_INPUT_MAPS = ("unit", "signed")
"""How points reach a tcnn encoding: ``unit`` feeds x (the field lives on [0, 1]^m, as in
instant-ngp), ``signed`` feeds (x + 1) / 2 (the field lives on [-1, 1]^m, as hnf trains)."""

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


TCNN_KEYS = ("layout", "grid_type", "base_resolution", "per_level_scale", "interpolation", "hash", "activation",
             "output_activation", "network", "input_map")
"""The :class:`FieldConfig` fields added with the tcnn layout (absent from native checkpoints)."""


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
    layout: str = "native"
    """``native`` or ``tcnn`` (see :data:`LAYOUTS`); older checkpoints have no such key and
    load as native. The settings below are read by the tcnn layout only, which uses
    ``levels``, ``features``, ``log2_table_size``, ``hidden``, ``layers`` and ``out_dim``
    as tiny-cuda-nn's n_levels, n_features_per_level, log2_hashmap_size, n_neurons,
    n_hidden_layers and n_output_dims."""
    grid_type: str = "Hash"
    """tcnn: ``Hash``, ``Dense`` or ``Tiled`` (tiny-cuda-nn's GridEncoding ``type``)."""
    base_resolution: int = 16
    """tcnn: vertices per axis of the coarsest level (tiny-cuda-nn ``base_resolution``)."""
    per_level_scale: float = 2.0
    """tcnn: growth factor of the level scale (tiny-cuda-nn ``per_level_scale``)."""
    interpolation: str = "Linear"
    """tcnn: ``Linear``, ``Smoothstep`` or ``Nearest``."""
    hash: str = "CoherentPrime"
    """tcnn: hash of the hashed levels, ``CoherentPrime``, ``Prime`` or ``ReversedPrime``."""
    activation: str = "ReLU"
    """tcnn: activation of the hidden layers (tiny-cuda-nn names, :data:`TCNN_ACTIVATIONS`)."""
    output_activation: str = "None"
    """tcnn: activation of the output layer."""
    network: str = "FullyFusedMLP"
    """tcnn: the MLP's ``otype`` (both store bias-free row-major [out, in] matrices)."""
    input_map: str = "unit"
    """tcnn: ``unit`` (the field's frame is [0, 1]^m) or ``signed`` ((x + 1) / 2 is fed)."""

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
        if self.layout not in LAYOUTS:
            raise HnfUsageError(f"unknown field layout {self.layout!r}; choose one of {', '.join(LAYOUTS)}")
        if self.layout == "tcnn":
            self._validate_tcnn()
        return self

    def _validate_tcnn(self) -> None:
        for name, allowed in (("grid_type", TCNN_GRID_TYPES), ("interpolation", TCNN_INTERPOLATIONS),
                              ("hash", TCNN_HASHES), ("activation", TCNN_ACTIVATIONS),
                              ("output_activation", TCNN_ACTIVATIONS), ("network", TCNN_NETWORKS),
                              ("input_map", TCNN_INPUT_MAPS)):
            if getattr(self, name) not in allowed:
                raise HnfUsageError(f"tcnn setting {name} must be one of {', '.join(allowed)}, "
                                    f"got {getattr(self, name)!r}")
        if self.arch == "triplane":
            raise HnfUsageError("the tcnn layout has no triplane grid; use grid_type Hash, Dense or Tiled")
        if self.levels > 32:
            raise HnfUsageError(f"tiny-cuda-nn grids have at most 32 levels, got {self.levels}")
        if self.features not in (1, 2, 4, 8):
            raise HnfUsageError(f"tiny-cuda-nn grids have 1, 2, 4 or 8 features per level, got {self.features}")
        base = self.base_resolution
        if isinstance(base, bool) or not isinstance(base, int) or not 1 <= base <= SIZE_LIMITS["max_res"]:
            raise HnfUsageError(f"tcnn setting base_resolution must be an integer in 1..{SIZE_LIMITS['max_res']}, "
                                f"got {base!r}")
        scale = self.per_level_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (
                math.isfinite(scale) and 1.0 <= scale <= 64.0):
            raise HnfUsageError(f"tcnn setting per_level_scale must be a number in 1..64, got {scale!r}")
        top = scale ** (self.levels - 1) * base
        if top > SIZE_LIMITS["max_res"]:
            raise HnfUsageError(f"tcnn grid's finest level would have {top:.3g} vertices per axis "
                                f"(over {SIZE_LIMITS['max_res']}); lower per_level_scale or n_levels")

    def resolutions(self) -> list[int]:
        """Grid resolution N_l of each level (tcnn layout: cells per axis, R_l - 1, see
        :func:`hnf_cli.fields.tcnn.level_scales`); native: """
        if self.layout == "tcnn":
            from hnf_cli.fields.tcnn import level_scales
            return [resolution - 1 for _, resolution in level_scales(self)]
        return self._native_resolutions()

    def _native_resolutions(self) -> list[int]:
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
        """The config as plain data; a native config leaves out the tcnn settings, so its
        checkpoints stay readable by hnf versions that predate them."""
        data = asdict(self)
        if self.layout == "native":
            for name in TCNN_KEYS:
                data.pop(name)
        return data

    @staticmethod
    def from_dict(data: dict[str, Any]) -> FieldConfig:
        known = {f.name for f in fields(FieldConfig)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise HnfUsageError(f"field config has unknown keys {unknown}; was it written by a newer hnf?")
        return FieldConfig(**data).validated()
