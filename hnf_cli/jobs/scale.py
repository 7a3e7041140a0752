"""The ``hnf merge`` and ``hnf batch`` jobs (scaling out, issue 19)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hnf_cli.errors import HnfUsageError
from hnf_cli.jobs.common import SILENT, Reporter


def merge_shards(shards: list[str | Path], output: str | Path, *, force: bool = False) -> dict[str, Any]:
    """Join ``--shard I/N`` outputs (HDF5 or Zarr) into ``output`` in query order; the report dict.

    The result holds the datasets and attributes the unsharded run writes (see
    :func:`hnf_cli.io.stream_outputs.merge_outputs`).
    """
    from hnf_cli.io.stream_outputs import merge_outputs

    started = time.perf_counter()
    report = merge_outputs(list(shards), output, force=force)
    return {**report, "seconds": time.perf_counter() - started}


@dataclass
class BatchReport:
    """What :func:`batch_jobs` ran."""

    jobs: list[dict[str, Any]]
    """Per line: line, command, status (ok / failed / skipped), exit_code, seconds, worker, stderr_tail."""
    report: dict[str, Any]
    """Summary: counts, wall time, cluster, report path, and ``jobs``."""

    @property
    def failed(self) -> int:
        return sum(job["status"] != "ok" for job in self.jobs)


def batch_jobs(jobs_file: str | Path, *, workers: int | None = None, scheduler: str | None = None,
               report_path: str | Path | None = None, force: bool = False, reporter: Reporter = SILENT
               ) -> BatchReport:
    """Run the hnf command lines of ``jobs_file`` as Dask tasks (see :mod:`hnf_cli.distributed.batch`).

    Without ``workers`` or ``scheduler`` a local cluster of 2 processes is used. The report is
    written to ``report_path`` (default ``JOBS.report.json``).
    """
    from hnf_cli.distributed.batch import read_jobs, run_batch
    from hnf_cli.distributed.cluster import check_scheduler_address, connect
    from hnf_cli.io.atomic import check_output_path
    from hnf_cli.io.outputs import write_json_report

    if workers is not None and scheduler is not None:
        raise HnfUsageError("give either --workers or --scheduler, not both")
    if scheduler is not None:
        check_scheduler_address(scheduler)
    elif workers is None:
        workers = 2
    elif workers < 1:
        raise HnfUsageError(f"--workers must be a positive number of processes, got {workers}")
    jobs = read_jobs(jobs_file)
    report_path = Path(report_path) if report_path is not None else Path(jobs_file).with_suffix(".report.json")
    check_output_path(report_path, force)
    started = time.perf_counter()
    with connect(workers=workers, scheduler=scheduler) as client, reporter.bar("batch", len(jobs)) as update:
        address = client.scheduler.address
        results = run_batch(client, jobs, cwd=os.getcwd(), progress=update)
    counts = {status: sum(r["status"] == status for r in results) for status in ("ok", "failed", "skipped")}
    report = {"command": "batch", "jobs_file": str(jobs_file), "jobs": len(results), **counts,
              "seconds": time.perf_counter() - started, "scheduler": address,
              "cluster": f"local, {workers} processes" if scheduler is None else scheduler, "results": results}
    write_json_report(report_path, report, force=force)
    report["report"] = str(report_path)
    return BatchReport(jobs=results, report=report)
