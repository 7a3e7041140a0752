"""The SDF network of nerfstudio's and sdfstudio's ``SDFField``, rebuilt in plain PyTorch.

What ``SDFField.forward_geonetwork(x)[:, 0]`` computes (nerfstudio 1.1.5
``fields/sdf_field.py``; sdfstudio at 370902a), for points x in the run's scene frame:

1. grid features (``use_grid_feature``): the scene contraction (``||x||_inf < 1``: x, else
   ``(2 - 1 / ||x||_inf) x / ||x||_inf``, into [-2, 2]^3), mapped by ``(p + 2) / 4`` to
   [0, 1]^3 and fed to tiny-cuda-nn's HashGrid or DenseGrid (hnf's tcnn-layout
   :class:`~hnf_cli.fields.tcnn.TcnnGrid`, so the checkpoint's flat ``encoding.params`` loads
   as is); without them, zeros of the same width;
2. the positional encoding ``sin`` then ``cos`` of ``c x 2^f`` for f = 0..F-1, laid out axis
   by axis (``c = 2 pi`` in nerfstudio, 1 in sdfstudio), of the raw x (nerfstudio) or of the
   contracted x (sdfstudio, whose callers contract first);
3. the geometry MLP on ``[x, pe, grid]``: ``num_layers + 1`` linear layers ``glin0..`` (weight
   norm: ``W = g v / |v|`` row by row), Softplus(beta = 100) after all but the last, and
   before layer 4 (``skip_in``) the input concatenated again and divided by sqrt(2);
4. channel 0 of the output is the SDF (in scene units).

hnf evaluates it at normalised points x_n and turns them into scene points first by the
dataparser's rotation (``frame_rotation``; translation and scale are the checkpoint's frame).
Only the SDF row of the last layer is computed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.checkpoint import ForeignLayout, settings_from_dict, settings_to_dict
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.mlp_parts import linear, linear_shapes, softplus_skip_sdf
from hnf_cli.fields.tcnn import TcnnGrid, level_tables

__all__ = ["NerfstudioSdf", "NerfstudioSdfConfig", "TcnnEncoding", "nerfstudio_parameter_shapes"]

IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class NerfstudioSdfConfig:
    """The settings of an ``SDFField``'s geometry network (saved in imported checkpoints)."""

    flavour: str = "nerfstudio"
    """``nerfstudio`` (PE of the raw points, with 2 pi) or ``sdfstudio`` (of the contracted points, without)."""
    num_layers: int = 8
    hidden_dim: int = 256
    geo_feat_dim: int = 256
    skip_in: tuple[int, ...] = (4,)
    use_grid_feature: bool = True
    grid_type: str = "Hash"
    """``Hash`` (HashGrid) or ``Dense`` (DenseGrid)."""
    num_levels: int = 16
    features_per_level: int = 2
    log2_hashmap_size: int = 19
    base_res: int = 16
    max_res: int = 2048
    smoothstep: bool = True
    pe_frequencies: int = 6
    use_position_encoding: bool = True
    contraction: str = "inf"
    """``inf`` (nerfstudio's SurfaceModel, sdfstudio's default), ``l2`` or ``none``."""
    weight_norm: bool = True
    softplus_beta: float = 100.0
    frame_rotation: tuple[float, ...] = IDENTITY
    """Row-major 3x3 rotation from the checkpoint's frame to the run's scene frame."""
    dim: int = 3
    out_dim: int = 1
    arch: str = "nerfstudio-sdf"
    layout: str = "nerfstudio"

    def grid_config(self) -> FieldConfig:
        """The tcnn-layout config of the grid (its MLP fields are placeholders, unused)."""
        levels = self.num_levels
        scale = math.exp((math.log(self.max_res) - math.log(self.base_res)) / (levels - 1)) if levels > 1 else 1.0
        return FieldConfig(layout="tcnn", arch="ngp" if self.grid_type == "Hash" else "dense", dim=3, levels=levels,
                           features=self.features_per_level, log2_table_size=self.log2_hashmap_size,
                           base_resolution=self.base_res, per_level_scale=scale, grid_type=self.grid_type,
                           interpolation="Smoothstep" if self.smoothstep else "Linear", hidden=64, layers=1,
                           input_map="unit").validated()

    @property
    def grid_width(self) -> int:
        return self.num_levels * self.features_per_level

    @property
    def input_width(self) -> int:
        return 3 + 3 * 2 * self.pe_frequencies + self.grid_width

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of glin0 .. glin{num_layers}."""
        dims = [self.input_width] + [self.hidden_dim] * self.num_layers + [1 + self.geo_feat_dim]
        shapes = []
        for layer in range(len(dims) - 1):
            fan_in = dims[layer]
            fan_out = dims[layer + 1] - dims[0] if layer + 1 in self.skip_in else dims[layer + 1]
            shapes.append((fan_out, fan_in))
        return shapes

    def validated(self) -> NerfstudioSdfConfig:
        """This config if its values are in range; else :class:`HnfUsageError` naming the key."""
        def whole(name: str, low: int, high: int) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise HnfUsageError(f"{name} must be an integer in {low}..{high}, got {value!r}")

        for name, low, high in (("num_layers", 1, 32), ("hidden_dim", 1, 4096), ("geo_feat_dim", 0, 4096),
                                ("num_levels", 1, 64), ("features_per_level", 1, 64), ("log2_hashmap_size", 4, 30),
                                ("base_res", 1, 2**16), ("max_res", 1, 2**20), ("pe_frequencies", 0, 32)):
            whole(name, low, high)
        if self.flavour not in ("nerfstudio", "sdfstudio"):
            raise HnfUsageError(f"flavour must be nerfstudio or sdfstudio, got {self.flavour!r}")
        if self.grid_type not in ("Hash", "Dense"):
            raise HnfUsageError(f"grid_type must be Hash or Dense, got {self.grid_type!r}")
        if self.contraction not in ("inf", "l2", "none"):
            raise HnfUsageError(f"contraction must be inf, l2 or none, got {self.contraction!r}")
        if not (isinstance(self.softplus_beta, (int, float)) and 0 < self.softplus_beta < 1e6):
            raise HnfUsageError(f"softplus_beta must be a positive number, got {self.softplus_beta!r}")
        if len(self.frame_rotation) != 9 or not all(isinstance(v, (int, float)) and math.isfinite(v)
                                                    for v in self.frame_rotation):
            raise HnfUsageError("frame_rotation must be 9 finite numbers (a row-major 3x3 rotation)")
        if any(not isinstance(s, int) or isinstance(s, bool) for s in self.skip_in):
            raise HnfUsageError(f"skip_in must be layer numbers, got {self.skip_in!r}")
        if self.max_res < self.base_res:
            raise HnfUsageError(f"max_res ({self.max_res}) is below base_res ({self.base_res})")
        self.grid_config()
        return self

    def to_dict(self) -> dict[str, Any]:
        return settings_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NerfstudioSdfConfig:
        return settings_from_dict(cls, data)


def nerfstudio_parameter_shapes(config: NerfstudioSdfConfig) -> dict[str, torch.Size]:
    """Weight names and shapes of :class:`NerfstudioSdf` (as ``_model.field.*`` names them)."""
    rows = sum(r for _, r in level_tables(config.grid_config()))
    shapes = {"encoding.params": torch.Size([rows * config.features_per_level])}
    for layer, (fan_out, fan_in) in enumerate(config.layer_shapes()):
        shapes.update(linear_shapes(f"glin{layer}", fan_out, fan_in, config.weight_norm))
    return shapes


class TcnnEncoding(nn.Module):
    """tiny-cuda-nn's grid as ``tcnn.Encoding`` holds it: one flat parameter vector ``params``
    (level-major, then row-major [rows, F]) and ``n_output_dims``; (N, 3) in [0, 1]^3 -> (N, L F)."""

    def __init__(self, config: FieldConfig):
        super().__init__()
        self.grid = TcnnGrid(config)
        rows, features = self.grid.params.shape
        del self.grid.params
        self.params = nn.Parameter(torch.zeros(rows * features))
        self.features = features
        self.n_output_dims = config.levels * features

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        self.grid.params = self.params.view(-1, self.features)  # a view: gradients reach the flat vector
        return self.grid(points)


class NerfstudioSdf(nn.Module):
    """An ``SDFField``'s signed distance: (N, 3) normalised points -> (N,) (module doc)."""

    def __init__(self, config: NerfstudioSdfConfig):
        super().__init__()
        self.config = config.validated()
        self.encoding = TcnnEncoding(config.grid_config())
        for layer, (fan_out, fan_in) in enumerate(config.layer_shapes()):
            setattr(self, f"glin{layer}", linear(fan_out, fan_in, config.weight_norm))
        self.register_buffer("rotation", torch.tensor(config.frame_rotation, dtype=torch.float32).reshape(3, 3),
                             persistent=False)
        self.register_buffer("frequencies", 2.0 ** torch.arange(config.pe_frequencies, dtype=torch.float32),
                             persistent=False)

    def finest_cell(self) -> float | None:
        """Finest grid cell edge in hnf's normalised frame (:mod:`hnf_cli.length_scales`): the
        grid's vertices are 1 / S apart on [0, 1]^3, which ``(p + 2) / 4`` maps from [-2, 2]^3
        of the contracted scene, so 4 / S in the scene; the contraction is the identity inside
        the unit ball (where scenes are placed), and normalised points differ from scene points
        by a rotation only. None without grid features."""
        if not self.config.use_grid_feature:
            return None
        scale = max(scale for scale, _ in self.encoding.grid.scales)
        return 4.0 / scale if scale > 0 else None

    def contract(self, x: torch.Tensor) -> torch.Tensor:
        """nerfstudio's SceneContraction of the configured norm."""
        if self.config.contraction == "none":
            return x
        order = float("inf") if self.config.contraction == "inf" else 2
        magnitude = torch.linalg.vector_norm(x, ord=order, dim=-1, keepdim=True)
        safe = magnitude.clamp_min(1.0)  # where |x| < 1 the first branch is taken; no division by ~0
        return torch.where(magnitude < 1, x, (2 - 1 / safe) * (x / safe))

    def positional_encoding(self, x: torch.Tensor) -> torch.Tensor:
        scale = 2 * math.pi if self.config.flavour == "nerfstudio" else 1.0
        scaled = (scale * x).unsqueeze(-1) * self.frequencies  # (N, 3, F), axis by axis
        scaled = scaled.reshape(len(x), -1)
        encoded = torch.cat([torch.sin(scaled), torch.cos(scaled)], dim=-1)
        return encoded if self.config.use_position_encoding else torch.zeros_like(encoded)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = points.to(torch.float32) @ self.rotation.T  # scene coordinates
        contracted = self.contract(x)
        if self.config.flavour == "sdfstudio":
            x = contracted  # sdfstudio's callers contract before the network
        if self.config.use_grid_feature:
            features = self.encoding((contracted + 2.0) / 4.0)
        else:
            features = x.new_zeros(len(x), self.config.grid_width)
        inputs = torch.cat([x, self.positional_encoding(x), features], dim=-1)
        layers = [getattr(self, f"glin{layer}") for layer in range(len(self.config.layer_shapes()))]
        config = self.config
        return softplus_skip_sdf(inputs, layers, config.weight_norm, config.skip_in, config.softplus_beta)


def _describe(config: NerfstudioSdfConfig) -> str:
    return (f"nerfstudio SDF ({config.grid_type} grid {config.num_levels} levels x {config.features_per_level}, "
            f"MLP {config.num_layers} x {config.hidden_dim})")


LAYOUT = ForeignLayout(NerfstudioSdfConfig, NerfstudioSdf, nerfstudio_parameter_shapes, _describe)
"""How a checkpoint holds this network (``config["layout"]``, :data:`hnf_cli.fields.checkpoint.FOREIGN_LAYOUTS`)."""
