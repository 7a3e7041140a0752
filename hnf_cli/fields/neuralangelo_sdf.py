"""Neuralangelo's SDF network (``model.neural_sdf``), rebuilt in plain PyTorch.

What ``NeuralSDF.sdf(x)`` computes (NVlabs/neuralangelo at 94390b6,
``projects/neuralangelo/utils/modules.py`` and ``utils/mlp.py``), for points x in the
model's frame (the data's frame centred on ``sphere_center`` and divided by
``sphere_radius``; the object inside the unit sphere):

1. the hash grid: tiny-cuda-nn's ``HashGrid`` (Linear interpolation, ``levels`` levels of
   ``dim`` features, 2^``dict_size`` rows, base resolution 2^``min_logres``, per-level scale
   ``exp((ln 2^max_logres - ln 2^min_logres) / (levels - 1))``) at
   ``(x - range[0]) / (range[1] - range[0])`` (hnf's tcnn-layout
   :class:`~hnf_cli.fields.tcnn.TcnnGrid`, so the checkpoint's flat ``tcnn_encoding.params``
   loads as is); no positional encoding of x;
2. coarse to fine: only the first ``active_levels * dim`` features are kept (the rest are
   multiplied by 0). The mask is not saved: it follows from the checkpoint's iteration,
   ``optim.sched.warm_up_end`` and ``encoding.coarse2fine`` (:func:`coarse_to_fine`);
3. the MLP on ``[x, features]``: ``num_layers`` linear layers ``mlp.linears.i`` (weight
   norm: ``W = g v / |v|`` row by row), each followed by the activation (softplus with
   ``beta``, ...), the input concatenated again (no scaling) before each layer of ``skip``;
   the SDF is ``mlp.linear_sdf`` (plain linear, 1 output) of the input the last layer
   ``mlp.linears.{num_layers}`` would read (that layer only makes the colour features, and
   is not rebuilt). ``inside_out`` only flips the initialisation: the weights carry the sign.

The normalised frame hnf's operators work in is the model frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.checkpoint import ForeignLayout, settings_from_dict, settings_to_dict
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.mlp_parts import linear, linear_shapes, linear_weight
from hnf_cli.fields.nerfstudio_sdf import TcnnEncoding
from hnf_cli.fields.tcnn import level_scales
from hnf_cli.length_scales import NativeGradient

__all__ = ["ACTIVATIONS", "NeuralangeloSdf", "NeuralangeloSdfConfig", "coarse_to_fine", "level_resolutions",
           "neuralangelo_parameter_shapes"]

ACTIVATIONS = ("softplus", "relu", "silu", "abs", "sigmoid", "exp", "identity")
"""Activations of Neuralangelo's ``get_activation`` that hnf evaluates (``relu_`` etc. are the
in-place forms of the same functions)."""


@dataclass(frozen=True)
class NeuralangeloSdfConfig:
    """The settings of a ``NeuralSDF`` (saved in imported checkpoints)."""

    num_layers: int = 1
    hidden_dim: int = 256
    skip: tuple[int, ...] = ()
    activation: str = "softplus"
    softplus_beta: float = 100.0
    softplus_threshold: float = 20.0
    weight_norm: bool = True
    inside_out: bool = False
    levels: int = 16
    features: int = 8
    dict_size: int = 22
    min_logres: int = 5
    max_logres: int = 11
    range_low: float = -2.0
    range_high: float = 2.0
    active_levels: int = 16
    """Levels the coarse-to-fine mask keeps (all of them without coarse to fine)."""
    anneal_levels: int = 16
    """``anneal_levels`` of ``set_active_levels``: the level whose resolution sets the
    numerical gradient's epsilon (it lags ``active_levels`` early in training)."""
    coarse2fine: bool = True
    gradient_mode: str = "numerical"
    """``numerical`` (finite differences, ``taps``) or ``analytical`` (autodiff)."""
    taps: int = 4
    iteration: int = 0
    """The checkpoint's training iteration (recorded; the mask above follows from it)."""
    dim: int = 3
    out_dim: int = 1
    arch: str = "neuralangelo-sdf"
    layout: str = "neuralangelo"

    @property
    def grid_type(self) -> str:
        """tiny-cuda-nn's grid type (Neuralangelo builds a HashGrid)."""
        return "Hash"

    @property
    def growth_rate(self) -> float:
        """Per-level scale, as Neuralangelo computes it (float64)."""
        low, high = 2.0**self.min_logres, 2.0**self.max_logres
        return float(np.exp((np.log(high) - np.log(low)) / (self.levels - 1)))

    def grid_config(self) -> FieldConfig:
        """The tcnn-layout config of the hash grid (its MLP fields are placeholders, unused)."""
        return FieldConfig(layout="tcnn", arch="ngp", dim=3, levels=self.levels, features=self.features,
                           log2_table_size=self.dict_size, base_resolution=2**self.min_logres,
                           per_level_scale=self.growth_rate, grid_type="Hash", interpolation="Linear",
                           hash="CoherentPrime", hidden=64, layers=1, input_map="unit").validated()

    @property
    def input_width(self) -> int:
        return 3 + self.levels * self.features

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of ``mlp.linears.0 .. num_layers - 1`` and, last, of ``mlp.linear_sdf``."""
        dims = [self.input_width] + [self.hidden_dim] * self.num_layers
        shapes = []
        for layer in range(self.num_layers + 1):
            fan_in = dims[layer] + (self.input_width if layer in self.skip else 0)
            shapes.append((self.hidden_dim if layer < self.num_layers else 1, fan_in))
        return shapes

    def validated(self) -> NeuralangeloSdfConfig:
        """This config if its values are in range; else :class:`HnfUsageError` naming the key."""
        def whole(name: str, low: int, high: int) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise HnfUsageError(f"{name} must be an integer in {low}..{high}, got {value!r}")

        for name, low, high in (("num_layers", 0, 32), ("hidden_dim", 1, 4096), ("levels", 2, 32),
                                ("features", 1, 8), ("dict_size", 4, 30), ("min_logres", 0, 16),
                                ("max_logres", 0, 16), ("active_levels", 1, self.levels),
                                ("anneal_levels", 1, self.levels), ("taps", 4, 6), ("iteration", 0, 2**62)):
            whole(name, low, high)
        for name in ("weight_norm", "inside_out", "coarse2fine"):
            if not isinstance(getattr(self, name), bool):
                raise HnfUsageError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.activation not in ACTIVATIONS:
            raise HnfUsageError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {self.activation!r}")
        for name in ("softplus_beta", "softplus_threshold"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 1e6:
                raise HnfUsageError(f"{name} must be a positive number, got {value!r}")
        if self.gradient_mode not in ("numerical", "analytical"):
            raise HnfUsageError(f"gradient_mode must be numerical or analytical, got {self.gradient_mode!r}")
        if self.taps not in (4, 6):
            raise HnfUsageError(f"taps must be 4 or 6, got {self.taps}")
        if any(isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= self.num_layers for s in self.skip):
            raise HnfUsageError(f"skip must be layer numbers in 0..{self.num_layers}, got {list(self.skip)!r}")
        if self.max_logres < self.min_logres:
            raise HnfUsageError(f"max_logres ({self.max_logres}) is below min_logres ({self.min_logres})")
        values = (self.range_low, self.range_high)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values) \
                or not self.range_low < self.range_high:
            raise HnfUsageError(f"the grid's range must be two finite numbers, low < high, got {list(values)!r}")
        self.grid_config()
        return self

    def to_dict(self) -> dict[str, Any]:
        return settings_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NeuralangeloSdfConfig:
        return settings_from_dict(cls, data)


def level_resolutions(levels: int, min_logres: int, max_logres: int) -> list[int]:
    """``NeuralSDF.resolutions``: ``floor(2^min_logres * growth^l) + 1`` of each level l (float64),
    the resolutions Neuralangelo's numerical-gradient epsilon is taken from.

    >>> level_resolutions(16, 5, 11)[0], level_resolutions(16, 5, 11)[-1]
    (33, 2048)
    """
    low, high = 2.0**min_logres, 2.0**max_logres
    growth = np.exp((np.log(high) - np.log(low)) / (levels - 1))
    return [int(np.floor(low * growth**level)) + 1 for level in range(levels)]


def coarse_to_fine(iteration: int, warm_up_end: int, step: int, init_active_level: int,
                   levels: int) -> tuple[int, int]:
    """(active_levels, anneal_levels) at ``iteration``, as ``NeuralSDF.set_active_levels`` sets them.

    >>> coarse_to_fine(0, 5000, 5000, 4, 16), coarse_to_fine(32000, 5000, 5000, 4, 16)
    ((4, 1), (5, 5))
    >>> coarse_to_fine(500000, 5000, 5000, 4, 16)
    (16, 16)
    """
    anneal = min(levels, max((iteration - warm_up_end) // step, 1))
    return max(init_active_level, anneal), anneal


def neuralangelo_parameter_shapes(config: NeuralangeloSdfConfig) -> dict[str, torch.Size]:
    """Weight names and shapes of :class:`NeuralangeloSdf` (as ``model.neural_sdf.*`` names them)."""
    from hnf_cli.fields.tcnn import level_tables

    rows = sum(r for _, r in level_tables(config.grid_config()))
    shapes = {"tcnn_encoding.params": torch.Size([rows * config.features])}
    for layer, (fan_out, fan_in) in enumerate(config.layer_shapes()):
        name = f"mlp.linears.{layer}" if layer < config.num_layers else "mlp.linear_sdf"
        shapes.update(linear_shapes(name, fan_out, fan_in, config.weight_norm and layer < config.num_layers))
    return shapes


class NeuralangeloSdf(nn.Module):
    """A ``NeuralSDF``'s signed distance: (N, 3) model-frame points -> (N,) (module doc).

    Build it under ``torch.device("meta")`` and ``load_state_dict(..., assign=True)`` to take
    the checkpoint's tensors without a copy (the reader does).
    """

    def __init__(self, config: NeuralangeloSdfConfig):
        super().__init__()
        self.config = config.validated()
        self.tcnn_encoding = TcnnEncoding(config.grid_config())
        self.mlp = nn.Module()
        self.mlp.linears = nn.ModuleList(linear(o, i, config.weight_norm)
                                         for o, i in config.layer_shapes()[:config.num_layers])
        fan_out, fan_in = config.layer_shapes()[-1]
        self.mlp.linear_sdf = linear(fan_out, fan_in, False)

    def _activation(self, x: torch.Tensor) -> torch.Tensor:
        name = self.config.activation
        if name == "softplus":
            return nn.functional.softplus(x, beta=self.config.softplus_beta, threshold=self.config.softplus_threshold)
        return {"relu": torch.relu, "silu": nn.functional.silu, "abs": torch.abs, "sigmoid": torch.sigmoid,
                "exp": torch.exp, "identity": lambda v: v}[name](x)

    def features(self, points: torch.Tensor) -> torch.Tensor:
        """The MLP's input ``[x, masked grid features]`` (N, 3 + L F)."""
        x = points.to(torch.float32)
        low, high = self.config.range_low, self.config.range_high
        encoded = self.tcnn_encoding((x - low) / (high - low))
        kept = self.config.active_levels * self.config.features if self.config.coarse2fine else encoded.shape[1]
        if kept < encoded.shape[1]:
            encoded = torch.cat([encoded[:, :kept], torch.zeros_like(encoded[:, kept:])], dim=1)
        return torch.cat([x, encoded], dim=-1)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        inputs = self.features(points)
        out = inputs
        for layer in range(self.config.num_layers + 1):
            if layer in self.config.skip:
                out = torch.cat([out, inputs], dim=-1)
            if layer == self.config.num_layers:
                head = self.mlp.linear_sdf
                return out @ head.weight[0] + head.bias[0]
            module = self.mlp.linears[layer]
            out = self._activation(out @ linear_weight(module, self.config.weight_norm).T + module.bias)
        raise AssertionError("unreachable")

    def finest_cell(self) -> float:
        """Edge of the last active level's cell in the model frame: ``(range[1] - range[0]) / S_l``
        (tiny-cuda-nn's scale S_l of that level)."""
        level = (self.config.active_levels if self.config.coarse2fine else self.config.levels) - 1
        scale, _ = level_scales(self.config.grid_config())[level]
        return (self.config.range_high - self.config.range_low) / scale

    def native_gradient(self) -> NativeGradient | None:
        """Neuralangelo's numerical gradient (``compute_gradients``) at its ``normal_eps``; None when
        the run computes its gradients analytically (its normals are then autodiff's)."""
        if self.config.gradient_mode != "numerical":
            return None
        resolutions = level_resolutions(self.config.levels, self.config.min_logres, self.config.max_logres)
        level = self.config.anneal_levels if self.config.coarse2fine else self.config.levels
        rule = (f"1 / resolution of level {level} ({resolutions[level - 1]}; set_normal_epsilon), in model-frame "
                "units" + (": the 4 taps at (+-eps / sqrt 3) along the cube's diagonals" if self.config.taps == 4
                           else ": central differences at +-eps along the axes"))
        return NativeGradient("Neuralangelo", self.config.taps, 1.0 / resolutions[level - 1], rule)


def _describe(config: NeuralangeloSdfConfig) -> str:
    masked = f", {config.active_levels} active" if config.coarse2fine and config.active_levels < config.levels else ""
    return (f"Neuralangelo SDF (hash grid {config.levels} levels x {config.features}{masked}, "
            f"MLP {config.num_layers} x {config.hidden_dim}, iteration {config.iteration})")


LAYOUT = ForeignLayout(NeuralangeloSdfConfig, NeuralangeloSdf, neuralangelo_parameter_shapes, _describe)
"""How a checkpoint holds this network (``config["layout"]``, :data:`hnf_cli.fields.checkpoint.FOREIGN_LAYOUTS`)."""
