"""Feature-grid encodings: multi-resolution hash grid, dense grid and tri-plane.

All encodings are built from plain torch ops (gathers, products, ``bmm``), so
gradients of gradients (``create_graph=True``) work on CPU and CUDA.

Measured choice (benchmarks/bench_fields.py, 2-core CPU, 2^14 points): one Python loop
over levels with per-axis index composition beats a single gather across all levels,
because each level's working set stays in cache; int64 indices, ``tensor[idx]`` gathers
and a batched ``bmm`` for the weighted corner sum were the fastest variants tried.
"""

from __future__ import annotations

import torch
from torch import nn

from hnf_cli.fields.config import FieldConfig

# Hash primes of Instant NGP (Mueller et al. 2022); the first axis is not scrambled.
HASH_PRIMES = (1, 2654435761, 805459861)


def grid_corners(coords: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower corner and fractional position of points in a grid of ``resolution`` cells.

    Parameters
    ----------
    coords : (N, d) float tensor in [-1, 1]^d (values outside extrapolate linearly).
    resolution : number of cells per axis; vertices are 0..resolution.

    Returns
    -------
    corner : (N, d) int64 lower vertex, clamped to 0..resolution-1.
    frac : (N, d) float offset from that vertex in cell units.
    """
    pos = (coords + 1.0) * (0.5 * resolution)
    corner = torch.floor(pos).clamp_(0, resolution - 1)
    return corner.long(), pos - corner


def combine_axes(parts: torch.Tensor, op: str) -> torch.Tensor:
    """Combine per-axis values of the 2 corner choices into all 2^d corners.

    ``parts`` is (N, d, 2); the result is (N, 2^d) with corner c taking
    ``parts[:, i, bit_i(c)]`` on each axis i, combined with ``+``, ``^`` or ``*``.
    Axis 0 is the fastest-varying bit, so corner c = sum_i bit_i * 2^i.
    """
    n, d, _ = parts.shape
    out = parts[:, d - 1]
    for axis in range(d - 2, -1, -1):
        a = out.unsqueeze(-1)
        b = parts[:, axis].reshape(n, *([1] * (out.dim() - 1)), 2)
        if op == "+":
            out = a + b
        elif op == "^":
            out = a ^ b
        else:
            out = a * b
    return out.reshape(n, 2**d)


def corner_indices(corner: torch.Tensor, resolution: int, table_size: int | None) -> torch.Tensor:
    """Row indices of the 2^d corners of each point's cell.

    Dense (``table_size`` None): ``x + (N+1) y + (N+1)^2 z``. Hashed: XOR over axes of
    ``coord_i * pi_i``, modulo the table size (a power of two); int64 products followed by
    ``& (T-1)`` reproduce Instant NGP's uint32 wrap-around.
    """
    d = corner.shape[-1]
    if table_size is None:
        strides = [(resolution + 1) ** i for i in range(d)]
    else:
        strides = list(HASH_PRIMES[:d])
    stride = torch.tensor(strides, dtype=torch.int64, device=corner.device)
    low = corner * stride
    parts = torch.stack([low, low + stride], dim=-1)  # (N, d, 2)
    if table_size is None:
        return combine_axes(parts, "+")
    return combine_axes(parts, "^") & (table_size - 1)


def corner_weights(frac: torch.Tensor) -> torch.Tensor:
    """Multilinear interpolation weights (N, 2^d) of the corners, in corner order."""
    return combine_axes(torch.stack([1.0 - frac, frac], dim=-1), "*")


def interpolate_grid(table: torch.Tensor, coords: torch.Tensor, resolution: int,
                     table_size: int | None) -> torch.Tensor:
    """Multilinearly interpolate grid features at ``coords``.

    table : (rows, F) features; coords : (N, d); returns (N, F).
    """
    corner, frac = grid_corners(coords, resolution)
    index = corner_indices(corner, resolution, table_size)
    weights = corner_weights(frac).to(table.dtype)
    feats = table[index]  # (N, 2^d, F)
    return torch.bmm(weights.unsqueeze(1), feats).squeeze(1)


class MultiResolutionGrid(nn.Module):
    """Instant NGP hash grid (``arch='ngp'``) or dense multi-resolution grid (``'dense'``).

    Maps (N, m) points in [-1, 1]^m to (N, L*F) concatenated level features.
    """

    def __init__(self, config: FieldConfig):
        super().__init__()
        self.dim = config.dim
        self.resolutions = config.resolutions()
        table_size = 2**config.log2_table_size
        self.table_sizes: list[int | None] = []
        tables = []
        for res in self.resolutions:
            vertices = (res + 1) ** config.dim
            hashed = config.arch == "ngp" and vertices > table_size
            self.table_sizes.append(table_size if hashed else None)
            rows = table_size if hashed else vertices
            tables.append(nn.Parameter(torch.empty(rows, config.features).uniform_(-config.init_scale, config.init_scale)))
        self.tables = nn.ParameterList(tables)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        feats = [interpolate_grid(table, points, res, size)
                 for table, res, size in zip(self.tables, self.resolutions, self.table_sizes)]
        return torch.cat(feats, dim=-1)


class TriPlane(nn.Module):
    """Tri-plane encoding: bilinear features from the XY, YZ and XZ planes, summed.

    In 2D there is a single plane. Maps (N, m) points to (N, F).
    """

    PLANES_3D = ((0, 1), (1, 2), (0, 2))

    def __init__(self, config: FieldConfig):
        super().__init__()
        self.resolution = config.max_res - 1  # max_res texels per side = max_res - 1 cells
        self.axes = self.PLANES_3D if config.dim == 3 else ((0, 1),)
        rows = config.max_res**2
        self.planes = nn.ParameterList([
            nn.Parameter(torch.empty(rows, config.features).uniform_(-config.init_scale, config.init_scale))
            for _ in self.axes
        ])

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        out = None
        for plane, axes in zip(self.planes, self.axes):
            feat = interpolate_grid(plane, points[:, list(axes)], self.resolution, None)
            out = feat if out is None else out + feat
        return out


def build_encoding(config: FieldConfig) -> nn.Module:
    """The encoding module for ``config.arch``."""
    if config.arch == "triplane":
        return TriPlane(config)
    return MultiResolutionGrid(config)
