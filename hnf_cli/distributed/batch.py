"""``hnf batch``: a file of hnf command lines run as Dask tasks.

One command per line (a leading ``hnf`` is optional; blank lines and ``#`` comments are
skipped; quoting as in a POSIX shell, no pipes or substitutions). A line *depends on* an
earlier line when it names, anywhere in its arguments, a file that the earlier line writes
with ``-o`` / ``--output``; it starts when those lines have succeeded and is skipped when one
failed. Every other line starts at once. Each task runs ``python -m hnf_cli ARGS`` in a
subprocess on a worker (so a crash stays in its job), in the batch's working folder, with
``OMP_NUM_THREADS`` set to the worker's threads; a failing job is reported and the others go on.

Example
-------
>>> from hnf_cli.distributed.batch import parse_jobs
>>> jobs = parse_jobs("hnf train --shape torus -o t.ckpt\\nhnf normals t.ckpt -o t.h5\\n")
>>> [(j.line, j.outputs, j.depends) for j in jobs]
[(1, ('t.ckpt',), ()), (2, ('t.h5',), (1,))]
"""

from __future__ import annotations

import os
import shlex
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hnf_cli.errors import HnfError, HnfUsageError

OUTPUT_FLAGS = ("-o", "--output")
STDERR_TAIL = 400
"""Characters of a job's stderr kept in the report."""


@dataclass(frozen=True)
class BatchJob:
    """One line of a jobs file."""

    line: int
    """1-based line number in the file."""
    args: tuple[str, ...]
    """The hnf arguments (without ``hnf``)."""
    outputs: tuple[str, ...]
    """Files it writes (its ``-o`` / ``--output`` values)."""
    depends: tuple[int, ...] = ()
    """Lines whose outputs it reads."""

    @property
    def command(self) -> str:
        return "hnf " + shlex.join(self.args)


def _outputs(args: list[str]) -> list[str]:
    out = []
    for i, arg in enumerate(args):
        if arg in OUTPUT_FLAGS and i + 1 < len(args):
            out.append(args[i + 1])
        elif arg.startswith("--output="):
            out.append(arg.split("=", 1)[1])
    return out


def _norm(path: str) -> str:
    return os.path.normpath(path)


def parse_jobs(text: str, *, source: str = "jobs file") -> list[BatchJob]:
    """The jobs of a jobs file's text, with their dependencies (see the module docstring)."""
    jobs: list[BatchJob] = []
    writers: dict[str, int] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        try:
            args = shlex.split(line, comments=True)
        except ValueError as exc:
            raise HnfUsageError(f"{source} line {number}: {exc}") from None
        if args and args[0] == "hnf":
            args = args[1:]
        if not args:
            raise HnfUsageError(f"{source} line {number}: no hnf command")
        if args[0] == "batch":
            raise HnfUsageError(f"{source} line {number}: a batch cannot run `hnf batch`")
        outputs = _outputs(args)
        depends = sorted({writers[_norm(a.split("=", 1)[-1])] for a in args
                          if _norm(a.split("=", 1)[-1]) in writers and a not in outputs})
        for out in outputs:
            if _norm(out) in writers:
                raise HnfUsageError(f"{source} line {number}: {out} is already written by line "
                                    f"{writers[_norm(out)]}; give each output one writer")
        jobs.append(BatchJob(number, tuple(args), tuple(outputs), tuple(depends)))
        for out in outputs:
            writers[_norm(out)] = number
    if not jobs:
        raise HnfUsageError(f"{source} holds no hnf command lines")
    return jobs


def read_jobs(path: str | Path) -> list[BatchJob]:
    """:func:`parse_jobs` of a file; a missing or unreadable file is an :class:`HnfError`."""
    path = Path(path)
    if not path.is_file():
        raise HnfError(f"jobs file {path} does not exist (or is a folder); pass a text file of hnf command lines")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise HnfError(f"cannot read jobs file {path}: {exc}") from exc
    return parse_jobs(text, source=str(path))


def run_job(args: tuple[str, ...], cwd: str, threads: int) -> dict[str, Any]:
    """Run one hnf command in a subprocess; its exit code, seconds, host and stderr tail."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    started = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "hnf_cli", *args], cwd=cwd, env=env, capture_output=True,
                              text=True, stdin=subprocess.DEVNULL)
        code, err = proc.returncode, proc.stderr
    except OSError as exc:
        code, err = 127, f"cannot start: {exc}"
    try:
        from distributed import get_worker

        where = get_worker().address
    except (ImportError, ValueError):
        where = socket.gethostname()
    return {"exit_code": code, "seconds": time.perf_counter() - started, "worker": where,
            "stderr_tail": err.strip()[-STDERR_TAIL:]}


def _task(args: tuple[str, ...], cwd: str) -> dict[str, Any]:
    from distributed import get_worker

    return run_job(args, cwd, max(1, int(get_worker().state.nthreads)))


def run_batch(client: Any, jobs: list[BatchJob], *, cwd: str, progress: Any = None) -> list[dict[str, Any]]:
    """Run ``jobs`` on the cluster of ``client`` respecting their dependencies; one result per
    job, in file order: ``line``, ``command``, ``status`` (ok / failed / skipped), ``exit_code``,
    ``seconds``, ``worker``, ``stderr_tail``."""
    from distributed import as_completed

    results: dict[int, dict[str, Any]] = {}
    waiting = {job.line: job for job in jobs}
    futures: dict[Any, BatchJob] = {}
    queue = as_completed()

    def release() -> None:
        changed = True
        while changed:
            changed = False
            for line, job in list(waiting.items()):
                states = [results.get(d, {}).get("status") for d in job.depends]
                if any(s in ("failed", "skipped") for s in states):
                    failed = [d for d, s in zip(job.depends, states) if s in ("failed", "skipped")]
                    results[line] = {"status": "skipped", "exit_code": None, "seconds": 0.0, "worker": None,
                                     "stderr_tail": f"not run: line(s) {', '.join(map(str, failed))} did not succeed"}
                    del waiting[line]
                    changed = True
                elif all(s == "ok" for s in states):
                    future = client.submit(_task, job.args, cwd, pure=False, key=f"hnf-batch-{line}-{os.getpid()}"
                                           f"-{time.monotonic_ns()}")
                    futures[future] = job
                    queue.add(future)
                    del waiting[line]

    release()
    done = 0
    for future in queue:
        job = futures.pop(future)
        try:
            result = future.result()
        except Exception as exc:  # the task itself failed (a lost worker past Dask's retries, ...)
            result = {"exit_code": None, "seconds": 0.0, "worker": None, "stderr_tail": f"task failed: {exc}"}
        result["status"] = "ok" if result["exit_code"] == 0 else "failed"
        results[job.line] = result
        release()
        done = len(results)
        if progress is not None:
            progress(done)
    release()
    return [{"line": job.line, "command": job.command, **results[job.line]} for job in jobs]
