"""One chunked engine shared by every operator.

:func:`run_chunked` splits the ``N`` queries into consecutive chunks, calls the
operator's kernel on each and writes the results into preallocated outputs, so the
peak memory depends on the chunk size, not on ``N``.  Chunking never changes the
results: kernels receive the global index of their first query and draw their random
offsets per query index (see :mod:`hnf_cli.operators.sampling`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Union

import torch

from hnf_cli.errors import HnfUsageError

Result = Union[torch.Tensor, tuple[torch.Tensor, ...]]
Kernel = Callable[[torch.Tensor, int], Result]
"""``kernel(points_chunk (n, m), start) -> (n, ...)`` tensor or tuple of such."""

DEFAULT_MAX_MEMORY_MB: float = 512.0
"""Default memory budget of one chunk, in MiB."""

BYTES_PER_FIELD_SAMPLE: int = 4096
"""Assumed memory of one field evaluation (hybrid field, autograd off), in bytes."""


def check_points(points: torch.Tensor) -> torch.Tensor:
    """Validate query points: a floating tensor of shape ``(N, m)``, ``m >= 1``."""
    if not isinstance(points, torch.Tensor):
        raise HnfUsageError(f"points must be a torch.Tensor of shape (N, m), got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] < 1:
        raise HnfUsageError(f"points must have shape (N, m), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise HnfUsageError(f"points must be floating point, got {points.dtype}")
    return points


def chunk_size(
    n_points: int,
    m: int,
    *,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    samples_per_point: int = 1,
    bytes_per_sample: int = BYTES_PER_FIELD_SAMPLE,
    align: int = 1,
) -> int:
    """Number of queries per chunk.

    Parameters
    ----------
    n_points
        Number of queries ``N``.
    m
        Spatial dimension.
    chunk
        Explicit chunk size (queries); wins over the memory budget.
    max_memory_mb
        Budget in MiB (default :data:`DEFAULT_MAX_MEMORY_MB`), used when ``chunk``
        is None.  One query is assumed to cost
        ``samples_per_point * (8 * m + bytes_per_sample)`` bytes.
    samples_per_point
        Field evaluations per query (k for the fits, 2m for FD, ...).
    bytes_per_sample
        Bytes per field evaluation.
    align
        Budget-derived chunk sizes of at least ``align`` are rounded down to a
        multiple of it (the seed block size, so chunks reuse whole blocks).
    """
    if chunk is not None:
        if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
            raise HnfUsageError(f"chunk must be a positive integer, got {chunk!r}")
        return max(1, min(int(chunk), max(n_points, 1)))
    budget = DEFAULT_MAX_MEMORY_MB if max_memory_mb is None else max_memory_mb
    if not budget > 0:
        raise HnfUsageError(f"max_memory_mb must be > 0, got {max_memory_mb!r}")
    per_query = max(1, samples_per_point) * (8 * m + bytes_per_sample)
    size = max(1, int(budget * 2**20 // per_query))
    if align > 1 and size >= align:
        size -= size % align
    return max(1, min(size, max(n_points, 1)))


def run_chunked(
    fn: Kernel,
    points: torch.Tensor,
    *,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    samples_per_point: int = 1,
    bytes_per_sample: int = BYTES_PER_FIELD_SAMPLE,
    align: int = 1,
    progress: Callable[[int], object] | None = None,
) -> Result:
    """Apply ``fn`` to consecutive chunks of ``points`` and gather the results.

    Parameters
    ----------
    fn
        Kernel ``fn(points[a:b], a)`` returning a tensor ``(b - a, ...)`` or a tuple
        of them; ``a`` is the global index of the chunk's first query.
    points
        ``(N, m)`` query points.
    chunk, max_memory_mb, samples_per_point, bytes_per_sample, align
        Chunk size or the memory model that picks it, see :func:`chunk_size`.
    progress
        Called after each chunk with the cumulative number of finished queries
        (a plain callable, e.g. ``lambda n: bar.update(task, completed=n)``).

    Returns
    -------
    torch.Tensor or tuple of torch.Tensor
        ``(N, ...)`` outputs, allocated once from the first chunk's shapes,
        dtypes and devices (no concatenation, so memory does not grow with N).
        If the kernel returns autograd-tracked tensors, the outputs are too.
    """
    check_points(points)
    n = points.shape[0]
    size = chunk_size(
        n,
        points.shape[1],
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=samples_per_point,
        bytes_per_sample=bytes_per_sample,
        align=align,
    )
    outs: list[torch.Tensor] | None = None
    single = True
    start = 0
    while True:
        stop = min(start + size, n)
        res = fn(points[start:stop], start)
        single = isinstance(res, torch.Tensor)
        parts = (res,) if single else tuple(res)
        for p in parts:
            if p.shape[0] != stop - start:
                raise RuntimeError(f"kernel returned {p.shape[0]} rows for a chunk of {stop - start}")
        if outs is None:
            if stop == n:  # one chunk: no copy needed
                outs = list(parts)
            else:
                outs = [torch.empty((n, *p.shape[1:]), dtype=p.dtype, device=p.device) for p in parts]
        if outs[0] is not parts[0]:
            for o, p in zip(outs, parts, strict=True):
                o[start:stop] = p
        start = stop
        if progress is not None and stop > 0:
            progress(stop)
        if start >= n:
            break
    assert outs is not None
    return outs[0] if single else tuple(outs)
