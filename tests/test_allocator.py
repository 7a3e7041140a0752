"""hnf_cli.io.allocator: freed blocks are reused (fewer page faults per chunk), only where glibc is."""

from __future__ import annotations

import subprocess
import sys

import pytest

# each round allocates three 12 MB tensors and frees them, as an operator's chunk does with its
# samples and activations; prints the minor page faults of 40 rounds
PROGRAM = """
import resource, sys, torch
if sys.argv[1] == "keep":
    from hnf_cli.io.allocator import keep_freed_memory
    assert keep_freed_memory()
def chunk():
    a, b, c = (torch.ones(3 * 2**20) for _ in range(3))
    return float(a.sum() + b.sum() + c.sum())
chunk()  # warm up: the first round faults in either case
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(40):
    chunk()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    env = {"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", PROGRAM, mode], capture_output=True, text=True, env=env,
                          check=True, timeout=300)
    return int(done.stdout.split()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_freed_blocks_are_reused_instead_of_faulted_in_again():
    plain = _faults("plain")
    # measured: about 61000 faults by default (glibc trims the heap after each round and
    # faults the pages in again), 9000-12000 with the freed blocks kept; on a busy machine one
    # run of the kept mode once gave 18432 of 55133: other work only adds faults, so the fewer
    # of two runs is the measurement
    kept = _faults("keep")
    if kept >= plain / 3:
        kept = min(kept, _faults("keep"))
    assert plain > 30_000
    assert kept < plain / 3


def test_a_users_own_glibc_setting_wins(monkeypatch):
    from hnf_cli.io import allocator

    allocator.keep_freed_memory.cache_clear()
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "65536")
    try:
        assert allocator.keep_freed_memory() is False
    finally:
        allocator.keep_freed_memory.cache_clear()
