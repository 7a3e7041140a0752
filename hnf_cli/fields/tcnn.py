"""tiny-cuda-nn's grid encoding and bias-free MLPs in plain PyTorch (the ``tcnn`` layout).

The forward pass follows tiny-cuda-nn's public definitions (``encodings/grid.h``,
``common_device.h``, ``networks/fully_fused_mlp.cu``), in float32:

- level l has the float scale ``S_l = exp2(l * log2(per_level_scale)) * base_resolution - 1``
  and ``R_l = ceil(S_l) + 1`` vertices per axis;
- a point x in [0, 1]^m has position ``p = S_l * x + 0.5`` (one rounding, as CUDA's fused
  multiply-add), lower corner ``floor(p)`` (as uint32: below 0 it wraps) and weight
  ``t = p - floor(p)``; ``Smoothstep`` uses ``t^2 (3 - 2t)``, ``Nearest`` takes the corner;
  nothing is clamped: dense and tiled levels wrap around, as tiny-cuda-nn's do;
- level l holds ``P_l = min(next_multiple_of_8(R_l^m), 2^log2_hashmap_size)`` rows (Hash;
  Tiled: ``min(., base_resolution^m)``; Dense: no min), at the running sum of the P's;
- a corner's row is ``x + y R + z R^2`` (uint32, summed while the stride fits the table),
  or, on hashed levels (table smaller than the grid), ``XOR_i(c_i * pi_i)`` in uint32, then
  ``% P_l``; feature f of level l is output channel ``l * F + f``;
- corners are summed in tiny-cuda-nn's order (bit i of the corner number is axis i), each
  weight the product of its axis factors in axis order.

uint32 products are emulated in int64 without overflow (:func:`mul_u32`). Parameters are
float32 tensors: fp16 weights of a source are widened exactly, and evaluated in float32
(tiny-cuda-nn accumulates fp16 grids in fp16; that rounding is not reproduced).
Derivatives of any order come from autograd (gathers are :class:`GatherRows`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.encodings import GatherRows

MASK32 = 0xFFFFFFFF
HASH_FACTORS = {
    "CoherentPrime": (1, 2654435761, 805459861, 3674653429, 2097192037, 1434869437, 2165219737),
    "Prime": (1958374283, 2654435761, 805459861, 3674653429, 2097192037, 1434869437, 2165219737),
    "ReversedPrime": (2165219737, 1434869437, 2097192037, 3674653429, 805459861, 2654435761, 1958374283),
}
"""tiny-cuda-nn's hash factors per hash type (``prime_hash``, ``coherent_prime_hash``, ...)."""
K_ACT = 10.0
"""tiny-cuda-nn's sharpness of Softplus and Squareplus (``K_ACT`` in common_device.h)."""
MAX_LEVEL_PARAMS = 0xFFFFFFFF // 2
"""tiny-cuda-nn caps a level's dense size at uint32 max / 2 before rounding to 8."""


def level_scales(config: FieldConfig) -> list[tuple[float, int]]:
    """(S_l, R_l) of each level: the float32 scale and the vertices per axis.

    >>> level_scales(FieldConfig(layout="tcnn", levels=3, base_resolution=16, per_level_scale=2.0))
    [(15.0, 16), (31.0, 32), (63.0, 64)]
    """
    log2_scale = np.float32(np.log2(np.float32(config.per_level_scale)))
    out = []
    for level in range(config.levels):
        scale = np.float32(np.exp2(np.float32(level) * log2_scale)) * np.float32(config.base_resolution)
        scale = float(np.float32(scale - np.float32(1.0)))
        out.append((scale, int(math.ceil(scale)) + 1))
    return out


def level_tables(config: FieldConfig) -> list[tuple[int, int]]:
    """(offset, rows) of each level in the one parameter table, as tiny-cuda-nn lays it out.

    >>> level_tables(FieldConfig(layout="tcnn", dim=3, levels=2, base_resolution=4, log2_table_size=6))
    [(0, 64), (64, 64)]
    """
    offset, out = 0, []
    for _, resolution in level_scales(config):
        rows = min(resolution**config.dim, MAX_LEVEL_PARAMS)
        rows = -(-rows // 8) * 8
        if config.grid_type == "Tiled":
            rows = min(rows, config.base_resolution**config.dim)
        elif config.grid_type == "Hash":
            rows = min(rows, 2**config.log2_table_size)
        out.append((offset, rows))
        offset += rows
    return out


def mul_u32(values: torch.Tensor, factor: int) -> torch.Tensor:
    """``values * factor`` modulo 2^32 for int64 ``values`` in [0, 2^32) and a uint32 factor,
    computed in 16-bit halves so no int64 product overflows."""
    low, high = factor & 0xFFFF, factor >> 16
    return (values * low + (((values * high) & 0xFFFF) << 16)) & MASK32


def corner_rows(grid: torch.Tensor, resolution: int, rows: int, config: FieldConfig) -> torch.Tensor:
    """Rows (within the level) of the 2^m corners of each point's cell, (N, 2^m) int64.

    ``grid`` (N, m) holds the lower corners as uint32 values in int64; corner c takes
    ``grid_i + bit_i(c)`` on axis i. The dense index sums ``c_i * R^i`` (uint32) over the
    axes whose stride does not exceed the table; hashed levels of a Hash grid (table
    smaller than the grid) XOR ``c_i * pi_i``; either is taken modulo the rows. Each axis's
    two products are computed once and combined over the corners.
    """
    n, dim = grid.shape
    both = torch.stack([grid, (grid + 1) & MASK32], dim=-1)  # (N, m, 2)
    strides, stride = [], 1
    for _ in range(dim):
        if stride > rows:
            break
        strides.append(stride)
        stride = (stride * resolution) & MASK32
    hashed = config.grid_type == "Hash" and rows < stride
    factors = HASH_FACTORS[config.hash] if hashed else strides + [0] * (dim - len(strides))
    terms = [mul_u32(both[:, axis], factors[axis]) for axis in range(dim)]  # each (N, 2)
    out = terms[0]
    for axis in range(1, dim):  # [bit of this axis, corners so far] -> corner number bit * 2^axis + previous
        a, b = out.unsqueeze(1), terms[axis].unsqueeze(-1)
        out = (a ^ b if hashed else a + b).reshape(n, -1)
    return (out & MASK32) % rows


def corner_weights(factors: torch.Tensor) -> torch.Tensor:
    """Interpolation weights (N, 2^m) of the corners from the per-axis factors (N, m, 2)
    (``1 - t_i`` and ``t_i``), each the product of its axis factors in axis order, as
    tiny-cuda-nn multiplies them."""
    n, dim, _ = factors.shape
    out = factors[:, 0]
    for axis in range(1, dim):
        out = (out.unsqueeze(1) * factors[:, axis].unsqueeze(-1)).reshape(n, -1)
    return out


class TcnnGrid(nn.Module):
    """tiny-cuda-nn's GridEncoding: (N, m) points -> (N, L * F) level features.

    Points are fed as is (``input_map="unit"``) or as (x + 1) / 2 (``"signed"``). The one
    parameter ``params`` (total rows, F) is tiny-cuda-nn's flat encoding parameter vector
    reshaped row by row (parameter ``(offset_l + idx) * F + f``).
    """

    def __init__(self, config: FieldConfig):
        super().__init__()
        self.config = config
        self.scales = level_scales(config)
        self.tables = level_tables(config)
        total = sum(rows for _, rows in self.tables)
        self.params = nn.Parameter(torch.empty(total, config.features).uniform_(-1e-4, 1e-4))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = points.to(torch.float32)
        if self.config.input_map == "signed":
            x = (x + 1.0) * 0.5
        parts = [self._level(x, scale, resolution, offset, rows)
                 for (scale, resolution), (offset, rows) in zip(self.scales, self.tables)]
        index = torch.stack([i for i, _ in parts], dim=1)  # (N, L, 2^m) rows of the one table
        # one gather for all levels: its backward scatters into one zero table, not one per level
        values = GatherRows.apply(self.params, index)  # (N, L, 2^m, F)
        if self.config.interpolation == "Nearest":
            return values[:, :, 0].reshape(len(x), -1)
        weights = torch.stack([w for _, w in parts], dim=1).unsqueeze(-1)  # (N, L, 2^m, 1)
        out = weights[:, :, 0] * values[:, :, 0]
        for c in range(1, values.shape[2]):  # summed corner by corner, in tiny-cuda-nn's order
            out = out + weights[:, :, c] * values[:, :, c]
        return out.reshape(len(x), -1)  # channel l * F + f

    def forward_with_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (N, L*F) (equal to :meth:`forward`) and their derivatives with respect to
        the points (N, m, L*F), in closed form: axis i's factor of each corner weight is
        replaced by its derivative, ``-+ dt_i/dx_i`` with ``dt/dx = S_l`` (Linear; times
        ``6 t (1 - t)`` for Smoothstep, times 1/2 for the signed input map; Nearest: 0)."""
        x = points.to(torch.float32)
        chain = 0.5 if self.config.input_map == "signed" else 1.0
        if self.config.input_map == "signed":
            x = (x + 1.0) * 0.5
        parts = [self._level(x, scale, resolution, offset, rows, slope=scale * chain)
                 for (scale, resolution), (offset, rows) in zip(self.scales, self.tables)]
        index = torch.stack([p[0] for p in parts], dim=1)
        values = GatherRows.apply(self.params, index)  # (N, L, 2^m, F)
        n, levels, _, features = values.shape
        if self.config.interpolation == "Nearest":
            value = values[:, :, 0].reshape(n, -1)
            return value, value.new_zeros(n, x.shape[1], levels * features)
        weights = torch.stack([p[1] for p in parts], dim=1).unsqueeze(-1)
        value = weights[:, :, 0] * values[:, :, 0]
        for c in range(1, values.shape[2]):
            value = value + weights[:, :, c] * values[:, :, c]
        slopes = torch.stack([p[2] for p in parts], dim=1)  # (N, L, m, 2^m)
        grad = torch.einsum("nlmc,nlcf->nmlf", slopes, values)
        return value.reshape(n, -1), grad.reshape(n, x.shape[1], levels * features)

    def _level(self, x: torch.Tensor, scale: float, resolution: int, offset: int, rows: int,
               slope: float | None = None) -> tuple[torch.Tensor, ...]:
        """Table rows (N, 2^m) of a level's corners, their weights (N, 2^m) and, given the
        slope dt/dx, the weights' derivatives (N, m, 2^m)."""
        # one rounding of scale * x + 0.5 (CUDA contracts it to a fused multiply-add)
        pos = (x.to(torch.float64) * scale + 0.5).to(torch.float32)
        floor = torch.floor(pos).detach()
        t = pos - floor
        grid = floor.to(torch.int64) & MASK32  # (uint32)(int)floor
        index = corner_rows(grid, resolution, rows, self.config) + offset
        if self.config.interpolation == "Nearest":
            return index, None
        dt = None if slope is None else torch.full_like(t, slope)
        if self.config.interpolation == "Smoothstep":
            if dt is not None:
                dt = dt * 6.0 * t * (1.0 - t)
            t = t * t * (3.0 - 2.0 * t)
        factors = torch.stack([1.0 - t, t], dim=-1)  # (N, m, 2)
        if dt is None:
            return index, corner_weights(factors)
        d_factors = torch.stack([-dt, dt], dim=-1)
        slopes = [corner_weights(torch.cat([factors[:, :i], d_factors[:, i:i + 1], factors[:, i + 1:]], dim=1))
                  for i in range(x.shape[1])]
        return index, corner_weights(factors), torch.stack(slopes, dim=1)


class TcnnActivation(nn.Module):
    """tiny-cuda-nn's activation ``name`` (common_device.h), elementwise.

    Softplus is ``log(exp(10 x) + 1) / 10`` written stably (tiny-cuda-nn's float32 formula
    overflows to inf above x = 8.8; below that the two agree to float32 rounding).
    """

    def __init__(self, name: str):
        super().__init__()
        self.name = name

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        name = self.name
        if name == "None":
            return x
        if name == "ReLU":
            return torch.relu(x)
        if name == "LeakyReLU":
            return torch.where(x > 0, x, 0.01 * x)
        if name == "Exponential":
            return torch.exp(x)
        if name == "Sine":
            return torch.sin(x)
        if name == "Sigmoid":
            return torch.sigmoid(x)
        if name == "Squareplus":
            y = x * K_ACT
            return 0.5 * (y + torch.sqrt(y * y + 4.0)) / K_ACT
        if name == "Softplus":
            return torch.nn.functional.softplus(x, beta=K_ACT, threshold=20.0)
        if name == "Tanh":
            return torch.tanh(x)
        raise ValueError(f"unknown tiny-cuda-nn activation {name!r}")

    def derivative(self, x: torch.Tensor) -> torch.Tensor:
        """d activation / dx at the pre-activations ``x``."""
        name = self.name
        if name == "None":
            return torch.ones_like(x)
        if name == "ReLU":
            return (x > 0).to(x.dtype)
        if name == "LeakyReLU":
            return torch.where(x > 0, torch.ones_like(x), torch.full_like(x, 0.01))
        if name == "Exponential":
            return torch.exp(x)
        if name == "Sine":
            return torch.cos(x)
        if name == "Sigmoid":
            s = torch.sigmoid(x)
            return s * (1.0 - s)
        if name == "Squareplus":
            y = x * K_ACT
            return 0.5 * (1.0 + y / torch.sqrt(y * y + 4.0))
        if name == "Softplus":
            return torch.sigmoid(x * K_ACT)
        return 1.0 - torch.tanh(x) ** 2  # Tanh

    def extra_repr(self) -> str:
        return self.name


def tcnn_from_native(native: FieldConfig) -> FieldConfig:
    """The tcnn-layout twin of a native ngp / dense config, as ``hnf train --layout tcnn`` builds
    it: same levels, features, table size and MLP, ``base_resolution = min_res`` and
    ``per_level_scale = (max_res / min_res)^(1 / (levels - 1))``, fed (x + 1) / 2 of points in
    [-1, 1]^m, so that sigma and h keep their meaning.

    >>> tcnn_from_native(FieldConfig.preset("ngp")).per_level_scale  # instant-ngp's 16 levels to 2048
    1.3819128799677173
    """
    if native.arch == "triplane":
        from hnf_cli.errors import HnfUsageError

        raise HnfUsageError("the tcnn layout has hash and dense grids only; use --arch ngp or dense with "
                            "--layout tcnn")
    step = (native.max_res / native.min_res) ** (1.0 / (native.levels - 1)) if native.levels > 1 else 1.0
    return FieldConfig(layout="tcnn", arch=native.arch, dim=native.dim, out_dim=native.out_dim,
                       levels=native.levels, features=native.features, log2_table_size=native.log2_table_size,
                       base_resolution=native.min_res, per_level_scale=step,
                       grid_type="Hash" if native.arch == "ngp" else "Dense", hidden=native.hidden,
                       layers=native.layers, input_map="signed").validated()


def tcnn_mlp(config: FieldConfig) -> nn.Sequential:
    """tiny-cuda-nn's MLP without padding: bias-free ``nn.Linear`` layers (weight [out, in],
    row-major as tiny-cuda-nn stores them) input -> hidden^layers -> output, each followed by
    the configured activation. Initialised as tiny-cuda-nn does (Xavier uniform)."""
    widths = [config.encoding_width] + [config.hidden] * config.layers + [config.out_dim]
    modules: list[nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(zip(widths[:-1], widths[1:])):
        linear = nn.Linear(fan_in, fan_out, bias=False)
        if linear.weight.device.type != "meta":
            nn.init.xavier_uniform_(linear.weight)
        last = i == len(widths) - 2
        modules += [linear, TcnnActivation(config.output_activation if last else config.activation)]
    return nn.Sequential(*modules)


def mlp_shapes(config: FieldConfig) -> list[tuple[int, int]]:
    """[out, in] of each weight matrix of :func:`tcnn_mlp` (unpadded)."""
    widths = [config.encoding_width] + [config.hidden] * config.layers + [config.out_dim]
    return list(zip(widths[1:], widths[:-1]))


def tcnn_parameter_count(config: FieldConfig) -> int:
    """Floats of the tcnn field's weights: the grid's rows x F plus the unpadded MLP."""
    grid = sum(rows for _, rows in level_tables(config)) * config.features
    return grid + sum(o * i for o, i in mlp_shapes(config))
