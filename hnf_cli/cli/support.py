"""Shared plumbing of the CLI: error reporting, signals, progress bars, reports on the console."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from functools import wraps
from typing import Any, TypeVar

import click
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from hnf_cli.errors import HnfError
from hnf_cli.jobs.common import Reporter

stderr = Console(stderr=True)
F = TypeVar("F", bound=Callable[..., Any])


class Terminated(KeyboardInterrupt):
    """SIGTERM turned into an exception, so cleanup (temporary outputs) runs as for Ctrl-C.

    A :class:`KeyboardInterrupt` subclass: ``except Exception`` in library code does not
    swallow it, while ``except BaseException`` cleanup (:func:`~hnf_cli.io.atomic.atomic_output`)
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
        except (click.exceptions.Exit, typer.Exit) as exc:  # an exit code the command chose itself
            raise SystemExit(exc.exit_code) from None
        except Exception as exc:  # noqa: BLE001 - the CLI must never print a traceback
            if os.environ.get("HNF_DEBUG"):
                raise
            first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
            fail(f"internal error ({type(exc).__name__}: {first}); rerun with HNF_DEBUG=1 for a traceback "
                 "and report it", 1)

    return wrapper  # type: ignore[return-value]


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


class ConsoleReporter(Reporter):
    """A job's progress on stderr: rich progress bars and spinners (none when ``quiet``),
    dim notes (none when ``quiet``) and yellow warnings (always)."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet

    def bar(self, description: str, total: int, *, extra: str | None = None
            ) -> AbstractContextManager[Callable[..., None]]:
        return progress_bar(description, total, enabled=not self.quiet, extra=extra)

    def status(self, message: str) -> AbstractContextManager[Any]:
        return stderr.status(message, spinner="dots") if not self.quiet else nullcontext()

    def note(self, message: str) -> None:
        if not self.quiet:
            stderr.print(f"[dim]{message}[/]", highlight=False)

    def warn(self, message: str) -> None:
        stderr.print(f"[yellow]warning:[/] {message}", highlight=False, soft_wrap=True)
