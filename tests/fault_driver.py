"""Run ``hnf`` in a child process that pauses at a chosen moment, so a test can signal it there.

Used by tests/test_faults.py. A child runs :func:`run` (a forked copy of a process that has
already imported torch, so it starts in milliseconds) or this file as a script (``python
tests/fault_driver.py MODE MARKER ARGS...``, a fresh interpreter). Modes:

``progress``
    pause inside the job's first progress update that is not the last one: the command
    is mid-run (training steps, operator chunks), nothing has been written yet.
``commit``
    pause when the finished temporary output is about to be moved onto the output
    (``os.replace`` / ``os.link``): the output is mid-write, its temporary file is on disk.
``barrier``
    like ``commit``, but instead of pausing, wait until every marker named in
    ``HNF_TEST_BARRIER`` (colon-separated) exists, then go on: concurrent runs reach the
    final write together.

On reaching that moment the child creates ``MARKER``; in ``progress`` and ``commit`` mode
it then sleeps (up to a minute) until a signal arrives. Everything else is the real CLI:
``hnf_cli.cli.main``, its signal handling and exit codes.
"""

from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path


def _pause(marker: Path, mode: str) -> None:
    marker.write_text(str(os.getpid()))
    if mode == "barrier":
        others = [Path(p) for p in os.environ.get("HNF_TEST_BARRIER", "").split(":") if p]
        deadline = time.monotonic() + 60
        while not all(p.exists() for p in others) and time.monotonic() < deadline:
            time.sleep(0.005)
        return
    time.sleep(60)  # the signal arrives here; should it not, the job simply goes on


def install(mode: str, marker: Path) -> None:
    """Patch the pause point for ``mode`` into this process."""
    state = {"fired": False}
    if mode == "progress":
        from hnf_cli.cli import support

        real = support.progress_bar

        @contextmanager
        def pausing_progress_bar(description, total, **kwargs):
            with real(description, total, **kwargs) as update:
                def wrapped(completed, **fields):
                    update(completed, **fields)
                    if not state["fired"] and 0 < completed < total:
                        state["fired"] = True
                        _pause(marker, mode)

                yield wrapped

        support.progress_bar = pausing_progress_bar
        return
    target = os.environ.get("HNF_TEST_TARGET")  # the output name whose commit pauses
    for name in ("replace", "link"):
        real_fn = getattr(os, name)

        def wrapped(src, dst, *args, _real=real_fn, **kwargs):
            if not state["fired"] and (target is None or Path(dst).name == target):
                state["fired"] = True
                _pause(marker, mode)
            return _real(src, dst, *args, **kwargs)

        setattr(os, name, wrapped)


def interruptible() -> None:
    """Let SIGINT raise KeyboardInterrupt here even when the test run itself was started
    in the background of a script (which makes every child inherit SIGINT as ignored)."""
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)


def run(mode: str, marker: str, argv: list[str], stdout: str, stderr: str, env: dict[str, str]) -> None:
    """Child entry point: redirect output to files, patch, run ``hnf argv``, exit with its code."""
    os.environ.update(env)
    for fd, path in ((1, stdout), (2, stderr)):
        handle = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(handle, fd)
        os.close(handle)
    os.chdir(env.get("HNF_TEST_CWD", os.getcwd()))
    interruptible()
    install(mode, Path(marker))
    from hnf_cli.cli import main

    code = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(code)


if __name__ == "__main__":
    interruptible()
    install(sys.argv[1], Path(sys.argv[2]))
    from hnf_cli.cli import main

    sys.exit(main(sys.argv[3:]))
