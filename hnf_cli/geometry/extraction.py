"""The zero level set of a field as a triangle mesh: block-wise marching cubes, then snapping.

Frames: everything here is in the field's normalised frame, the cube [-1, 1]^3, sampled
at ``resolution`` points per axis (spacing ``2 / (resolution - 1)``). ``hnf evaluate``'s
surface metrics use the same extraction (:func:`hnf_cli.evaluation.surface.marching_cubes_mesh`).

Memory stays bounded at any resolution because the grid is never held whole: the cube is
cut into blocks of ``block`` cells per axis, and each block's ``(block + 1)^3`` samples are
evaluated, meshed (scikit-image's Lewiner marching cubes) and dropped. Neighbouring
blocks share their boundary samples, computed from the same global grid coordinates, so
a vertex on a shared face lies on the same grid edge in both blocks, and the blocks are
joined by merging the vertices of each grid edge: the result is one watertight mesh where
the level set is closed (tested: the same vertices and faces as one block over the whole
grid).

Blocks far from the surface are skipped after a coarse pass that evaluates the field at
each block's centre: a field whose gradient norm is at most ``lipschitz`` (an SDF has 1)
cannot vanish inside a block whose centre value exceeds ``lipschitz`` times the block's
half-diagonal.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError

Field = Callable[[torch.Tensor], torch.Tensor]
Progress = Callable[[int, int], object]

MIN_RESOLUTION = 16
DEFAULT_BLOCK = 8
DEFAULT_LIPSCHITZ = 1.5
# Chosen on the demo torus field at 256^3 (not the bunny the docs report): blocks of 16 / 8
# cells with a Lipschitz bound of 2 evaluated 6.0M / 3.6M samples, 8 cells with 1.25 2.2M,
# all giving the same watertight mesh (one block: 16.8M); 1.5 keeps a margin for fields
# whose gradient norm strays above 1 away from the surface.


@dataclass
class ExtractionStats:
    """What the extraction did: blocks meshed / skipped, field evaluations."""

    resolution: int
    blocks: int
    blocks_meshed: int
    blocks_skipped: int
    field_evaluations: int


def grid_axis(resolution: int) -> torch.Tensor:
    """The ``resolution`` sample coordinates of one axis of the grid over [-1, 1] (float32)."""
    return torch.linspace(-1.0, 1.0, resolution)


def check_resolution(resolution: int, budget_bytes: int | None = None) -> int:
    """A resolution of at least :data:`MIN_RESOLUTION`; with a budget, one whose output fits it.

    The estimate is the mesh's own size: about ``12 * resolution^2`` vertices and twice as
    many faces at most for shapes that fill the cube, 24 bytes a vertex and 24 a face.
    """
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < MIN_RESOLUTION:
        raise HnfUsageError(f"--resolution must be an integer >= {MIN_RESOLUTION}, got {resolution}")
    if budget_bytes is not None:
        need = 12 * resolution**2 * (24 + 2 * 24)
        if need > budget_bytes:
            raise HnfUsageError(f"--resolution {resolution} could need about {need / 2**30:.1f} GiB for the mesh, "
                                f"over the memory budget of {budget_bytes / 2**30:.1f} GiB; use a lower resolution")
    return resolution


@torch.no_grad()
def _evaluate(field: Field, points: torch.Tensor, device: torch.device | str, chunk: int = 2**17) -> np.ndarray:
    out = np.empty(len(points), dtype=np.float32)
    for start in range(0, len(points), chunk):
        out[start:start + chunk] = field(points[start:start + chunk].to(device)).float().cpu().numpy()
    return out


def block_layout(resolution: int, block: int) -> tuple[list, list]:
    """Lower and upper grid corners (cell indices) of the blocks of a ``resolution``^3 grid."""
    cells = resolution - 1
    starts = list(range(0, cells, block))
    corners = [(i, j, k) for i in starts for j in starts for k in starts]
    return corners, [tuple(min(s + block, cells) for s in c) for c in corners]


def block_groups(kept: np.ndarray, corners: list, his: list, batch: int = 2**16) -> list[list[int]]:
    """The kept blocks in groups of about ``batch`` samples: one field call per group (small
    blocks alone would spend more time in per-call overhead than in the field). A group is
    the unit of work of :func:`mesh_group`, on this process or a Dask worker."""
    groups: list[list[int]] = []
    group: list[int] = []
    size = 0
    for position, index in enumerate(kept):
        group.append(int(index))
        size += math.prod(b - a + 1 for a, b in zip(corners[index], his[index]))
        if size >= batch or position + 1 == len(kept):
            groups.append(group)
            group, size = [], 0
    return groups


def mesh_group(field: Field, resolution: int, block: int, group: list[int], device: torch.device | str = "cpu"
               ) -> list[tuple[int, int, bool, tuple | None]]:
    """Marching cubes of one group of blocks: per block ``(index, samples, finite, mesh)``,
    ``mesh`` = ``(positions, edge keys, faces)`` in grid-index units or None (no crossing).
    The same group gives the same bits wherever it runs (one field call on the same samples)."""
    from skimage.measure import marching_cubes

    axis = grid_axis(resolution)
    corners, his = block_layout(resolution, block)
    points = [_block_points(axis, corners[i], his[i]) for i in group]
    values = _evaluate(field, torch.cat(points), device)
    out: list[tuple[int, int, bool, tuple | None]] = []
    start = 0
    for index, pts in zip(group, points):
        shape = tuple(b - a + 1 for a, b in zip(corners[index], his[index]))
        v = values[start:start + len(pts)].reshape(shape)
        start += len(pts)
        finite = bool(np.isfinite(v).all())
        mesh = None
        if finite and v.min() < 0 < v.max():
            verts, faces, _, _ = marching_cubes(v, level=0.0)
            positions, keys = _grid_edge_vertices(verts, v, corners[index], resolution)
            mesh = (positions, keys, faces.astype(np.int64))
        out.append((index, v.size, finite, mesh))
    return out


RunGroups = Callable[[list, Callable[[list], None]], object]
"""``run(groups, consume)``: calls ``consume(mesh_group(..., group))`` for each group, in order."""


def _block_points(axis: torch.Tensor, lo: tuple[int, int, int], hi: tuple[int, int, int]) -> torch.Tensor:
    xs, ys, zs = (axis[a:b + 1] for a, b in zip(lo, hi))
    return torch.stack(torch.meshgrid(xs, ys, zs, indexing="ij"), dim=-1).reshape(-1, 3)


def extract_surface(field: Field, resolution: int = 256, *, block: int = DEFAULT_BLOCK,
                    lipschitz: float = DEFAULT_LIPSCHITZ, device: torch.device | str = "cpu",
                    progress: Progress | None = None, run_groups: RunGroups | None = None
                    ) -> tuple[np.ndarray, np.ndarray, ExtractionStats]:
    """Zero level set of ``field`` on a ``resolution``^3 grid over [-1, 1]^3, block by block.

    Parameters
    ----------
    field
        Maps (N, 3) float32 points of the normalised frame to (N,) values.
    resolution
        Samples per axis (cells per axis + 1).
    block
        Cells per block and axis; memory is about ``(block + 1)^3`` values at a time.
    lipschitz
        Bound on the field's gradient norm used to skip blocks (see the module doc).
    progress
        Called as ``progress(blocks_done, blocks_total)``.
    run_groups
        How the groups of blocks (:func:`block_groups`) are meshed: None on this process,
        else e.g. Dask tasks (``hnf mesh --workers``); see :data:`RunGroups`. The result is
        the same bit for bit.

    Returns
    -------
    vertices : (V, 3) float64, normalised frame.
    faces : (F, 3) int64, counter-clockwise seen from outside (positive side).
    stats : :class:`ExtractionStats`.

    Examples
    --------
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5
    >>> v, f, stats = extract_surface(sphere, 32, block=8)
    >>> bool(abs(np.linalg.norm(v, axis=1) - 0.5).max() < 0.01), stats.blocks_skipped > 0
    (True, True)
    """
    check_resolution(resolution)
    if block < 2:
        raise HnfUsageError(f"block must be at least 2 cells, got {block}")
    cells = resolution - 1
    spacing = 2.0 / cells
    corners, his = block_layout(resolution, block)
    # coarse pass: one value per block, at its centre
    centres = torch.tensor([[(-1.0 + spacing * (a + b) / 2) for a, b in zip(lo, hi)] for lo, hi in zip(corners, his)],
                           dtype=torch.float32)
    centre_values = _evaluate(field, centres, device)
    half_diagonals = np.array([spacing * math.sqrt(sum((b - a) ** 2 for a, b in zip(lo, hi))) / 2
                               for lo, hi in zip(corners, his)])
    keep = np.abs(centre_values) <= lipschitz * half_diagonals
    kept = np.flatnonzero(keep)
    vertex_parts: list[np.ndarray] = []
    face_parts: list[np.ndarray] = []
    key_parts: list[np.ndarray] = []
    tally = {"evaluations": len(corners), "offset": 0, "meshed": 0, "done": 0}

    def consume(results: list) -> None:
        for _, samples, finite, mesh in results:
            tally["evaluations"] += samples
            tally["done"] += 1
            if not finite:
                raise HnfError("the field returned NaN or infinite values on the extraction grid; the checkpoint "
                               "is damaged or diverged")
            if mesh is not None:
                positions, keys, faces = mesh
                tally["meshed"] += 1
                vertex_parts.append(positions)
                key_parts.append(keys)
                face_parts.append(faces + tally["offset"])
                tally["offset"] += len(positions)
        if progress is not None:
            progress(tally["done"], len(kept))

    groups = block_groups(kept, corners, his)
    if run_groups is None:
        for group in groups:
            consume(mesh_group(field, resolution, block, group, device))
    else:
        run_groups(groups, consume)
    meshed, evaluations = tally["meshed"], tally["evaluations"]
    stats = ExtractionStats(resolution=resolution, blocks=len(corners), blocks_meshed=meshed,
                            blocks_skipped=int((~keep).sum()), field_evaluations=int(evaluations))
    if not vertex_parts:
        raise HnfError("the field has no zero crossing in [-1, 1]^3 at this resolution; there is no surface to "
                       "extract (is the checkpoint an SDF? try a higher --resolution for thin parts)")
    index_coords = np.concatenate(vertex_parts)
    faces = np.concatenate(face_parts)
    # join the blocks: one vertex per grid edge (see _grid_edge_vertices)
    _, first, inverse = np.unique(np.concatenate(key_parts), return_index=True, return_inverse=True)
    unique = index_coords[first]
    faces = inverse.reshape(-1)[faces]
    degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    faces = faces[~degenerate]
    return -1.0 + unique * spacing, faces, stats


def _grid_edge_vertices(verts: np.ndarray, values: np.ndarray, origin: tuple[int, int, int],
                        resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes vertices of one block as global grid positions and grid-edge keys.

    Every vertex lies on an edge of the grid (two integer coordinates). Its key names that
    edge, ``(sample index of the lower end) * 4 + axis``, or the sample itself
    (``* 4 + 3``) where the level set passes exactly through one. A vertex on a face shared
    by two blocks gets the same key from both, even though its position may differ in the
    last bits there (the field's value at a sample can round differently when it is
    evaluated in another batch), so the blocks are joined by key, not by position.
    """
    rows = np.arange(len(verts))
    coords = verts.astype(np.float64)
    axis = np.argmax(np.abs(coords - np.rint(coords)), axis=1)
    low = np.rint(coords).astype(np.int64)
    low[rows, axis] = np.minimum(np.floor(coords[rows, axis]).astype(np.int64), np.asarray(values.shape)[axis] - 2)
    t = coords[rows, axis] - low[rows, axis]
    at_sample = (t <= 0.0) | (t >= 1.0)
    sample = low.copy()
    sample[rows, axis] += (t >= 1.0)
    glob = np.where(at_sample[:, None], sample, low) + np.asarray(origin, dtype=np.int64)
    linear = (glob[:, 0] * resolution + glob[:, 1]) * resolution + glob[:, 2]
    keys = linear * 4 + np.where(at_sample, 3, axis)
    return coords + np.asarray(origin, dtype=np.float64), keys


def snap_to_surface(field: torch.nn.Module, vertices: np.ndarray, *, steps: int = 3, max_step: float,
                    device: torch.device | str = "cpu", chunk: int = 2**16) -> tuple[np.ndarray, dict[str, float]]:
    """Move vertices onto the field's zero level set by Newton steps ``x -= f(x) g / |g|^2``.

    ``g`` is the field's autodiff gradient: each step moves a vertex by about |f|, at most
    half a grid cell after marching cubes, so the few degrees of autodiff's direction noise
    shift it sideways by a few percent of a cell. Steps are clipped to ``max_step``
    (normalised units, e.g. one grid cell) so that a vanishing gradient cannot throw a
    vertex away. Returns the vertices (V, 3) float64 and residuals before/after (mean |f|).
    """
    if steps < 0:
        raise HnfUsageError(f"snap steps must be >= 0, got {steps}")
    x = torch.from_numpy(np.ascontiguousarray(vertices)).float()
    before = after = float("nan")
    out = []
    residual_before, residual_after = [], []
    for start in range(0, len(x), chunk):
        q = x[start:start + chunk].to(device)
        with torch.no_grad():
            residual_before.append(field(q).abs().double().cpu())
        for _ in range(steps):
            q = q.detach().requires_grad_(True)
            value = field(q)
            (grad,) = torch.autograd.grad(value.sum(), q)
            with torch.no_grad():
                step = value.unsqueeze(-1) * grad / grad.pow(2).sum(-1, keepdim=True).clamp_min(1e-12)
                length = step.norm(dim=-1, keepdim=True)
                step = step * (max_step / length.clamp_min(max_step))
                q = (q - step).clamp(-1.0, 1.0)
        q = q.detach()
        with torch.no_grad():
            residual_after.append(field(q).abs().double().cpu())
        out.append(q.cpu())
    if residual_before:
        before = float(torch.cat(residual_before).mean())
        after = float(torch.cat(residual_after).mean())
    return torch.cat(out).double().numpy(), {"mean_abs_value_before": before, "mean_abs_value_after": after}
