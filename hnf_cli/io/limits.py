"""Bounds on what a file may make hnf allocate, checked before anything is allocated.

Every reader of a file that declares sizes (checkpoints, resume states, the
ground-truth cache, point files) compares what the file would cost in memory with a
budget first, so that a crafted or corrupt file gives a one-line error instead of
exhausting the machine's memory (the kernel's OOM killer can take other processes
with it).

The budget is ``--max-memory`` (MB) where a command has it; otherwise
:data:`DEFAULT_BUDGET_FRACTION` of this machine's RAM, at most
:data:`DEFAULT_BUDGET_CAP_MB`. The environment variable ``HNF_MAX_MEMORY_MB`` overrides
that default (for a shared machine or a container whose limit the OS does not report).

Torch archives (``torch.save`` zip files) are only read when every member is stored
uncompressed, as ``torch.save`` writes them: a compressed member could inflate a small
file into gigabytes (a decompression bomb), and the uncompressed sizes of stored
members are bounded by the file's own size. Their pickles are scanned first
(:func:`check_pickle_expansion`): a pickle that shares one object many times (the memo) can
describe an object too large to hash or walk, which ``torch.load(weights_only=True)`` would
build all the same.
"""

from __future__ import annotations

import math
import os
import pickletools
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path

from hnf_cli.errors import HnfError, HnfUsageError, exception_reason

__all__ = ["DEFAULT_BUDGET_CAP_MB", "DEFAULT_BUDGET_FRACTION", "MAX_PICKLE_BYTES", "MAX_PICKLE_EXPANSION",
           "check_allocation", "check_pickle_expansion", "check_regular_file", "check_torch_archive",
           "memory_budget_bytes", "physical_memory_bytes"]

DEFAULT_BUDGET_FRACTION = 0.5
"""Share of physical memory one hnf process may allocate for what a file declares."""
DEFAULT_BUDGET_CAP_MB = 16384.0
"""Upper bound of the default budget, in MB (2^20 bytes)."""
MAX_PICKLE_BYTES = 64 * 2**20
"""Largest ``data.pkl`` member accepted in a torch archive (hnf's are a few kB)."""
MAX_PICKLE_EXPANSION = 10**7
"""Largest expanded size (objects counted once per reference, see :func:`check_pickle_expansion`)
of one object a torch pickle may build: a real checkpoint's is at most a few times the number of
its opcodes (a 64 MiB pickle of plain data stays near that), a shared-tuple bomb's doubles per
memo level."""
BUDGET_ENV = "HNF_MAX_MEMORY_MB"


def check_regular_file(path: str | Path, what: str) -> int:
    """The size in bytes of ``path`` when it is a regular file (after symlinks); else :class:`HnfError`.

    Called before any reader opens a file it was given: a device (``/dev/zero``), a FIFO with
    no writer or a socket would read forever or block, and their reported size bounds nothing.

    >>> check_regular_file("/dev/null", "checkpoint")
    Traceback (most recent call last):
    hnf_cli.errors.HnfError: checkpoint /dev/null is a character device, not a regular file; pass a file
    """
    import stat

    try:
        info = os.stat(path)
    except FileNotFoundError:
        from hnf_cli.errors import HnfFileNotFoundError

        raise HnfFileNotFoundError(f"{what} {path} does not exist") from None
    except OSError as exc:
        raise HnfError(f"cannot read {what} {path} ({exc.strerror or type(exc).__name__})") from None
    if stat.S_ISREG(info.st_mode):
        return int(info.st_size)
    kind = ("folder" if stat.S_ISDIR(info.st_mode) else "character device" if stat.S_ISCHR(info.st_mode)
            else "block device" if stat.S_ISBLK(info.st_mode) else "FIFO (named pipe)" if stat.S_ISFIFO(info.st_mode)
            else "socket" if stat.S_ISSOCK(info.st_mode) else "special file")
    raise HnfError(f"{what} {path} is a {kind}, not a regular file; pass a file")


MMAP_THRESHOLD_BYTES = 2**20
"""Allocations at least this large are served by mmap in a block-by-block run (see
:func:`pin_mmap_threshold`)."""


def pin_mmap_threshold(nbytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold so that a long block-by-block run's RSS stays flat.

    glibc raises its mmap threshold each time a large mmapped block is freed (up to 32 MiB),
    after which torch's per-block buffers of a few MiB come from the heap, which fragments
    and is not given back: a streamed ``hnf normals`` of 2^22 queries on the bunny field
    grew from 430 MB to 1.34 GB, and stayed at 340-370 MB with the threshold fixed at 1 MiB
    (``MALLOC_MMAP_THRESHOLD_=1048576``; measured 2026-12-17). Returns False (and changes
    nothing) where the C library is not glibc.
    """
    import ctypes
    import ctypes.util

    m_mmap_threshold = -3  # glibc's malloc.h
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(m_mmap_threshold, int(nbytes)))
    except (OSError, AttributeError):
        return False


def physical_memory_bytes() -> int | None:
    """Total RAM of this machine, or None where the OS does not say."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):
        return None


def memory_budget_bytes(max_memory_mb: float | None = None) -> int:
    """The allocation budget in bytes: ``max_memory_mb`` if given, else the default.

    >>> memory_budget_bytes(512)
    536870912
    """
    if max_memory_mb is None:
        env = os.environ.get(BUDGET_ENV)
        if env:
            try:
                max_memory_mb = float(env)
            except ValueError:
                raise HnfUsageError(f"{BUDGET_ENV}={env!r} is not a number of MB") from None
            if not (max_memory_mb > 0 and math.isfinite(max_memory_mb)):
                raise HnfUsageError(f"{BUDGET_ENV} must be a positive number of MB, got {env!r}")
    if max_memory_mb is not None:
        return int(max_memory_mb * 2**20)
    total = physical_memory_bytes()
    cap = int(DEFAULT_BUDGET_CAP_MB * 2**20)
    return cap if total is None else min(cap, int(total * DEFAULT_BUDGET_FRACTION))


def check_allocation(what: str, need_bytes: float, budget_bytes: int, fix: str) -> None:
    """Raise :class:`HnfError` when ``need_bytes`` exceeds ``budget_bytes``.

    ``what`` names the thing (``"checkpoint x.ckpt: field ngp"``), ``fix`` says what to do.
    """
    if need_bytes > budget_bytes:
        raise HnfError(f"{what} would need {_size(need_bytes)} of memory, over the budget of {_size(budget_bytes)}; "
                       f"{fix}")


MAX_COMPRESSED_MEMBER_BYTES = 64 * 2**20
"""Largest declared size of a member that may be compressed (TorchScript's code files)."""


_EOCD = struct.Struct("<4s4H2LH")
"""A zip's end of central directory record: signature, disk numbers, entry counts (this disk,
total), directory size and offset, comment length (PKWARE APPNOTE 4.3.16)."""
_ZIP64_LOCATOR = struct.Struct("<4sLQL")
_ZIP64_EOCD = struct.Struct("<4sQ2H2L4Q")


def zip_directory_size(path: Path) -> tuple[int, int] | None:
    """(entries, central directory bytes) a zip file declares in its end record (zip64's where
    the classic fields overflow), read from its last 64 kB only; None when it has no end record.

    Found as :mod:`zipfile` finds it (at the very end, else the last signature within the comment
    window), so the count bounds what ``zipfile.ZipFile`` would parse; the directory size matters
    too, since ``zipfile`` reads entries until it has consumed that many bytes.

    >>> import tempfile, zipfile; f = Path(tempfile.mkdtemp()) / "a.zip"
    >>> with zipfile.ZipFile(f, "w") as z: z.writestr("a", b"1"); z.writestr("bb", b"2")
    >>> zip_directory_size(f)
    (2, 95)
    """
    with open(path, "rb") as handle:
        size = handle.seek(0, 2)
        start = max(0, size - _EOCD.size - 2**16)
        handle.seek(start)
        tail = handle.read()
        at = len(tail) - _EOCD.size if tail[-_EOCD.size:].startswith(b"PK\x05\x06") else tail.rfind(b"PK\x05\x06")
        if at < 0 or at + _EOCD.size > len(tail):
            return None
        fields = _EOCD.unpack_from(tail, at)
        entries, directory = fields[4], fields[5]
        locator_at = start + at - _ZIP64_LOCATOR.size
        if locator_at >= 0:
            handle.seek(locator_at)
            locator = _ZIP64_LOCATOR.unpack(handle.read(_ZIP64_LOCATOR.size))
            if locator[0] == b"PK\x06\x07" and 0 <= locator[2] <= size - _ZIP64_EOCD.size:
                handle.seek(locator[2])
                record = _ZIP64_EOCD.unpack(handle.read(_ZIP64_EOCD.size))
                if record[0] == b"PK\x06\x06":
                    entries, directory = max(entries, record[7]), max(directory, record[8])
    return entries, directory


MAX_ZIP_ENTRIES = 100_000
"""Most members a zip archive hnf reads may list: ``torch.save`` writes one per tensor (a
checkpoint with its optimizer state: thousands), ``torch.export`` / ``torch.jit`` one per weight and
code file. Read from the end record before :class:`zipfile.ZipFile` parses the central directory,
whose memory (a ``ZipInfo`` of about 0.5 kB per member) and time grow with the count."""
MAX_ZIP_DIRECTORY_BYTES = 512 * MAX_ZIP_ENTRIES
"""Largest central directory read (an entry is 46 bytes plus its name, about 60-120 for torch's)."""


def check_zip_directory(path: str | Path, what: str, fix: str, max_entries: int = MAX_ZIP_ENTRIES,
                        max_directory_bytes: int = MAX_ZIP_DIRECTORY_BYTES) -> None:
    """Refuse (:class:`HnfError`) a zip file whose end record declares more than ``max_entries``
    members or ``max_directory_bytes`` of central directory, before anything parses it."""
    declared = zip_directory_size(Path(path))
    if declared is not None and (declared[0] > max_entries or declared[1] > max_directory_bytes):
        raise HnfError(f"{what} {path} lists {declared[0]:,} members ({declared[1]:,} bytes of zip directory), "
                       f"more than the {max_entries:,} hnf reads in such a file; corrupt or crafted? {fix}")


def check_torch_archive(path: str | Path, budget_bytes: int, what: str, fix: str,
                        may_compress: Callable[[str], bool] | None = None) -> None:
    """Check a ``torch.save`` zip archive's members before ``torch.load`` reads them.

    Refuses (with :class:`HnfError`) a file that is not a zip archive, a compressed
    member (``torch.save`` stores members uncompressed; a compressed one could inflate
    without bound), a pickle over :data:`MAX_PICKLE_BYTES` and members whose declared
    sizes add up to more than the file itself or than ``budget_bytes``.
    ``may_compress(name)`` names members that may be compressed (``torch.jit.save``
    deflates its code): each declares at most :data:`MAX_COMPRESSED_MEMBER_BYTES`, which
    is what the readers allocate, and counts against the budget.
    """
    path = Path(path)
    check_zip_directory(path, what, fix)
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise HnfError(f"{what} {path} is unreadable (not a torch zip archive: {exc}); {fix}") from None
    on_disk = path.stat().st_size
    total = inflated = 0
    for member in members:
        if member.compress_type != zipfile.ZIP_STORED and may_compress is not None and may_compress(member.filename):
            if member.file_size > MAX_COMPRESSED_MEMBER_BYTES:
                raise HnfError(f"{what} {path} declares a {_size(member.file_size)} compressed member "
                               f"({member.filename}), far larger than any such file holds; {fix}")
            total += member.compress_size
            inflated += member.file_size
            continue
        if member.compress_type != zipfile.ZIP_STORED:
            raise HnfError(f"{what} {path} has a compressed member ({member.filename}); torch.save never writes "
                           f"one, so the file was not made by hnf and was not loaded; {fix}")
        if member.filename.endswith(".pkl") and member.file_size > MAX_PICKLE_BYTES:
            raise HnfError(f"{what} {path} declares a {_size(member.file_size)} pickle "
                           f"({member.filename}), far larger than any hnf file; {fix}")
        total += member.file_size
    if total > on_disk:
        raise HnfError(f"{what} {path} declares {_size(total)} of content in a {_size(on_disk)} file "
                       f"(corrupt or crafted); {fix}")
    check_allocation(f"{what} {path}", total + inflated, budget_bytes, fix)
    pickles = [m for m in members if m.filename.endswith(".pkl") and m.compress_type == zipfile.ZIP_STORED]
    try:
        with zipfile.ZipFile(path) as archive:
            for member in pickles:
                check_pickle_expansion(archive.read(member), f"{what} {path} ({member.filename})", fix)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise HnfError(f"{what} {path} is unreadable ({exc}); {fix}") from None


_EXTENDS = frozenset(("APPEND", "APPENDS", "SETITEM", "SETITEMS", "ADDITEMS", "BUILD", "READONLY_BUFFER"))
"""Opcodes that add to the object below their arguments (it keeps its identity: no new part)."""


def _opcode_table() -> dict[int, tuple[str, int, str, int, bool, int]]:
    """Per opcode byte: (name, argument length rule, memo role, items popped below a mark or in
    all, pops to a mark, items pushed), from :mod:`pickletools`' descriptions."""
    table = {}
    for op in pickletools.opcodes:
        before = op.stack_before
        mark = pickletools.markobject in before
        fixed = before.index(pickletools.markobject) if mark else len(before)
        role = ("put" if op.name in ("PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE") else
                "get" if op.name in ("GET", "BINGET", "LONG_BINGET") else
                "mark" if op.name == "MARK" else "stop" if op.name == "STOP" else
                "dup" if op.name == "DUP" else "extend" if op.name in _EXTENDS else "build")
        rule = 0 if op.arg is None else op.arg.n
        if op.arg is not None and op.arg.name == "stringnl_noescape_pair":
            rule = -10  # two lines (GLOBAL, INST)
        table[op.code.encode("latin-1")[0]] = (op.name, rule, role, fixed, mark, len(op.stack_after))
    return table


_OPCODES = _opcode_table()
_LENGTH_BYTES = {pickletools.TAKEN_FROM_ARGUMENT1: (1, False), pickletools.TAKEN_FROM_ARGUMENT4: (4, True),
                 pickletools.TAKEN_FROM_ARGUMENT4U: (4, False), pickletools.TAKEN_FROM_ARGUMENT8U: (8, False)}


def check_pickle_expansion(data: bytes, what: str, fix: str, limit: int = MAX_PICKLE_EXPANSION) -> int:
    """The largest expanded size of an object the pickle ``data`` builds; :class:`HnfError` past ``limit``.

    Nothing is unpickled: the opcodes (as :mod:`pickletools` describes them) are run on a
    stack of sizes. A value pushed counts 1; an opcode that builds from stack items
    (``TUPLE*``, ``LIST``, ``DICT``, ``REDUCE``, ``NEWOBJ`` ...) gives 1 + the sum of their
    sizes, one that adds to an object (``SETITEM(S)``, ``APPEND(S)``, ``BUILD``) adds their
    sizes to it; the memo keeps the size of what was put, so a shared object counts once per
    reference. ``(t, t)`` nested 64 times is 2^64 parts to hash or compare though the pickle
    is 1 kB; a tree of plain data is at most about its opcode count. One pass, linear in the
    pickle's length (a damaged or truncated pickle is refused).

    >>> check_pickle_expansion(b"\\x80\\x02]q\\x00(K\\x01K\\x02e.", "x", "fix")
    3
    """
    stack: list[int] = []
    marks: list[int] = []
    memo: dict[int, int] = {}
    largest, pos, end = 0, 0, len(data)
    view = memoryview(data)
    try:
        while True:
            if pos >= end:
                raise ValueError("the pickle ends before its STOP opcode")
            entry = _OPCODES.get(data[pos])
            if entry is None:
                raise ValueError(f"unknown opcode {data[pos]:#04x} at byte {pos}")
            name, rule, role, fixed, mark, pushed = entry
            pos += 1
            key = pos
            if rule > 0:
                pos += rule
            elif rule == pickletools.UP_TO_NEWLINE or rule == -10:
                for _ in range(2 if rule == -10 else 1):
                    newline = data.find(b"\n", pos)
                    if newline < 0:
                        raise ValueError(f"{name} at byte {key - 1} has no end of line")
                    pos = newline + 1
            elif rule < 0:
                width, signed = _LENGTH_BYTES[rule]
                length = int.from_bytes(view[pos:pos + width], "little", signed=signed)
                if length < 0:
                    raise ValueError(f"{name} at byte {key - 1} declares a negative length")
                pos += width + length
            if pos > end:
                raise ValueError(f"the pickle is truncated in {name} at byte {key - 1}")
            if role == "build" or role == "extend":
                popped = 0
                if mark:
                    start = marks.pop()
                    popped = sum(stack[start:])
                    del stack[start:]
                for _ in range(fixed):
                    popped += stack.pop()
                size = popped if role == "extend" else 1 + popped
                if size > limit:
                    raise HnfError(f"{what}: its pickle builds an object of more than {limit:,} parts from shared "
                                   f"references (a crafted file that would hang the loader), so it was not loaded; "
                                   f"{fix}")
                largest = max(largest, size)
                if pushed:
                    stack += [size] * pushed
            elif role == "put" or role == "get":
                index = (len(memo) if name == "MEMOIZE" else int(bytes(view[key:pos - 1])) if rule < 0
                         else int.from_bytes(view[key:pos], "little"))
                if role == "put":
                    memo[index] = stack[-1]
                else:
                    stack.append(memo.get(index, 1))
            elif role == "mark":
                marks.append(len(stack))
            elif role == "dup":
                stack.append(stack[-1])
            else:  # STOP
                return largest
    except (ValueError, IndexError) as exc:  # truncated, unknown opcode, stack underflow
        reason = exception_reason(exc)
        raise HnfError(f"{what}: its pickle is damaged, not a whole pickle ({reason}), so it was not loaded; "
                       f"{fix}") from None


def _size(nbytes: float) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("kiB", 2**10)):
        if nbytes >= scale:
            return f"{nbytes / scale:,.1f} {unit}"
    return f"{int(nbytes)} bytes"
