"""Errors that the CLI turns into one clear line and a non-zero exit code.

Library code raises :class:`HnfError` (runtime failure, exit 1) or
:class:`HnfUsageError` (bad argument value, exit 2); the CLI catches both and
prints ``error: <message>`` on stderr without a traceback.
"""

from __future__ import annotations


class HnfError(Exception):
    """A runtime failure with a message that names the problem and the fix."""

    exit_code: int = 1


class HnfUsageError(HnfError):
    """A bad command-line value (exit code 2, like Typer's own usage errors)."""

    exit_code: int = 2
