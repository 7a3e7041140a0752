"""Errors that the CLI turns into one clear line and a non-zero exit code.

Library code raises :class:`HnfError` (runtime failure, exit 1),
:class:`HnfUsageError` (bad argument value, exit 2; also a :class:`ValueError`) or
:class:`HnfFileNotFoundError` (a missing input file, exit 1; also a
:class:`FileNotFoundError`); the CLI catches them and prints ``error: <message>`` on
stderr without a traceback. Python callers can catch them idiomatically
(``except ValueError``, ``except FileNotFoundError``) or all at once (``except HnfError``).
"""

from __future__ import annotations


class HnfError(Exception):
    """A runtime failure with a message that names the problem and the fix."""

    exit_code: int = 1


class HnfUsageError(HnfError, ValueError):
    """A bad command-line value (exit code 2, like Typer's own usage errors)."""

    exit_code: int = 2


class HnfFileNotFoundError(HnfError, FileNotFoundError):
    """An input file (checkpoint, mesh, points) that does not exist (exit code 1)."""

    exit_code: int = 1



def exception_reason(exc: BaseException) -> str:
    """The first line of ``exc``'s message (at most 160 characters), or its type's name when it
    has none: what a one-line error says of a library failure.

    >>> exception_reason(ValueError("bad header\\nat byte 12"))
    'bad header'
    >>> exception_reason(KeyError())
    'KeyError'
    """
    text = str(exc).strip()
    return text.splitlines()[0][:160] if text else type(exc).__name__
