"""What hnf accepts in a program file it did not write (``.pt2``, TorchScript): the rules
both audits share.

A program file is code: torch's own loaders unpickle members, evaluate expression strings,
``exec`` guard code and ``dlopen`` compiled members (see :mod:`hnf_cli.interop.pt2_archive`
and :mod:`hnf_cli.interop.torchscript_archive`). hnf reads such a file only when every
member is one a plain save of a field writes, every name is a plain identifier path and
every operator is a built-in tensor operator that touches no file. Anything else is
refused with :class:`UnsafeFileError`, which names the member and how to re-save, unless
the user passes ``--trust-file-code`` (:data:`TRUST_FLAG`).
"""

from __future__ import annotations

import pickletools
import re
import zipfile
from collections.abc import Callable
from pathlib import Path

from hnf_cli.errors import HnfError

__all__ = ["DENIED_OPERATORS", "NAME", "TOKEN", "TRUST_FLAG", "UnsafeFileError", "archive_members",
           "check_name", "check_operator", "check_pickle_globals", "is_tensor_global"]

TRUST_FLAG = "--trust-file-code"
"""The option that loads a refused program file with torch's own loader (which runs its code)."""

NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*\Z")
"""A dotted identifier path (``lin.weight``, ``layers.0.bias``): no quotes, spaces or brackets,
so it cannot break out of the Python source torch.fx generates from it."""
TOKEN = re.compile(r"[A-Za-z0-9_.:+\-]*\Z")
"""Any other string of a program's description (op names, versions, device types)."""

OPERATOR_NAMESPACES = ("aten", "prims", "prim")
DENIED_OPERATORS = frozenset({"save", "from_file"})
"""Built-in operators that read or write files (also refused: any operator with a string argument
named like a file)."""
FILE_ARGUMENTS = ("filename", "file", "path", "url")


TENSOR_GLOBALS = frozenset({"torch._utils _rebuild_tensor_v2", "torch._utils _rebuild_tensor",
                            "torch._utils _rebuild_parameter", "collections OrderedDict"})
STORAGE_GLOBAL = re.compile(r"torch [A-Za-z0-9]*Storage\Z")  # storage types named by persistent ids
PICKLE_OPCODES_REFUSED = frozenset({"STACK_GLOBAL", "INST", "OBJ", "NEWOBJ_EX", "EXT1", "EXT2", "EXT4"})


class UnsafeFileError(HnfError):
    """A program file holds something hnf does not load without ``--trust-file-code``."""


def archive_members(path: Path, what: str, fix: str) -> tuple[str, list[zipfile.ZipInfo]]:
    """(root folder, members) of a zip archive whose members all sit in one top folder,
    as ``torch.export.save`` and ``torch.jit.save`` write them."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise HnfError(f"{what} {path} is not a readable zip archive ({exc}); {fix}") from None
    roots = {m.filename.split("/", 1)[0] for m in members}
    if len(roots) != 1 or any("/" not in m.filename for m in members):
        raise HnfError(f"{what} {path} does not keep its members in one top folder as torch writes them "
                       f"(found {sorted(roots)[:3]}); {fix}")
    seen: set[str] = set()
    for member in members:  # the audit would size one copy and torch's reader might load the other
        if member.filename in seen:
            raise UnsafeFileError(f"{what} {path} holds {member.filename[:80]!r} twice, which torch never writes, "
                                  f"so it was not loaded; {fix}")
        seen.add(member.filename)
    return roots.pop(), members


def check_name(name: object, what: str, role: str) -> str:
    """``name`` if it is a :data:`NAME`; else :class:`UnsafeFileError`."""
    if not isinstance(name, str) or not NAME.match(name):
        raise UnsafeFileError(f"{what}: its {role} {str(name)[:60]!r} is not a plain identifier path; names with "
                              "quotes, spaces or brackets end up in generated Python code, so the file was not "
                              f"loaded ({TRUST_FLAG} loads it anyway and may run code)")
    return name


def check_operator(namespace: str, name: str, arguments: list[str], what: str,
                   namespaces: tuple[str, ...] = OPERATOR_NAMESPACES) -> None:
    """Refuse an operator outside ``namespaces`` (PyTorch's built-in ones), or one that reads
    or writes files. ``arguments`` are the names of the operator's string arguments (from its
    schema): a ``filename`` or ``path`` among them marks file access.
    """
    qualified = f"{namespace}::{name}"
    if namespace not in namespaces:
        raise UnsafeFileError(f"{what} calls {qualified}, an operator outside PyTorch's built-in tensor operators "
                              "(custom or compiled code), so it was not loaded; export a field built from plain "
                              f"tensor operations ({TRUST_FLAG} loads it anyway and runs that code)")
    if name.split(".")[0] in DENIED_OPERATORS or any(a in FILE_ARGUMENTS for a in arguments):
        raise UnsafeFileError(f"{what} calls {qualified}, which reads or writes files, so it was not loaded; "
                              f"a field has no use for it ({TRUST_FLAG} loads it anyway)")
    if "polynomial" in name:  # special_laguerre_polynomial_l(x, n): n steps per element, n from the file
        raise UnsafeFileError(f"{what} calls {qualified}, whose work grows with a number the file sets, so it "
                              f"was not loaded; a field has no use for it ({TRUST_FLAG} loads it anyway)")


def is_tensor_global(name: str) -> bool:
    """Whether a pickle global is one ``torch.save`` of plain tensors names."""
    return name in TENSOR_GLOBALS or bool(STORAGE_GLOBAL.match(name))


def check_pickle_globals(data: bytes, what: str, allowed: Callable[[str], bool], fix: str) -> None:
    """Read a pickle's opcodes without unpickling it: refuse a global ``allowed`` rejects
    (``"module name"``) and the opcodes torch's writers never use (``STACK_GLOBAL``, ``INST``,
    ``OBJ``, ...), through which a pickle names other Python objects."""
    try:
        for opcode, argument, _ in pickletools.genops(data):
            if opcode.name in PICKLE_OPCODES_REFUSED:
                raise UnsafeFileError(f"{what} uses the pickle opcode {opcode.name}, which torch's writers never "
                                      f"use, so it was not loaded; {fix} ({TRUST_FLAG} loads it anyway)")
            if opcode.name == "GLOBAL":
                name = str(argument).replace("\n", " ").strip()
                if not allowed(name):
                    raise UnsafeFileError(f"{what} names the Python object {name[:80]!r}, which unpickling would "
                                          f"build (and could run code), so it was not loaded; {fix} ({TRUST_FLAG} "
                                          "loads it anyway)")
    except UnsafeFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - pickletools raises ValueError and others on a damaged pickle
        raise HnfError(f"{what} is not a whole pickle ({type(exc).__name__}); the file is damaged") from None
