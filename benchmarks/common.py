"""Small helpers shared by the benchmark scripts: result files, thread option, peak RSS."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

THREADS_HELP = ("torch intra-op threads (default: torch's). On a CPU shared with other jobs, 1 thread gives far "
                "steadier timings: 2 threads competing for 2 busy cores lose 3-6x to descheduling")


def environment() -> dict[str, Any]:
    """Where a benchmark ran: torch version, its threads, the CPU, the date (for a result's meta)."""
    import platform
    import time

    import torch

    return {"torch": torch.__version__, "threads": torch.get_num_threads(),
            "machine": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d %H:%M")}


def write_report(out: Path, result: dict[str, Any], text: str, **json_options: Any) -> None:
    """Write ``<out>.json`` (``result``) and ``<out>.md`` (``text``), then print the Markdown."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2, **json_options))
    out.with_suffix(".md").write_text(text + "\n")
    print(text)


def proc_status(key: str) -> int:
    """A ``/proc/self/status`` entry in kB (``VmHWM``: peak RSS, ``VmRSS``: current RSS)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key + ":"))


def reset_peak_rss() -> bool:
    """Reset the process's RSS high-water mark (``VmHWM``); False where the kernel refuses.

    Used instead of ``ru_maxrss``, which a forked child inherits from its parent's size.
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False
