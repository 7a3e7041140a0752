"""Shared plumbing of the CLI: error reporting, devices, progress bars, reports."""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import wraps
from typing import Any, TypeVar

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from hnf_cli.errors import HnfError, HnfUsageError

stderr = Console(stderr=True)
F = TypeVar("F", bound=Callable[..., Any])


MAX_SEED = 2**63 - 1
"""Largest accepted ``--seed`` (torch, numpy and HDF5 attributes all hold 63-bit integers)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM turned into an exception, so cleanup (temporary outputs) runs as for Ctrl-C.

    A :class:`KeyboardInterrupt` subclass: ``except Exception`` in library code does not
    swallow it, while ``except BaseException`` cleanup (:func:`~hnf_cli.io.outputs.atomic_output`)
    still runs.
    """


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


@contextmanager
def sigterm_as_exception() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` (in the main thread only).

    Python's default SIGTERM kills the process at once, leaving temporary files behind;
    the previous handler is restored on exit (the CLI can run in-process, as in tests).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


INTERRUPTED_MESSAGE = "interrupted (Ctrl-C / SIGINT); no partial output was written, earlier files are intact"
TERMINATED_MESSAGE = "terminated (SIGTERM); no partial output was written, earlier files are intact"


def fail(message: str, code: int) -> None:
    """Print one ``error:`` line on stderr and exit with ``code``.

    The message is printed verbatim (escaped): a path holding ``[...]`` must neither
    vanish as console markup nor crash the error report.
    """
    from rich.markup import escape

    one_line = " ".join(part.strip() for part in str(message).strip().splitlines() if part.strip())
    stderr.print(f"[bold red]error:[/] {escape(one_line)}", markup=True, highlight=False, soft_wrap=True)
    raise SystemExit(code)


def handle_errors(fn: F) -> F:
    """Turn HnfError, interrupts and unexpected exceptions into one line and an exit code.

    Exit codes: 1 runtime failure, 2 bad usage, 130 interrupted (SIGINT), 143 (SIGTERM).
    ``HNF_DEBUG=1`` re-raises unexpected exceptions with their traceback.
    """

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except HnfError as exc:
            fail(str(exc), exc.exit_code)
        except Terminated:
            fail(TERMINATED_MESSAGE, 143)
        except KeyboardInterrupt:
            fail(INTERRUPTED_MESSAGE, 130)
        except MemoryError:
            fail("out of memory; use fewer points or a smaller job (--chunk, --max-memory, --batch, --n, "
                 "--eval-points, --mc-resolution)", 1)
        except SystemExit:
            raise
        except Exception as exc:  # noqa: BLE001 - the CLI must never print a traceback
            if os.environ.get("HNF_DEBUG"):
                raise
            first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
            fail(f"internal error ({type(exc).__name__}: {first}); rerun with HNF_DEBUG=1 for a traceback "
                 "and report it", 1)

    return wrapper  # type: ignore[return-value]


def resolve_device(name: str) -> Any:
    """A torch device from ``cpu``, ``cuda`` or ``cuda:N``; refuse an absent GPU clearly."""
    import torch

    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise HnfUsageError(f"--device {name} requested but CUDA is not available on this machine; "
                                "use --device cpu")
        try:
            device = torch.device(name)
        except RuntimeError:
            raise HnfUsageError(f"--device {name!r} is not a valid device; use cpu, cuda or cuda:N") from None
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise HnfUsageError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) present")
        return device
    raise HnfUsageError(f"--device {name!r} is not a valid device; use cpu, cuda or cuda:N")


def require_positive(name: str, value: float | int | None, *, allow_none: bool = False) -> None:
    """Refuse a non-positive or non-finite option value with a usage error."""
    if value is None and allow_none:
        return
    if value is None or not (value > 0 and math.isfinite(value)):
        raise HnfUsageError(f"{name} must be a positive number, got {value}")


def check_seed(seed: int) -> int:
    """Refuse a seed that torch, numpy or an HDF5 attribute cannot hold (usage error)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise HnfUsageError(f"--seed must be an integer from 0 to 2^63-1, got {seed}")
    return seed


def physical_memory_bytes() -> int | None:
    """Total RAM of this machine, or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):
        return None


def check_memory(what: str, need_bytes: float, fix: str) -> None:
    """Refuse, before any work, a job whose arrays alone would not fit in this machine's RAM.

    ``what`` names the option (``"--n 10000000000"``), ``fix`` says what to do instead.
    """
    total = physical_memory_bytes()
    if total is not None and need_bytes > total:
        raise HnfUsageError(f"{what} needs about {need_bytes / 2**30:,.0f} GiB of memory, more than this "
                            f"machine's {total / 2**30:,.0f} GiB; {fix}")


@contextmanager
def progress_bar(description: str, total: int, *, enabled: bool = True,
                 extra: str | None = None) -> Iterator[Callable[..., None]]:
    """A rich progress bar on stderr; yields ``update(completed, **fields)``."""
    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn()]
    if extra:
        columns.append(TextColumn(extra))
    with Progress(*columns, console=stderr, disable=not enabled, transient=False) as progress:
        task = progress.add_task(description, total=total, **({"loss": float("nan")} if extra else {}))

        def update(completed: int, **fields: Any) -> None:
            progress.update(task, completed=completed, **fields)

        yield update


def emit_report(report: dict[str, Any], *, as_json: bool, title: str) -> None:
    """Print a report: JSON on stdout with ``--json``, else a readable table on stdout."""
    if as_json:
        sys.stdout.write(json.dumps(report, indent=2, default=_json_default) + "\n")
        sys.stdout.flush()
        return
    from rich.table import Table

    table = Table(title=title, show_header=False, title_justify="left")
    for key, value in _flatten(report):
        table.add_row(key, _fmt(value))
    Console().print(table)


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    return str(value)


def _flatten(data: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    rows = []
    for key, value in data.items():
        if isinstance(value, dict):
            rows += _flatten(value, f"{prefix}{key}.")
        else:
            rows.append((f"{prefix}{key}", value))
    return rows


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def maybe_compiled(field, enabled: bool):
    """``field`` wrapped by :func:`~hnf_cli.fields.compiled.compile_field` for ``--compile``."""
    if not enabled:
        return field
    from hnf_cli.fields.compiled import compile_field

    return compile_field(field)
