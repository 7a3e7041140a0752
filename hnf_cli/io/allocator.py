"""Keep freed memory for reuse inside the process (glibc's malloc), so chunked jobs stop
paying page faults.

Every chunk of an operator allocates the same large tensors again (samples, features, the
MLP's activations: megabytes each). glibc serves blocks above its mmap threshold (128 kB at
first, adapting up to 32 MiB) with a fresh ``mmap`` and gives them back on free, so each
chunk touches new pages, one page fault per 4 kB. Measured on ``hnf evaluate`` of the bunny
(32768 points, every operator, 2 threads): 13.6 million page faults and 34 s of system time
in a 70 s run; with the threshold at its maximum and the heap kept (this module), 0.3
million, 1.6 s and 56 s (SFD_256 19.7 -> 11.2 s, polyfit 10.4 -> 6.6 s, GAD 15.4 -> 11.8 s).

Memory freed stays with the process (up to its peak, which the chunking bounds) instead of
going back to the system between chunks: ``hnf normals bunny.ckpt --n 65536`` peaked at
651 MB against 592 MB (``MALLOC_TRIM_THRESHOLD_=131072``, glibc's default value) and took
30.4 s against 42.8 s (8.2 million page faults there, 0.26 million here). Only on Linux with glibc; a user's own
``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` win.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1  # mallopt's parameter numbers (malloc.h)
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 * 2**20
"""glibc's largest mmap threshold on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``)."""
TRIM_THRESHOLD_BYTES = 2**30
"""Free memory at the top of the heap kept before glibc returns it to the system."""


@functools.cache
def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (see the module doc); True
    when set. Idempotent; does nothing elsewhere (other C libraries, other systems) or
    where the user set glibc's own variables.

    >>> keep_freed_memory() in (True, False)
    True
    """
    if not sys.platform.startswith("linux"):
        return False
    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or os.environ.get("MALLOC_TRIM_THRESHOLD_"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mapped = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
    return bool(mapped) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
