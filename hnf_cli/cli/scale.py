"""``hnf merge`` and ``hnf batch``: joining shard outputs, running many hnf commands on Dask
(work: :mod:`hnf_cli.jobs.scale`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from hnf_cli.cli.options import ForceOpt, JsonOpt, QuietOpt, SchedulerOpt
from hnf_cli.cli.support import ConsoleReporter, emit_report, handle_errors, stderr


@handle_errors
def merge(
    shards: Annotated[list[Path], typer.Argument(help="Outputs (.h5 or .zarr) of `--shard I/N` runs, any order.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Joined output: .h5, .zarr or .npy.")],
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Join the shard outputs of one `hnf normals` / `hnf curvature` run into one file.

    Example: `hnf merge part-1.h5 part-2.h5 -o all.h5`.
    """
    from hnf_cli.jobs.scale import merge_shards

    emit_report(merge_shards(shards, output, force=force), as_json=as_json, title="hnf merge")


@handle_errors
def batch(
    jobs_file: Annotated[Path, typer.Argument(help="Text file: one hnf command line per line (# comments).")],
    workers: Annotated[Optional[int], typer.Option("--workers", help="Local Dask cluster of this many processes "
                                                   "(one thread each, 127.0.0.1 only); default 2.")] = None,
    scheduler: SchedulerOpt = None,
    report: Annotated[Optional[Path], typer.Option("--report", help="Report file (default JOBS.report.json).")
                      ] = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Run many hnf commands as Dask tasks, ordered by the files they write and read.

    A line waits for the earlier lines whose -o/--output it names; a failing job is reported,
    its dependents are skipped, the others go on. Exit code 1 when any job did not succeed.
    Example: `hnf batch jobs.txt --workers 2`.
    """
    from hnf_cli.jobs.scale import batch_jobs

    result = batch_jobs(jobs_file, workers=workers, scheduler=scheduler, report_path=report, force=force,
                        reporter=ConsoleReporter(quiet))
    if as_json:
        emit_report(result.report, as_json=True, title="hnf batch")
    else:
        summary = {k: v for k, v in result.report.items() if k != "results"}
        emit_report(summary, as_json=False, title="hnf batch")
        for job in result.jobs:
            mark = {"ok": "ok", "failed": f"FAILED ({job['exit_code']})", "skipped": "skipped"}[job["status"]]
            stderr.print(f"line {job['line']}: {mark} {job['seconds']:.1f} s on {job['worker']}: {job['command']}",
                         highlight=False, markup=False)
    if result.failed:
        raise typer.Exit(1)
