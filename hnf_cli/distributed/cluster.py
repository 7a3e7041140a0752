"""Connecting to Dask: ``--workers N`` starts a local cluster of N processes with one thread each,
listening on the loopback interface only; ``--scheduler tcp://HOST:PORT`` joins a running one
(started by ``dask scheduler`` / ``dask worker``, dask-jobqueue on Slurm, Kubernetes, ...).

Example
-------
>>> from hnf_cli.distributed.cluster import check_scheduler_address
>>> check_scheduler_address("tcp://127.0.0.1:8786")
'tcp://127.0.0.1:8786'
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Iterator
from typing import Any

from hnf_cli.errors import HnfError, HnfUsageError

CONNECT_TIMEOUT_S = 30
"""Seconds to wait for a scheduler given by ``--scheduler``."""

_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx|ws|wss)://[^\s/]+(:\d+)?/?$")


def check_scheduler_address(address: str) -> str:
    """Refuse anything but a Dask address such as ``tcp://HOST:PORT``."""
    if not _ADDRESS.match(str(address)):
        raise HnfUsageError(f"--scheduler must be a Dask address such as tcp://HOST:8786, got {address!r}")
    return str(address)


@contextlib.contextmanager
def connect(*, workers: int | None = None, scheduler: str | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: on a new local cluster of ``workers`` processes (one thread
    each; it and its dashboard listen on 127.0.0.1 only), closed on exit, or on the scheduler at ``scheduler``."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - dask[distributed] is a dependency
        raise HnfError("--workers / --scheduler need dask[distributed]; pip install 'dask[distributed]'") from exc
    if scheduler is not None:
        address = check_scheduler_address(scheduler)
        try:
            client = Client(address, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            raise HnfError(f"cannot reach the Dask scheduler at {address} ({type(exc).__name__}); start it with "
                           "`dask scheduler` or check the address") from exc
        try:
            yield client
        finally:
            client.close()
        return
    if workers is None or workers < 1:
        raise HnfUsageError(f"--workers must be a positive number of processes, got {workers}")
    cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()
