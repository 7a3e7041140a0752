"""Blocks of a job as Dask tasks, their results consumed in order as they finish.

:func:`map_blocks` keeps a bounded window of tasks in flight (so memory holds a few blocks,
not the job), hands each result to ``consume`` in block order, and reports where each block
ran and which blocks were run more than once (a worker that died mid-task has its tasks
rerun by the scheduler: every task logs a ``hnf-block`` event when it starts).
"""

from __future__ import annotations

import secrets
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

BLOCK_EVENT = "hnf-block"
"""Dask event topic each task logs when it starts (block start, worker)."""


def _run_block(fn: Callable[..., Any], run_id: str, job: Any, start: int, points: Any) -> Any:
    """A task: log the start, then ``fn(job, start, points)`` on this worker (one torch thread)."""
    import torch
    from distributed import get_worker

    from hnf_cli.io.allocator import keep_freed_memory

    worker = get_worker()
    torch.set_num_threads(max(1, int(worker.state.nthreads)))
    keep_freed_memory()  # as the hnf command does: chunks reuse freed blocks (once per worker process)
    worker.log_event(BLOCK_EVENT, {"run": run_id, "start": int(start), "worker": worker.address})
    result = fn(job, start, points)
    result.host = worker.address
    return result


def _warm(prepare: Callable[[Any], Any], job: Any) -> float:
    started = time.perf_counter()
    prepare(job)
    return time.perf_counter() - started


def map_blocks(client: Any, fn: Callable[..., Any], job: Any, ranges: list[tuple[int, int]],
               read: Callable[[int, int], Any], consume: Callable[[Any], None], window: int | None = None,
               prepare: Callable[[Any], Any] | None = None) -> dict[str, Any]:
    """Run ``fn(job, a, read(a, b))`` for each ``(a, b)`` of ``ranges`` on the cluster; call
    ``consume(result)`` in the order of ``ranges``. ``prepare(job)`` (e.g. loading the
    checkpoint) runs first as one task per worker, so blocks do not pay for it (a worker that
    joins later prepares on its first block). Returns the engine part of the report:
    scheduler, workers, blocks per worker, retried blocks, preparation and per-task seconds."""
    from distributed import as_completed, wait

    run_id = secrets.token_hex(6)
    addresses = sorted(client.nthreads())  # every worker (scheduler_info() may list only a few)
    nworkers = max(1, len(addresses))
    prepare_seconds = 0.0
    if prepare is not None and addresses:
        started = time.perf_counter()
        warm = [client.submit(_warm, prepare, job, workers=[a], allow_other_workers=False, pure=False,
                              key=f"hnf-prepare-{run_id}-{i}") for i, a in enumerate(addresses)]
        wait(warm)
        for future in warm:
            future.result()  # a checkpoint that cannot be loaded fails here, once
        prepare_seconds = time.perf_counter() - started
    window = window or 2 * nworkers + 2
    futures: dict[Any, int] = {}
    pending = iter(enumerate(ranges))
    done: dict[int, Any] = {}
    next_index = 0
    started = time.perf_counter()

    def submit() -> Any | None:
        item = next(pending, None)
        if item is None:
            return None
        index, (a, b) = item
        future = client.submit(_run_block, fn, run_id, job, a, read(a, b), key=f"hnf-block-{run_id}-{a}",
                               pure=False)
        futures[future] = index
        return future

    starts: Counter[int] = Counter()

    def on_event(event: tuple[float, dict]) -> None:  # runs in the client's event loop
        if event[1].get("run") == run_id:
            starts[event[1]["start"]] += 1

    client.subscribe_topic(BLOCK_EVENT, on_event)  # a subscription is not capped like get_events' log
    per_worker: Counter[str] = Counter()
    task_seconds = 0.0
    try:
        queue = as_completed([f for f in (submit() for _ in range(window)) if f is not None])
        for future in queue:
            result = future.result()  # re-raises a task's error (HnfError and friends) here
            done[futures.pop(future)] = result
            per_worker[result.host] += 1
            task_seconds += result.seconds
            while next_index in done:
                consume(done.pop(next_index))
                next_index += 1
                new = submit()
                if new is not None:
                    queue.add(new)
    finally:
        client.unsubscribe_topic(BLOCK_EVENT)
    wall = time.perf_counter() - started
    for start, count in Counter(msg["start"] for _, msg in client.get_events(BLOCK_EVENT)
                                if msg.get("run") == run_id).items():
        starts[start] = max(starts[start], count)  # events the subscription had not delivered yet
    retried = sorted(start for start, count in starts.items() if count > 1)
    return {"engine": "dask", "scheduler": client.scheduler.address, "workers": nworkers,
            "blocks_per_worker": dict(per_worker), "retried_blocks": retried,
            "prepare_seconds": prepare_seconds, "task_seconds_mean": task_seconds / max(len(ranges), 1),
            "wall_seconds": wall}
