"""``hnf normals`` / ``hnf curvature`` block by block: streamed points in, streamed output out,
``--shard I/N`` and Dask (``--workers`` / ``--scheduler``).

The queries are cut into global *blocks* of ``B`` consecutive rows (``--chunk`` if given,
else :data:`STREAM_BLOCK`), block ``b`` holding rows ``b*B .. (b+1)*B - 1``. A block is
computed by :func:`compute_block` with ``first_index`` = its first row, so its random
samples are those of the whole run, and the same block always goes through the same
floating-point operations. Shards are contiguous runs of whole blocks and Dask tasks are
blocks, so a shard's rows, a Dask run and the one-process run are bit for bit the same.
Memory holds a few blocks (one per task in flight), never the N points or outputs.

The report's statistics (|grad|, the value's mean) are accumulated per block; the median
and the analytic-accuracy section of the in-memory run need every value and are left out.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfUsageError

STREAM_BLOCK: int = 2**16
"""Queries per block (and per Dask task) when ``--chunk`` is not given."""

_CHECKPOINTS: dict[tuple[str, str, str, bool], Any] = {}
"""This process's loaded checkpoints (a Dask worker loads each one once)."""


@dataclass(frozen=True)
class BlockJob:
    """What every block of one run needs (picklable: Dask sends it to the workers)."""

    checkpoint: str
    sha256: str
    quantity: str | None
    options: Any  # OperatorOptions
    device: str = "cpu"
    compiled: tuple[str, ...] = ()
    """The graphs compiled in every process (:data:`~hnf_cli.fields.compile_policy.GRAPHS`)."""
    source: Any = None  # SourceOptions of an imported field (hnf_cli.interop.sources)
    keep_uncertainty: bool = True  # the fit's uncertainty columns (HDF5 / Zarr outputs only)


@dataclass
class BlockResult:
    """One block's output columns (source frame) and its partial statistics."""

    start: int
    columns: dict[str, np.ndarray]
    grad_norm: np.ndarray
    value: np.ndarray | None
    seconds: float
    host: str = ""
    non_finite: int = 0  # rows with a NaN or infinity in any column


@dataclass
class RunningStats:
    """Mean, std, min, max and non-finite count of a value streamed in blocks."""

    count: int = 0
    total: float = 0.0
    squares: float = 0.0
    low: float = math.inf
    high: float = -math.inf
    non_finite: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def add(self, values: np.ndarray) -> None:
        finite = values[np.isfinite(values)]
        self.non_finite += int(len(values) - len(finite))
        if len(finite):
            self.count += len(finite)
            self.total += float(finite.sum())
            self.squares += float(np.square(finite).sum())
            self.low, self.high = min(self.low, float(finite.min())), max(self.high, float(finite.max()))

    def summary(self, *, spread: bool = True) -> dict[str, float]:
        nan = float("nan")
        mean = self.total / self.count if self.count else nan
        out = {"mean": mean}
        if spread:
            var = (self.squares - self.count * mean * mean) / (self.count - 1) if self.count > 1 else 0.0
            out.update(std=math.sqrt(max(var, 0.0)) if self.count else nan, min=self.low if self.count else nan,
                       max=self.high if self.count else nan)
        return {**out, "non_finite": self.non_finite}


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"I/N"`` (1 <= I <= N) -> ``(I, N)``; None stays None. Refuses anything else."""
    if text is None:
        return None
    try:
        i, n = (int(part) for part in str(text).split("/"))
    except ValueError:
        raise HnfUsageError(f"--shard must look like I/N (e.g. 2/8), got {text!r}") from None
    if not 1 <= i <= n:
        raise HnfUsageError(f"--shard {text}: need 1 <= I <= N")
    return i, n


def shard_rows(n_points: int, block: int, shard: tuple[int, int] | None) -> tuple[int, int]:
    """Rows ``[lo, hi)`` of shard ``(I, N)``: blocks ``floor(nb*(I-1)/N) .. floor(nb*I/N) - 1``."""
    if shard is None:
        return 0, n_points
    i, n = shard
    blocks = -(-n_points // block)
    return min(blocks * (i - 1) // n * block, n_points), min(blocks * i // n * block, n_points)


def block_ranges(lo: int, hi: int, block: int) -> list[tuple[int, int]]:
    """The global blocks ``[a, b)`` covering rows ``lo .. hi - 1`` (``lo`` a multiple of ``block``)."""
    return [(a, min(a + block, hi)) for a in range(lo, hi, block)]


def _checkpoint(job: BlockJob) -> Any:
    """The job's checkpoint, loaded once per process; refuses a file changed since the run began."""
    key = (job.checkpoint, job.sha256, job.device, job.compiled)
    if key not in _CHECKPOINTS:
        import torch

        from hnf_cli.interop.sources import load_source
        from hnf_cli.io.limits import pin_mmap_threshold
        from hnf_cli.jobs.common import maybe_compiled

        pin_mmap_threshold()  # a worker's RSS stays flat over many blocks

        ckpt = load_source(job.checkpoint, torch.device(job.device), options=job.source,
                           max_memory_mb=job.options.max_memory_mb)
        if ckpt.sha256 != job.sha256:
            raise HnfError(f"checkpoint {job.checkpoint} changed during the run (sha256 {ckpt.sha256[:12]}, "
                           f"expected {job.sha256[:12]}); rerun on a file that stays put")
        ckpt.field = maybe_compiled(ckpt.field, job.compiled)
        _CHECKPOINTS[key] = ckpt
    return _CHECKPOINTS[key]


def compute_block(job: BlockJob, start: int, points: np.ndarray) -> BlockResult:
    """Outputs of rows ``start .. start + len(points) - 1`` (points in the source frame).

    The same function serves the one-process run and the Dask workers.
    """
    import socket

    import torch

    from hnf_cli.io.points import check_in_domain
    from hnf_cli.jobs.common import non_finite_rows
    from hnf_cli.point_queries import compute_curvature, compute_normals, to_source_frame

    started = time.perf_counter()
    ckpt = _checkpoint(job)
    normalized = (points - np.asarray(ckpt.center)) * ckpt.scale
    check_in_domain(normalized)
    pts = torch.from_numpy(normalized).float().to(job.device)
    if job.quantity is None:
        results = compute_normals(ckpt.field, pts, job.options, first_index=start)
    else:
        results = compute_curvature(ckpt.field, pts, job.quantity, job.options, first_index=start)
    source_points, datasets = to_source_frame(ckpt, pts, results, job.quantity)
    if not job.keep_uncertainty:
        for name in ("normal_uncertainty_deg", "mean_curvature_uncertainty"):
            datasets.pop(name, None)
    grad_norm = results["gradient"].detach().double().norm(dim=-1).cpu().numpy()
    first = datasets[next(iter(datasets))]
    value = first if job.quantity is not None and first.ndim == 1 else None
    return BlockResult(start=start, columns={"points": source_points, **datasets}, grad_norm=grad_norm, value=value,
                       seconds=time.perf_counter() - started, host=socket.gethostname(),
                       non_finite=non_finite_rows(datasets, len(points)))


def stream_query(kind: str, checkpoint: Path, out: str, points: str | None, n: int, opts: Any,
                 quantity: str | None, device: str, force: bool, reporter: Any, compile_field: bool | None,
                 shard: tuple[int, int] | None = None, workers: int | None = None, scheduler: str | None = None,
                 field_source: Any = None) -> Any:
    """The streamed body of :func:`~hnf_cli.jobs.query.query_normals` / ``query_curvature``
    (``field_source``: the SourceOptions of an imported field). ``--sigma auto`` is chosen once,
    here, and every block uses that sigma; ``--sigma adaptive`` does not stream."""

    from hnf_cli.interop.sources import load_source
    from hnf_cli.io.limits import pin_mmap_threshold
    from hnf_cli.io.point_stream import ArraySource, open_points
    from hnf_cli.io.stream_outputs import stream_output
    from hnf_cli.jobs.common import (
        check_non_finite,
        choose_sigma,
        compile_report,
        maybe_compiled,
        operator_work,
        resolve_device,
        source_frame,
    )
    from hnf_cli.jobs.query import QueryReport, output_attrs
    from hnf_cli.point_queries import query_points, resolved_options

    pin_mmap_threshold()  # peak RSS independent of the number of blocks
    if opts.sigma_mode == "adaptive":
        raise HnfUsageError("--sigma adaptive does not run block by block (streamed files, --shard, --workers, "
                            "--scheduler); give a number or auto")
    torch_device = resolve_device(device)
    ckpt = load_source(checkpoint, torch_device, options=field_source, max_memory_mb=opts.max_memory_mb)
    dim = ckpt.config.dim
    opts, choice = choose_sigma(ckpt, opts, "curvature" if quantity else "normals", reporter, torch_device)
    opts = resolved_options(opts, quantity)  # every block uses, and the file records, the same samples
    if points is not None:
        source = open_points(points, dim=dim)
    else:
        pts, origin = query_points(ckpt, points_path=None, n=n, seed=opts.seed, device=torch_device)
        source = ArraySource(pts.detach().double().cpu().numpy() / ckpt.scale + np.asarray(ckpt.center), origin)
    block = int(opts.chunk) if opts.chunk is not None else STREAM_BLOCK
    report_path = Path(out).with_suffix(".report.json")
    with source:
        lo, hi = shard_rows(source.n, block, shard)
        if hi == lo:
            raise HnfUsageError(f"--shard {shard[0]}/{shard[1]} holds no queries: {source.n} points make "
                                f"{-(-source.n // block)} blocks of {block}; use fewer shards or a smaller --chunk")
        check_output_space(out, hi - lo, dim, quantity)
        ranges = block_ranges(lo, hi, block)
        work = operator_work(opts.method, hi - lo, k=opts.k, samples=opts.samples, dim=dim,
                             curvature=quantity is not None)
        planned = maybe_compiled(ckpt.field, compile_field, work, torch_device)  # the graphs that pay, decided once
        job = BlockJob(str(checkpoint), ckpt.sha256, quantity, opts, str(torch_device),
                       tuple(sorted(getattr(planned, "graphs", ()))), field_source,
                       keep_uncertainty=Path(out).suffix.lower() in (".h5", ".hdf5", ".zarr"))
        if workers is None and scheduler is None:
            _CHECKPOINTS[(job.checkpoint, job.sha256, job.device, job.compiled)] = _compiled(ckpt, job)
        rows = {"shard": f"{shard[0]}/{shard[1]}", "first_index": lo, "total_points": source.n} if shard else {}
        rows = {**rows, **source_frame(ckpt)} or None
        attrs = output_attrs(kind, opts, ckpt.sha256, source.origin, quantity, choice, rows)
        grad, value = RunningStats(), RunningStats()
        non_finite = [0]
        started = time.perf_counter()
        engine: dict[str, Any] = {"engine": "local"}
        with stream_output(out, hi - lo, attrs=attrs, force=force) as writer, reporter.bar(kind, hi - lo) as update:
            def consume(result: BlockResult) -> None:
                writer.write(result.start - lo, result.columns)
                non_finite[0] += result.non_finite
                grad.add(result.grad_norm)
                if result.value is not None:
                    value.add(result.value)
                update(result.start + len(result.grad_norm) - lo)

            if workers is None and scheduler is None:
                for a, b in ranges:
                    consume(compute_block(job, a, source.read(a, b)))
            else:
                from hnf_cli.distributed.cluster import connect
                from hnf_cli.distributed.tasks import map_blocks

                with connect(workers=workers, scheduler=scheduler) as client:
                    engine = map_blocks(client, compute_block, job, ranges, source.read, consume,
                                        prepare=_checkpoint)
            check_non_finite(non_finite[0], hi - lo, f"hnf {kind}", reporter)  # inside: a refusal writes nothing
        seconds = time.perf_counter() - started
    report: dict[str, Any] = {
        "command": kind, "checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256, "output": out,
        "points": hi - lo, "points_from": source.origin, **({"quantity": quantity} if quantity else {}),
        "settings": opts.to_attrs(), "device": str(torch_device), "compiled": bool(job.compiled),
        "compile": compile_report(planned),
        "seconds": seconds, "points_per_second": (hi - lo) / max(seconds, 1e-9),
        "gradient_norm": grad.summary(), "non_finite_points": non_finite[0], **source_frame(ckpt),
        "streamed": {"input_streamed": source.streamed, "block": block, "blocks": len(ranges),
                     **({"shard": f"{shard[0]}/{shard[1]}", "rows": [lo, hi], "total_points": source.n}
                        if shard is not None else {}), **engine},
    }
    if choice is not None:
        report["sigma_selection"] = choice.report()
    if quantity is not None and value.count + value.non_finite:
        report["value_stats"] = value.summary(spread=False)
    from hnf_cli.io.outputs import write_json_report

    write_json_report(report_path, report, force=force)
    report["report"] = str(report_path)
    return QueryReport(output=out, report_path=report_path, points=np.empty((0, dim)), values={}, report=report)


def _compiled(ckpt: Any, job: BlockJob) -> Any:
    from hnf_cli.jobs.common import maybe_compiled

    ckpt.field = maybe_compiled(ckpt.field, job.compiled)
    return ckpt


def check_stream_request(out: str, mesh: Path | None, shard: tuple[int, int] | None, workers: int | None,
                         scheduler: str | None) -> None:
    """Refuse options the block-by-block run cannot honour, before any work."""
    from hnf_cli.io.stream_outputs import STREAM_OUTPUT_EXTENSIONS

    asked = [name for name, value in (("--shard", shard), ("--workers", workers), ("--scheduler", scheduler))
             if value is not None]
    if workers is not None and scheduler is not None:
        raise HnfUsageError("give either --workers or --scheduler, not both")
    if workers is not None and workers < 1:
        raise HnfUsageError(f"--workers must be a positive number of processes, got {workers}")
    if scheduler is not None:
        from hnf_cli.distributed.cluster import check_scheduler_address

        check_scheduler_address(scheduler)
    if asked and (out == "-" or Path(out).suffix.lower() not in STREAM_OUTPUT_EXTENSIONS):
        raise HnfUsageError(f"{' and '.join(asked)} write the output block by block: use an output ending in "
                            f"{', '.join(STREAM_OUTPUT_EXTENSIONS)}")
    if asked and mesh is not None:
        raise HnfUsageError(f"--mesh needs every point at once; it cannot be combined with {' and '.join(asked)}")


def wants_stream(points: str | None, out: str, mesh: Path | None, shard: Any, workers: Any, scheduler: Any,
                 block: int = STREAM_BLOCK) -> bool:
    """Whether a query runs block by block: ``--shard``/``--workers``/``--scheduler``, or a
    streamed points file (HDF5, Zarr, ``.npy``) of more than one block into a streamed output,
    without ``--mesh``. A file of one block keeps the in-memory run and its full report
    (median, analytic accuracy); the numbers are the same either way."""
    from hnf_cli.io.point_stream import declared_rows
    from hnf_cli.io.stream_outputs import STREAM_OUTPUT_EXTENSIONS

    if shard is not None or workers is not None or scheduler is not None:
        return True
    if mesh is not None or out == "-" or Path(out).suffix.lower() not in STREAM_OUTPUT_EXTENSIONS:
        return False
    rows = declared_rows(points) if points is not None else None
    return rows is not None and rows > block


def check_output_space(out: str, rows: int, dim: int, quantity: str | None) -> None:
    """Refuse, before any work, an output that cannot fit in its folder's free disk space
    (float64 columns: points, normals, sdf and the quantity, before compression)."""
    import shutil

    columns = 2 * dim + 1 + ({"hessian": dim * dim, "principal": dim - 1}.get(quantity, 1) if quantity else 0)
    need = 8 * rows * columns
    folder = Path(out).resolve().parent
    free = shutil.disk_usage(folder).free
    if need > free:
        raise HnfError(f"the output of {rows} queries would need {need / 2**30:.1f} GiB of disk space, over the "
                       f"{free / 2**30:.1f} GiB free in {folder}; split it with --shard I/N over several disks, or "
                       "free space")
