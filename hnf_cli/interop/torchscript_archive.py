"""TorchScript files (``torch.jit.save``) audited before and after ``torch.jit.load``.

What ``torch.jit.load`` does with a file (torch 2.13): its pickles (``data.pkl``,
``constants.pkl``, debug ``*.debug_pkl``) are read by TorchScript's own C++ unpickler, which
builds tensors, lists, dicts and the archive's own ``__torch__`` classes, never Python
objects; its ``code/`` members are TorchScript source, compiled by the TorchScript
compiler, not Python's. What code can still do is call operators: any registered one,
including ``aten::save`` (writes a file), ``aten::from_file`` (reads one), TorchBind classes
(``torch.classes.*``: C++ objects such as distributed stores that open sockets), custom
operators of loaded libraries, and ``prim::fork``. A class's ``__setstate__`` runs while
the file loads.

:func:`read_torchscript_module` therefore checks, before loading, that every member is one
``torch.jit.save`` writes, that each pickle names only the globals TorchScript's unpickler
knows (and no TorchBind class), and that the code defines no ``__setstate__`` and names no
TorchBind class or operator namespace besides aten and prim; after loading, that the
forward's inlined graph calls only aten / prim operators that touch no file, without forks
or calls left to resolve at run time.
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfError
from hnf_cli.interop.untrusted import (
    TRUST_FLAG,
    UnsafeFileError,
    archive_members,
    check_operator,
    check_pickle_globals,
    is_tensor_global,
)
from hnf_cli.io.limits import check_torch_archive

__all__ = ["read_torchscript_module", "check_script_graph"]

FIX = "script or trace a module of plain tensor operations and save it with torch.jit.save"
MEMBERS = re.compile(r"(data\.pkl|constants\.pkl|version|byteorder|\.data/version|\.data/serialization_id"
                     r"|data/\d+|constants/\d+|code/[A-Za-z0-9_./]+\.py(\.debug_pkl)?|extra/[^/]+)\Z")
SCRIPT_GLOBALS = frozenset({
    "builtins set", "torch.jit._pickle build_intlist",
    "torch.jit._pickle build_tensorlist", "torch.jit._pickle build_doublelist", "torch.jit._pickle build_boollist",
    "torch.jit._pickle build_tensor_from_id", "torch.jit._pickle restore_type_tag", "torch device"})
CLASS_GLOBAL = re.compile(r"__torch__(\.[A-Za-z0-9_]+)* [A-Za-z_][A-Za-z0-9_]*\Z")
TORCHBIND = re.compile(r"torch\.classes\b|__torch__\.torch\.classes")
CODE_NAMESPACES = re.compile(r"\bops\.([A-Za-z_][A-Za-z0-9_]*)\.")
DENIED_PRIMS = frozenset({"PythonOp", "CallFunction", "CallMethod", "fork", "awaitable", "awaitable_nowait",
                          "rpc_async", "rpc_sync", "rpc_remote"})


def read_torchscript_module(path: Path, budget_bytes: int, *, trust_code: bool = False) -> torch.jit.ScriptModule:
    """The module of a TorchScript file, audited as the module doc says (unless ``trust_code``)."""
    what = f"TorchScript file {path}"
    if not trust_code:
        check_torch_archive(path, budget_bytes, "TorchScript file", FIX, may_compress=_is_code)
        _check_archive(path, what)
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - damaged or from another torch: one line
        reason = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise HnfError(f"cannot load {what} ({type(exc).__name__}: {reason}); re-save it with torch.jit.save") \
            from None
    if not trust_code:
        check_script_graph(module, what)
    return module


def _is_code(member: str) -> bool:
    """torch.jit.save deflates its code and debug members."""
    return "/code/" in member and member.endswith((".py", ".debug_pkl"))


def _check_archive(path: Path, what: str) -> None:
    root, members = archive_members(path, what, FIX)
    with zipfile.ZipFile(path) as archive:
        for member in members:
            name = member.filename[len(root) + 1:]
            if not MEMBERS.match(name):
                raise UnsafeFileError(f"{what} holds {name}, which torch.jit.save does not write, so it was not "
                                      f"loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
            if name.endswith("pkl"):
                check_pickle_globals(archive.read(member), f"{what}: {name}", _script_global, FIX)
            elif name.endswith(".py"):
                _check_code(archive.read(member).decode("utf-8", "replace"), f"{what}: {name}")


def _script_global(name: str) -> bool:
    """Globals TorchScript's unpickler builds: tensors, its list helpers, the archive's classes."""
    if TORCHBIND.search(name):
        return False
    return is_tensor_global(name) or name in SCRIPT_GLOBALS or bool(CLASS_GLOBAL.match(name))


LOAD_TIME_NAMES = re.compile(r"__setstate__|__forward_hooks__|__forward_pre_hooks__")
"""Code that runs while the file loads (``__setstate__``) or beside forward (hooks), unseen by
the forward's graph."""
FILE_CALLS = re.compile(r"\btorch\s*\.\s*save\b|\bfrom_file\b|\bops\s*\.\s*aten\s*\.\s*save\b")


def _check_code(code: str, what: str) -> None:
    code = code.replace("\\\n", " ").replace("\\\r\n", " ")  # line continuations: def \ NEWLINE __setstate__
    if LOAD_TIME_NAMES.search(code):
        name = LOAD_TIME_NAMES.search(code).group(0)
        raise UnsafeFileError(f"{what} defines {name}, code that runs while the file loads or around forward "
                              f"without being part of it, so it was not loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
    if FILE_CALLS.search(code):
        raise UnsafeFileError(f"{what} calls {FILE_CALLS.search(code).group(0)}, which reads or writes files, so it "
                              f"was not loaded; a field has no use for it ({TRUST_FLAG} loads it anyway)")
    if TORCHBIND.search(code):
        raise UnsafeFileError(f"{what} uses a TorchBind class (torch.classes: compiled C++ objects), so it was not "
                              f"loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
    for namespace in CODE_NAMESPACES.findall(code):
        check_operator(namespace, "?", [], what, namespaces=("aten", "prim"))


def check_script_graph(module: Any, what: str) -> None:
    """Refuse a forward whose inlined graph calls anything but aten / prim operators that
    touch no file, forks, or calls methods and functions it could not inline."""
    graph = getattr(module, "inlined_graph", None)
    if graph is None:
        raise HnfError(f"{what} has no forward method; {FIX}")
    for sub in module.modules():
        hooks = [*sub._c._get_forward_pre_hooks(), *sub._c._get_forward_hooks()] if hasattr(sub, "_c") else []
        if hooks:
            raise UnsafeFileError(f"{what} has forward hooks (code that runs around forward, outside its graph), so "
                                  f"it was not loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
    _check_block_nodes(graph.nodes(), what)


def _check_block_nodes(nodes: Any, what: str) -> None:
    for node in nodes:
        namespace, _, name = node.kind().partition("::")
        if namespace == "prim" and name in DENIED_PRIMS:
            raise UnsafeFileError(f"{what} calls prim::{name} in its forward (code hnf cannot check), so it was not "
                                  f"loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
        strings = re.findall(r"str\?? (\w+)", node.schema()) if namespace == "aten" else []
        check_operator(namespace, name, strings, what, namespaces=("aten", "prim"))
        for value in node.outputs():
            if TORCHBIND.search(str(value.type())):
                raise UnsafeFileError(f"{what} builds a TorchBind object ({value.type()}), so it was not loaded; "
                                      f"{FIX} ({TRUST_FLAG} loads it anyway)")
        for block in node.blocks():
            _check_block_nodes(block.nodes(), what)
        for attribute in node.attributeNames():
            if node.kindOf(attribute) == "g":
                _check_block_nodes(node.g(attribute).nodes(), what)
