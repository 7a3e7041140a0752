"""Atomic writing: a command's output appears whole or not at all.

:func:`atomic_output` writes to a temporary file in the destination folder and moves
it onto the destination only when writing has finished, so an interrupted command
never leaves a truncated file, and an existing file survives a failure untouched.
:func:`check_output_path` checks a destination before long work starts.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

from hnf_cli.errors import HnfError, HnfUsageError

__all__ = ["atomic_output", "check_output_path"]


def check_output_path(path: str | Path, force: bool) -> Path:
    """Check that ``path`` can be written, without writing anything.

    Call it before long work so a command fails early on a bad output path.

    Parameters
    ----------
    path : str or Path
        Destination file; ``"-"`` (standard output) passes without checks.
    force : bool
        Whether an existing file may be overwritten.

    Returns
    -------
    Path
        ``path`` as a :class:`~pathlib.Path`.

    Raises
    ------
    HnfUsageError
        The file exists and ``force`` is false, or the path is a folder.
    HnfError
        The parent folder does not exist or is not writable.
    """
    if str(path) == "-":  # standard output: nothing to check
        return Path("-")
    path = Path(path)
    if path.is_dir():
        raise HnfUsageError(f"output {path} is a folder; pass a file name")
    if (path.exists() or path.is_symlink()) and not force:
        raise HnfUsageError(f"output {path} exists; pass --force to overwrite")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise HnfError(f"output folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise HnfError(f"output folder {parent} is not writable; choose another location")
    return path


@contextlib.contextmanager
def atomic_output(path: str | Path, *, force: bool) -> Iterator[Path]:
    """Yield a temporary path that replaces ``path`` when the block completes.

    The temporary file lies in the destination folder (so :func:`os.replace`
    is atomic) and is named ``.{name}.tmp-{pid}-{random}{suffix}``, keeping the
    suffix so libraries that pick the format from it (h5py, trimesh) work.
    If the block raises anything, ``KeyboardInterrupt`` included, the
    temporary file is removed and an existing ``path`` is left intact.

    Parameters
    ----------
    path : str or Path
        Destination file.
    force : bool
        Whether an existing file may be overwritten.

    Yields
    ------
    Path
        The temporary path to write to (not created yet).

    Raises
    ------
    HnfUsageError, HnfError
        As :func:`check_output_path`; :class:`HnfError` also if the block
        wrote nothing to the temporary path.
    """
    if str(path) == "-":
        raise HnfError("internal error: atomic_output needs a file path, not '-' (stdout)")
    path = check_output_path(path, force)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")
    try:
        try:
            yield tmp
        except OSError as exc:  # disk full, permissions, a vanished folder: one clear line, not a traceback
            raise HnfError(f"cannot write output {path}: {_os_reason(exc)}; check the free space and "
                           "permissions of its folder") from exc
        if not tmp.exists():
            raise HnfError(f"internal error: nothing was written for output {path}")
        _commit(tmp, path, force)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _commit(tmp: Path, path: Path, force: bool) -> None:
    """Move the finished ``tmp`` onto ``path`` atomically.

    Without ``force`` the move must not replace a file that another process created
    meanwhile (two jobs writing one output at once): a hard link creates ``path`` only
    if it does not exist, atomically; filesystems without hard links fall back to a
    check and a rename.
    """
    exists = HnfUsageError(f"output {path} exists; pass --force to overwrite")
    try:
        if force:
            os.replace(tmp, path)
            return
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise exists from None
        except OSError:  # no hard links here (some network or FAT filesystems)
            if path.exists() or path.is_symlink():
                raise exists from None
            os.replace(tmp, path)
            return
        with contextlib.suppress(OSError):
            tmp.unlink()  # path now holds the data; the second name goes
    except OSError as exc:
        raise HnfError(f"cannot write output {path}: {_os_reason(exc)}; check the free space and permissions "
                       "of its folder") from exc


def _os_reason(exc: OSError) -> str:
    if exc.strerror:
        return exc.strerror
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
