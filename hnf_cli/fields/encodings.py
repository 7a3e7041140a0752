"""Feature-grid encodings: multi-resolution hash grid, dense grid and tri-plane.

All encodings are built from plain torch ops (gathers, products, ``bmm``), so
gradients of gradients (``create_graph=True``) work on CPU and CUDA.

Measured choice (benchmarks/bench_fields.py, 2-core CPU, 2^14 points): one Python loop
over levels with per-axis index composition beats a single gather across all levels,
because each level's working set stays in cache; int64 lookup indices and embedding-style
gathers were the fastest variants tried. Corner indices, weights and gathered features are
axis-major ((2^d, N), (2^d, N, F)): every elementwise op runs over N contiguous values
(2.5x faster per level than with the 2^d corners as the last axis, eager).
"""

from __future__ import annotations

import torch
from torch import nn

from hnf_cli.fields.config import FieldConfig

# Hash primes of Instant NGP (Mueller et al. 2022); the first axis is not scrambled.
HASH_PRIMES = (1, 2654435761, 805459861)
# Indices are computed in int32: products wrap modulo 2^32 exactly like Instant NGP's
# uint32 arithmetic, so the low bits kept by ``& (T-1)`` are the same, and int32 halves
# the memory traffic of the index computation (measured faster on CPU).
INDEX_DTYPE = torch.int32


def _as_int32(value: int) -> int:
    """The int32 with the same low 32 bits as ``value`` (two's complement)."""
    value &= 0xFFFFFFFF
    return value - (1 << 32) if value >= (1 << 31) else value


def _pairs_as_complex(table: torch.Tensor) -> bool:
    """Whether rows of ``table`` are float32 pairs that can be viewed as complex64.

    Not under ``torch.compile``: inductor has no complex kernels, and the plain gather it
    generates is faster than either eager variant (measured 4x on the whole field)."""
    return (not torch.compiler.is_compiling() and table.dtype == torch.float32 and table.shape[-1] == 2
            and table.is_contiguous() and table.device.type == "cpu")


class GatherRows(torch.autograd.Function):
    """``table[index]`` with a fast backward: embedding lookup forward, ``index_add_`` back.

    Measured per level of 2^14 x 8 lookups in a 2^19 x 2 table (CPU): plain advanced
    indexing 1.1 ms forward / 2.5 ms backward (``index_put_`` with accumulate);
    ``embedding`` 0.33 ms / ``index_add_`` 1.5 ms. Its backward is :class:`ScatterRows`
    and vice versa, so derivatives of any order exist (double backward for fine-tuning).
    """

    @staticmethod
    def forward(ctx, table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(index)
        ctx.rows = table.shape[0]
        return _gather(table, index)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (index,) = ctx.saved_tensors
        return ScatterRows.apply(grad, index, ctx.rows), None


class ScatterRows(torch.autograd.Function):
    """Sum ``values`` (..., F) into a zero (rows, F) table at ``index`` (...,)."""

    @staticmethod
    def forward(ctx, values: torch.Tensor, index: torch.Tensor, rows: int) -> torch.Tensor:
        ctx.save_for_backward(index)
        out = values.new_zeros(rows, values.shape[-1])
        _scatter_into(out, index, values)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (index,) = ctx.saved_tensors
        return GatherRows.apply(grad, index), None, None


def grid_corners(coords: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower corner and fractional position of points in a grid of ``resolution`` cells, axis-major.

    Parameters
    ----------
    coords : (N, d) float tensor in [-1, 1]^d (values outside extrapolate linearly).
    resolution : number of cells per axis; vertices are 0..resolution.

    Returns
    -------
    corner : (d, N) int32 lower vertex, clamped to 0..resolution-1.
    frac : (d, N) float offset from that vertex in cell units.

    Axis-major (one contiguous row of N per axis), as are the (2^d, N) corner indices and
    weights built from them: every elementwise op then runs over N contiguous values. With
    the points along the last axis of width 2^d the same ops took 2.5x as long per level
    (eager, one thread, 2^14 points: 3.19 ms against 1.27 ms for a whole hashed level).
    """
    pos = (coords.T + 1.0) * (0.5 * resolution)
    corner = torch.floor(pos).clamp_(0, resolution - 1)
    return corner.to(INDEX_DTYPE), pos - corner


def combine_axes(parts: list[torch.Tensor], op: str) -> torch.Tensor:
    """Combine per-axis values of the 2 corner choices into all 2^d corners.

    ``parts`` holds d tensors (2, N), one per axis (row 0: the lower corner's value, row 1:
    the upper's); the result is (2^d, N) with corner c taking ``parts[i][bit_i(c)]`` on each
    axis i, combined with ``+``, ``^`` or ``*``. Axis 0 is the fastest-varying bit, so
    corner c = sum_i bit_i * 2^i.
    """
    d = len(parts)
    out = parts[d - 1]
    for axis in range(d - 2, -1, -1):
        a = out.unsqueeze(-2)  # (2, ..., 2, 1, N): the axes combined so far, slower bits first
        b = parts[axis]
        if op == "+":
            out = a + b
        elif op == "^":
            out = a ^ b
        else:
            out = a * b
    return out.reshape(2**d, -1)


def corner_indices(corner: torch.Tensor, resolution: int, table_size: int | None) -> torch.Tensor:
    """Row indices (2^d, N) of the 2^d corners of each point's cell; ``corner`` is (d, N).

    Dense (``table_size`` None): ``x + (N+1) y + (N+1)^2 z``. Hashed: XOR over axes of
    ``coord_i * pi_i``, modulo the table size (a power of two); wrapping int32 products
    followed by ``& (T-1)`` reproduce Instant NGP's uint32 arithmetic.
    """
    d = corner.shape[0]
    if table_size is None:
        strides = [(resolution + 1) ** i for i in range(d)]
    else:
        strides = [_as_int32(p) for p in HASH_PRIMES[:d]]
    parts = []
    for axis, stride in enumerate(strides):
        low = corner[axis] * stride
        parts.append(torch.stack([low, low + stride]))
    if table_size is None:
        return combine_axes(parts, "+")
    return combine_axes(parts, "^") & (table_size - 1)


def corner_weights(frac: torch.Tensor) -> torch.Tensor:
    """Multilinear interpolation weights (2^d, N) of the corners, in corner order; ``frac`` (d, N)."""
    return combine_axes([torch.stack([1.0 - row, row]) for row in frac], "*")


def interpolate_grid(table: torch.Tensor, coords: torch.Tensor, resolution: int,
                     table_size: int | None) -> torch.Tensor:
    """Multilinearly interpolate grid features at ``coords``.

    table : (rows, F) features; coords : (N, d); returns (N, F).
    """
    corner, frac = grid_corners(coords, resolution)
    index = corner_indices(corner, resolution, table_size)
    weights = corner_weights(frac).to(table.dtype)
    # int64 for the lookup: index_add_ with int32 indices measured 4.5x slower on CPU
    feats = GatherRows.apply(table, index.long())  # (2^d, N, F)
    if torch.compiler.is_compiling():
        return weighted_corner_sum(weights, feats)
    return (weights.unsqueeze(-1) * feats).sum(0)


def corner_value_and_slopes(feats: torch.Tensor, frac: torch.Tensor, resolution: int) -> torch.Tensor:
    """Multilinear interpolation of a cell's corner features and its derivative along each axis.

    feats : (2^d, N, F) corner features in corner order (:func:`combine_axes`); frac : (d, N)
    offsets in the cell (:func:`grid_corners`). Returns (N, d + 1, F): row 0 the interpolated features, row 1 + i their
    derivative with respect to x_i (``d t_i / d x_i = resolution / 2``).

    The 2^d weights are never formed: the corners are reduced axis by axis (axis 0 first),
    each step ``lerp = S0 + t (S1 - S0)`` for every row carried so far and, for the new
    axis, the derivative row ``resolution / 2 (S1 - S0)`` of the value row. That is ~5
    elementwise ops per axis instead of (d + 1) products of 2^d weights and a batched
    product (profiled: those made up most of an eikonal step). The corners are carried as a
    list of (N, F) tensors, not stacked: under ``torch.compile`` the whole reduction is then
    one pointwise kernel per level (measured 3.4x faster, one level of the default grid at
    2^16 points, one thread, than the same steps on stacked tensors joined by ``cat``).
    """
    slope = 0.5 * resolution
    rows = [list(feats.unbind(0))]  # rows[0]: the value's corners; rows[1 + i]: d/dx_i's
    for axis in range(frac.shape[0]):  # corner c = sum_i bit_i 2^i: axis 0 pairs (2j, 2j + 1)
        t = frac[axis].unsqueeze(-1).to(feats.dtype)
        reduced = []
        for r, corners in enumerate(rows):
            diffs = [corners[2 * j + 1] - corners[2 * j] for j in range(len(corners) // 2)]
            reduced.append([corners[2 * j] + t * diff for j, diff in enumerate(diffs)])
            if r == 0:
                new_row = [slope * diff for diff in diffs]
        rows = reduced + [new_row]
    return torch.stack([corners[0] for corners in rows], dim=1)


def corner_value_and_slopes_transpose(grad: torch.Tensor, frac: torch.Tensor, resolution: int) -> torch.Tensor:
    """The transpose of :func:`corner_value_and_slopes` (linear in the features): the gradient
    (N, d + 1, F) of its output mapped back to the corners, (2^d, N, F); ``frac`` (d, N)."""
    d = grad.shape[1] - 1
    slope = 0.5 * resolution
    rows = [[row] for row in grad.unbind(1)]  # the adjoints of the rows after the last axis
    for axis in range(d - 1, -1, -1):
        t = frac[axis].unsqueeze(-1).to(grad.dtype)
        *carried, new = rows  # the rows that were lerped along this axis, its derivative row
        spread = []
        for r, adjoints in enumerate(carried):
            corners = []
            for j, adjoint in enumerate(adjoints):
                high = t * adjoint
                low = adjoint - high
                if r == 0:  # the value row also fed the new derivative row
                    edge = slope * new[j]
                    low, high = low - edge, high + edge
                corners += [low, high]
            spread.append(corners)
        rows = spread
    return torch.stack(rows[0])


class GridValueAndSlopes(torch.autograd.Function):
    """All levels' features and their spatial derivatives, (N, d + 1, L*F), with a hand-written
    backward to the tables only (the points must not require gradients).

    Autograd through the composed ops of :func:`interpolate_grid_with_gradient` records the
    weight products, the gather and the corner sum of every level; the first-order backward of
    a loss on the gradient then spent most of its time in those records (profiled, default ngp
    field, 2^14 points, one thread). Here the forward keeps only each level's corner indices and
    offsets, and the backward is, per level, the transposed corner reduction
    (:func:`corner_value_and_slopes_transpose`) and one ``index_add_`` into a single zeroed
    buffer that holds every table's gradient (one fill instead of one per level; one buffer per
    table under ``torch.compile``).
    """

    @staticmethod
    def forward(ctx, points: torch.Tensor, resolutions: tuple[int, ...], sizes: tuple[int | None, ...],
                *tables: torch.Tensor) -> torch.Tensor:
        outs, saved = [], []
        for table, res, size in zip(tables, resolutions, sizes):
            corner, frac = grid_corners(points, res)
            index = corner_indices(corner, res, size).long()
            outs.append(corner_value_and_slopes(_gather(table, index), frac, res))
            saved += [index, frac]
        ctx.save_for_backward(*saved)
        ctx.rows = [t.shape[0] for t in tables]
        ctx.resolutions = resolutions
        return torch.cat(outs, dim=-1)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        saved = ctx.saved_tensors
        features = grad.shape[-1] // len(ctx.rows)
        # eager: one zeroed buffer for all tables; compiled: one per table (in-place adds into
        # views of one buffer would become a copy of the whole buffer per level there)
        compiling = torch.compiler.is_compiling()
        buffer = None if compiling else grad.new_zeros(sum(ctx.rows), features)
        grads, start = [], 0
        for level, rows in enumerate(ctx.rows):
            index, frac = saved[2 * level], saved[2 * level + 1]
            part = grad[..., level * features:(level + 1) * features]
            per_corner = corner_value_and_slopes_transpose(part, frac, ctx.resolutions[level])  # (2^d, N, F)
            if compiling:
                grads.append(grad.new_zeros(rows, features).index_add(0, index.reshape(-1),
                                                                       per_corner.reshape(-1, features)))
            else:
                target = buffer[start:start + rows]
                _scatter_into(target, index, per_corner)
                grads.append(target)
            start += rows
        return (None, None, None, *grads)


def _gather(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]``: (rows, F), (...) -> (..., F); two float32 features move as one
    complex64 element (measured 1.5x faster)."""
    if _pairs_as_complex(table):
        rows = torch.view_as_complex(table).index_select(0, index.reshape(-1))
        return torch.view_as_real(rows).reshape(*index.shape, 2)
    return torch.nn.functional.embedding(index, table)


def _scatter_into(target: torch.Tensor, index: torch.Tensor, values: torch.Tensor) -> None:
    """``target[index] += values`` with repeats summed: (rows, F), (...), (..., F)."""
    flat = values.reshape(-1, values.shape[-1])
    if _pairs_as_complex(target) and _pairs_as_complex(flat.contiguous()):
        torch.view_as_complex(target).index_add_(0, index.reshape(-1), torch.view_as_complex(flat.contiguous()))
    else:
        target.index_add_(0, index.reshape(-1), flat)


def interpolate_grid_with_gradient(table: torch.Tensor, coords: torch.Tensor, resolution: int,
                                   table_size: int | None) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`interpolate_grid` and its derivative with respect to ``coords``, in closed form.

    The weight of corner c is ``prod_i w_i(c)`` with ``w_i = 1 - t_i`` or ``t_i`` and
    ``t_i = (x_i + 1) resolution / 2 - corner_i``, so ``d weight / d x_i`` replaces axis i's
    factor by ``-resolution / 2`` or ``+resolution / 2``. Built from ordinary ops (no
    autograd), so a loss on the gradient needs only a first-order backward.

    table : (rows, F); coords : (N, d); returns features (N, F) and their gradients (N, d, F)
    (row i: the derivative with respect to x_i; this layout keeps the MLP's products one GEMM).
    """
    corner, frac = grid_corners(coords, resolution)
    index = corner_indices(corner, resolution, table_size)
    both = corner_value_and_slopes(GatherRows.apply(table, index.long()), frac, resolution)  # (N, d + 1, F)
    return both[:, 0], both[:, 1:]


def weighted_corner_sum(weights: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
    """``sum_c weights[c] * feats[c]`` written out corner by corner: (2^d, N), (2^d, N, F) -> (N, F).

    Used under ``torch.compile``. Inductor turns a reduction over the 2^d corners into a loop
    nest (points, features, corners) whose feature loop (F = 2) is shorter than one SIMD
    vector; its parallel-depth heuristic then counts that loop as zero steps and puts the
    OpenMP region inside the per-point loop, on the 8-corner reduction: one fork/join per
    point and level. With one thread that costs nothing, with two it made the compiled field
    6x slower than eager (2^14 points: 397 ms vs 60 ms). Written out, the sum is a pointwise
    kernel parallelised over the points.
    """
    out = weights[0].unsqueeze(-1) * feats[0]
    for c in range(1, weights.shape[0]):
        out = out + weights[c].unsqueeze(-1) * feats[c]
    return out


class MultiResolutionGrid(nn.Module):
    """Instant NGP hash grid (``arch='ngp'``) or dense multi-resolution grid (``'dense'``).

    Maps (N, m) points in [-1, 1]^m to (N, L*F) concatenated level features.
    """

    def __init__(self, config: FieldConfig):
        super().__init__()
        self.dim = config.dim
        self.resolutions = config.resolutions()
        self.table_sizes: list[int | None] = [rows if hashed else None for rows, hashed in grid_tables(config)]
        self.tables = nn.ParameterList([
            nn.Parameter(torch.empty(rows, config.features).uniform_(-config.init_scale, config.init_scale))
            for rows, _ in grid_tables(config)
        ])

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        feats = [interpolate_grid(table, points, res, size)
                 for table, res, size in zip(self.tables, self.resolutions, self.table_sizes)]
        return torch.cat(feats, dim=-1)

    def forward_with_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (N, L*F) and their gradients with respect to the points (N, m, L*F)."""
        stacked = self.value_and_slopes(points)
        return stacked[:, 0], stacked[:, 1:]

    def value_and_slopes(self, points: torch.Tensor) -> torch.Tensor:
        """Features and their derivatives stacked, (N, m + 1, L*F) (row 0 the features, row
        1 + i their derivative along x_i). Differentiable in the tables by
        :class:`GridValueAndSlopes`; in the points too (for Hessians) when they require it."""
        if points.requires_grad and torch.is_grad_enabled():
            parts = [interpolate_grid_with_gradient(table, points, res, size)
                     for table, res, size in zip(self.tables, self.resolutions, self.table_sizes)]
            return torch.cat([torch.cat([v.unsqueeze(1), g], dim=1) for v, g in parts], dim=-1)
        return GridValueAndSlopes.apply(points, tuple(self.resolutions), tuple(self.table_sizes), *self.tables)


class TriPlane(nn.Module):
    """Tri-plane encoding: bilinear features from the XY, YZ and XZ planes, summed.

    In 2D there is a single plane. Maps (N, m) points to (N, F).
    """

    PLANES_3D = ((0, 1), (1, 2), (0, 2))

    def __init__(self, config: FieldConfig):
        super().__init__()
        self.resolution = config.max_res - 1  # max_res texels per side = max_res - 1 cells
        self.axes = self.PLANES_3D if config.dim == 3 else ((0, 1),)
        self.planes = nn.ParameterList([
            nn.Parameter(torch.empty(rows, config.features).uniform_(-config.init_scale, config.init_scale))
            for rows, _ in grid_tables(config)
        ])

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        out = None
        for plane, axes in zip(self.planes, self.axes):
            feat = interpolate_grid(plane, points[:, list(axes)], self.resolution, None)
            out = feat if out is None else out + feat
        return out

    def forward_with_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (N, F) and their gradients with respect to the points (N, m, F)."""
        value = None
        rows: list[torch.Tensor | None] = [None] * points.shape[1]
        for plane, axes in zip(self.planes, self.axes):
            feat, grad = interpolate_grid_with_gradient(plane, points[:, list(axes)], self.resolution, None)
            value = feat if value is None else value + feat
            for j, axis in enumerate(axes):
                rows[axis] = grad[:, j] if rows[axis] is None else rows[axis] + grad[:, j]
        return value, torch.stack(rows, dim=1)

    def value_and_slopes(self, points: torch.Tensor) -> torch.Tensor:
        """Features and their derivatives stacked, (N, m + 1, F) (row 0 the features)."""
        value, grad = self.forward_with_gradient(points)
        return torch.cat([value.unsqueeze(1), grad], dim=1)


def grid_tables(config: FieldConfig) -> list[tuple[int, bool]]:
    """(rows, hashed) of each feature table of the encoding, from the config alone.

    ngp/dense: one table per level, (N_l + 1)^m vertex rows, or 2^log2_table_size hashed
    rows when an ngp level has more vertices; triplane: one max_res^2 table per plane.
    Plain Python integers, so a huge config is sized without allocating or overflowing.
    """
    if config.layout == "tcnn":  # one table in the module, sized per level here
        from hnf_cli.fields.tcnn import level_tables
        return [(rows, config.grid_type == "Hash" and rows < r**config.dim)
                for (_, rows), r in zip(level_tables(config), [n + 1 for n in config.resolutions()])]
    if config.arch == "triplane":
        return [(config.max_res**2, False)] * (3 if config.dim == 3 else 1)
    table_size = 2**config.log2_table_size
    tables = []
    for res in config.resolutions():
        vertices = (res + 1) ** config.dim
        hashed = config.arch == "ngp" and vertices > table_size
        tables.append((table_size if hashed else vertices, hashed))
    return tables


def build_encoding(config: FieldConfig) -> nn.Module:
    """The encoding module for ``config.arch`` (tcnn layout: :class:`~hnf_cli.fields.tcnn.TcnnGrid`)."""
    if config.layout == "tcnn":
        from hnf_cli.fields.tcnn import TcnnGrid
        return TcnnGrid(config)
    if config.arch == "triplane":
        return TriPlane(config)
    return MultiResolutionGrid(config)
