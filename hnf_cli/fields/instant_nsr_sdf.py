"""The SDF of instant-nsr-pl's ``VolumeSDF`` (and Instant-angelo's), rebuilt in plain PyTorch.

What ``VolumeSDF.forward_level(x)`` computes (bennyguo/instant-nsr-pl at e5fe3f2,
``models/geometry.py`` and ``models/network_utils.py``), for points x of the run's scene
frame, the model's box being [-radius, radius]^3 (``model.radius``):

1. ``contract_to_unisphere`` with the AABB contraction: u = (x + radius) / (2 radius), so the
   box is [0, 1]^3 (nothing is clamped);
2. the encoding: tiny-cuda-nn's HashGrid (``tcnn.Encoding``, one flat ``params`` vector; hnf's
   tcnn-layout :class:`~hnf_cli.fields.tcnn.TcnnGrid`) of u, its level features ``l F + f``.
   ``ProgressiveBandHashGrid`` multiplies them by a mask that keeps the first
   ``current_level * F`` channels, ``current_level = min(start_level + max(step - start_step, 0)
   // update_steps, n_levels)`` (``update_step``; the mask is not saved: the reader recomputes
   it from the checkpoint's ``global_step``). ``include_xyz`` puts ``2 u - 1`` (the box as
   [-1, 1]^3) before the features;
3. the MLP: ``VanillaMLP`` (``nn.Linear`` layers with biases, optionally weight-normed
   ``W = g v / |v|`` row by row, Softplus(beta = 100) between them when ``sphere_init`` is set,
   else ReLU: the ``activation`` key is not read) or a tiny-cuda-nn ``FullyFusedMLP`` /
   ``CutlassMLP`` (``tcnn.Network``: bias-free, its input padded with ones to the network's
   alignment, so the padded input columns add up to a first-layer bias here);
4. channel 0 of the output (``sdf_bias`` added when ``sdf_activation`` is ``none``) is the SDF,
   in scene units; the other ``feature_dim - 1`` channels feed the colour network and are not
   computed.

hnf evaluates it at normalised points x_n = x / radius (the model's box as [-1, 1]^3: the
checkpoint's frame is centre 0, scale 1 / radius) and returns SDF / radius, a distance in
those units. Only the first layer's columns of the active levels and the SDF row of the last
layer are used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.checkpoint import ForeignLayout, settings_from_dict, settings_to_dict
from hnf_cli.fields.config import TCNN_ACTIVATIONS, TCNN_HASHES, TCNN_INTERPOLATIONS, FieldConfig
from hnf_cli.fields.tcnn import TcnnActivation, TcnnGrid, level_scales, level_tables
from hnf_cli.length_scales import NativeGradient

__all__ = ["InstantNsrSdf", "InstantNsrSdfConfig", "instant_nsr_parameter_shapes"]

NETWORKS = ("VanillaMLP", "FullyFusedMLP", "CutlassMLP")
VANILLA_ACTIVATIONS = ("ReLU", "Softplus100")
"""``VanillaMLP``'s two activations: ReLU, or Softplus(beta = 100) with ``sphere_init``."""


@dataclass(frozen=True)
class InstantNsrSdfConfig:
    """The settings of a ``VolumeSDF``'s geometry network (saved in imported checkpoints)."""

    radius: float = 1.0
    """``model.geometry.radius``: the model's box is [-radius, radius]^3 (scene units)."""
    grid_type: str = "Hash"
    """``Hash`` (HashGrid, ProgressiveBandHashGrid) or ``Dense`` (DenseGrid)."""
    levels: int = 16
    features_per_level: int = 2
    log2_hashmap_size: int = 19
    base_resolution: int = 32
    per_level_scale: float = 1.3195079107728942
    interpolation: str = "Linear"
    hash: str = "CoherentPrime"
    active_levels: int = 16
    """Levels the coarse-to-fine mask keeps (``current_level``; all of a plain HashGrid)."""
    include_xyz: bool = True
    network: str = "VanillaMLP"
    """``VanillaMLP``, ``FullyFusedMLP`` or ``CutlassMLP``."""
    hidden: int = 64
    """``n_neurons``."""
    hidden_layers: int = 1
    """``n_hidden_layers``: the MLP has ``hidden_layers + 1`` weight matrices."""
    activation: str = "Softplus100"
    """VanillaMLP: ``ReLU`` or ``Softplus100``; tiny-cuda-nn MLPs: its activation names."""
    sdf_bias: float = 0.0
    """Added to channel 0 (``sdf_bias`` with ``sdf_activation: none``)."""
    fd_epsilon: float | None = None
    """instant-nsr-pl's finite-difference step in scene units (``grad_type: finite_difference``,
    at the checkpoint's step), or None where it uses autograd (``analytic``)."""
    fd_rule: str = ""
    """How instant-nsr-pl set ``fd_epsilon``, for reports."""
    dim: int = 3
    out_dim: int = 1
    arch: str = "instant-nsr-pl-sdf"
    layout: str = "instant-nsr-pl"

    def grid_config(self, levels: int | None = None) -> FieldConfig:
        """The tcnn-layout config of the grid's first ``levels`` levels (default all; its MLP
        fields are placeholders, unused). The first k levels' tables are a prefix of the whole
        parameter vector, so a k-level grid reads the same rows."""
        return FieldConfig(layout="tcnn", arch="ngp" if self.grid_type == "Hash" else "dense", dim=3,
                           levels=self.levels if levels is None else levels, features=self.features_per_level,
                           log2_table_size=self.log2_hashmap_size, base_resolution=self.base_resolution,
                           per_level_scale=self.per_level_scale, grid_type=self.grid_type,
                           interpolation=self.interpolation, hash=self.hash, hidden=64, layers=1,
                           input_map="unit").validated()

    @property
    def input_width(self) -> int:
        """Width of the MLP's input: xyz (3, with ``include_xyz``) then L F level features."""
        return 3 * int(self.include_xyz) + self.levels * self.features_per_level

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of each stored weight matrix; the last keeps the SDF row only."""
        dims = [self.input_width] + [self.hidden] * self.hidden_layers + [1]
        return list(zip(dims[1:], dims[:-1]))

    def validated(self) -> InstantNsrSdfConfig:
        """This config if its values are in range; else :class:`HnfUsageError` naming the key."""
        def whole(name: str, low: int, high: int) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise HnfUsageError(f"{name} must be an integer in {low}..{high}, got {value!r}")

        for name, low, high in (("levels", 1, 32), ("features_per_level", 1, 8), ("log2_hashmap_size", 4, 30),
                                ("base_resolution", 1, 2**16), ("active_levels", 0, self.levels),
                                ("hidden", 1, 4096), ("hidden_layers", 1, 32)):
            whole(name, low, high)
        for name in ("radius", "per_level_scale", "sdf_bias"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise HnfUsageError(f"{name} must be a finite number, got {value!r}")
        if not 0 < self.radius < 1e9:
            raise HnfUsageError(f"radius must be positive, got {self.radius!r}")
        if self.fd_epsilon is not None and not (isinstance(self.fd_epsilon, (int, float)) and
                                                not isinstance(self.fd_epsilon, bool) and
                                                math.isfinite(self.fd_epsilon) and self.fd_epsilon > 0):
            raise HnfUsageError(f"fd_epsilon must be a positive number or null, got {self.fd_epsilon!r}")
        for name, allowed in (("grid_type", ("Hash", "Dense")), ("interpolation", TCNN_INTERPOLATIONS),
                              ("hash", TCNN_HASHES), ("network", NETWORKS)):
            if getattr(self, name) not in allowed:
                raise HnfUsageError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        allowed = VANILLA_ACTIVATIONS if self.network == "VanillaMLP" else TCNN_ACTIVATIONS
        if self.activation not in allowed:
            raise HnfUsageError(f"activation of a {self.network} must be one of {', '.join(allowed)}, "
                                f"got {self.activation!r}")
        if not isinstance(self.include_xyz, bool) or not isinstance(self.fd_rule, str):
            raise HnfUsageError("include_xyz must be a boolean and fd_rule a string")
        if (self.dim, self.out_dim, self.arch, self.layout) != (3, 1, "instant-nsr-pl-sdf", "instant-nsr-pl"):
            raise HnfUsageError("an instant-nsr-pl SDF is 3D with one output (layout instant-nsr-pl)")
        self.grid_config()
        return self

    def to_dict(self) -> dict[str, Any]:
        return settings_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> InstantNsrSdfConfig:
        return settings_from_dict(cls, data)


def instant_nsr_parameter_shapes(config: InstantNsrSdfConfig) -> dict[str, torch.Size]:
    """Weight names and shapes of :class:`InstantNsrSdf`: the grid's flat ``encoding.params``
    (tiny-cuda-nn's layout) and ``layers.I.weight`` / ``layers.I.bias`` of each matrix."""
    rows = sum(r for _, r in level_tables(config.grid_config()))
    shapes = {"encoding.params": torch.Size([rows * config.features_per_level])}
    for layer, (fan_out, fan_in) in enumerate(config.layer_shapes()):
        shapes[f"layers.{layer}.weight"] = torch.Size([fan_out, fan_in])
        shapes[f"layers.{layer}.bias"] = torch.Size([fan_out])
    return shapes


class ActiveLevelsGrid(nn.Module):
    """tiny-cuda-nn's grid holding all levels' parameters (``params``, flat) but evaluating the
    first ``active`` levels only: (N, 3) in [0, 1]^3 -> (N, active F)."""

    def __init__(self, config: InstantNsrSdfConfig):
        super().__init__()
        self.features = config.features_per_level
        rows = sum(r for _, r in level_tables(config.grid_config()))
        self.params = nn.Parameter(torch.zeros(rows * self.features))
        self.active = config.active_levels
        self.grid = TcnnGrid(config.grid_config(self.active)) if self.active else None
        if self.grid is not None:
            del self.grid.params

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        if self.grid is None:
            return u.new_zeros(len(u), 0)
        self.grid.params = self.params.view(-1, self.features)  # a view: the prefix rows are the active levels
        return self.grid(u)


class InstantNsrSdf(nn.Module):
    """A ``VolumeSDF``'s signed distance: (N, 3) normalised points -> (N,) (module doc)."""

    def __init__(self, config: InstantNsrSdfConfig):
        super().__init__()
        self.config = config.validated()
        self.encoding = ActiveLevelsGrid(config)
        self.layers = nn.ModuleList()
        for fan_out, fan_in in config.layer_shapes():
            layer = nn.Module()
            layer.weight = nn.Parameter(torch.zeros(fan_out, fan_in))
            layer.bias = nn.Parameter(torch.zeros(fan_out))
            self.layers.append(layer)
        if config.network == "VanillaMLP":
            self.activation: nn.Module = nn.ReLU() if config.activation == "ReLU" else nn.Softplus(beta=100.0)
        else:
            self.activation = TcnnActivation(config.activation)
        self.used_inputs = 3 * int(config.include_xyz) + config.active_levels * config.features_per_level
        """Input columns that can be non-zero: xyz and the active levels' features."""

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = points.to(torch.float32)
        u = (x + 1.0) * 0.5  # (x_scene + radius) / (2 radius)
        parts = [u * 2.0 - 1.0] if self.config.include_xyz else []
        inputs = torch.cat([*parts, self.encoding(u)], dim=-1)
        out = inputs @ self.layers[0].weight[:, :self.used_inputs].T + self.layers[0].bias
        for layer in self.layers[1:]:
            out = self.activation(out) @ layer.weight.T + layer.bias
        return (out[:, 0] + self.config.sdf_bias) / self.config.radius

    def finest_cell(self) -> float | None:
        """Cell edge of the finest active level in the normalised frame: 2 / S_l (the box
        [-1, 1] is tiny-cuda-nn's [0, 1] with S_l cells); None with no active level."""
        if self.config.active_levels == 0:
            return None
        scale, _ = level_scales(self.config.grid_config())[self.config.active_levels - 1]
        return 2.0 / scale

    def native_gradient(self) -> NativeGradient | None:
        """instant-nsr-pl's central differences (6 taps, ``x +- eps e_i``) at its step, in the
        normalised frame (eps / radius); None when it differentiates analytically."""
        if self.config.fd_epsilon is None:
            return None
        return NativeGradient("instant-nsr-pl", 6, self.config.fd_epsilon / self.config.radius, self.config.fd_rule)


def _describe(config: InstantNsrSdfConfig) -> str:
    return (f"instant-nsr-pl SDF ({config.grid_type} grid {config.active_levels}/{config.levels} levels x "
            f"{config.features_per_level}, {config.network} {config.hidden_layers} x {config.hidden})")


LAYOUT = ForeignLayout(InstantNsrSdfConfig, InstantNsrSdf, instant_nsr_parameter_shapes, _describe)
"""How a checkpoint holds this network (``config["layout"]``, :data:`hnf_cli.fields.checkpoint.FOREIGN_LAYOUTS`)."""
