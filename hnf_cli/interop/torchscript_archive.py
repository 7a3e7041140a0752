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

Traced files (``torch.jit.trace``, which stores its example inputs by default in torch 2.13:
``_store_inputs=True``) also hold ``traced_inputs.pkl`` (``{method name: [example inputs]}``: tensors, lists and
dicts of them) and one ``traced_inputs/N`` record per input tensor, written empty
(``skip_tensor_data`` in torch's ``export_module.cpp``: only shapes are kept). ``torch.jit.load``
reads them only with ``_restore_shapes=True`` (``import.cpp``), which hnf never passes, and
with it would read each empty record as a whole storage (past its buffer). hnf skips them
at load but audits them anyway, as strictly as ``data.pkl``, so that a torch that reads them
by default cannot be handed code or a storage larger than its record: the pickle may name
tensors and TorchScript's type tags only (no class: an example input is never an object),
every record it declares must exist, be empty or hold its whole storage, and every record
must be declared.
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfError, exception_reason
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
                     r"|data/\d+|constants/\d+|code/[A-Za-z0-9_./]+\.py(\.debug_pkl)?|extra/[^/]+"
                     r"|traced_inputs\.pkl|traced_inputs/\d+)\Z")
SCRIPT_GLOBALS = frozenset({
    "builtins set", "torch.jit._pickle build_intlist",
    "torch.jit._pickle build_tensorlist", "torch.jit._pickle build_doublelist", "torch.jit._pickle build_boollist",
    "torch.jit._pickle build_tensor_from_id", "torch.jit._pickle restore_type_tag", "torch device"})
CLASS_GLOBAL = re.compile(r"__torch__(\.[A-Za-z0-9_]+)* [A-Za-z_][A-Za-z0-9_]*\Z")
TORCHBIND = re.compile(r"torch\.classes\b|__torch__\.torch\.classes")
CODE_NAMESPACES = re.compile(r"\bops\.([A-Za-z_][A-Za-z0-9_]*)\.")
DENIED_PRIMS = frozenset({"PythonOp", "CallFunction", "CallMethod", "fork", "awaitable", "awaitable_nowait",
                          "rpc_async", "rpc_sync", "rpc_remote", "Enter", "Exit", "CreateObject"})


def read_torchscript_module(path: Path, budget_bytes: int, *, trust_code: bool = False) -> torch.jit.ScriptModule:
    """The module of a TorchScript file, audited as the module doc says (unless ``trust_code``)."""
    what = f"TorchScript file {path}"
    if not trust_code:
        check_torch_archive(path, budget_bytes, "TorchScript file", FIX, may_compress=_is_code)
        _check_archive(path, what)
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - damaged or from another torch: one line
        reason = exception_reason(exc)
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
    names = {member.filename: member.filename[len(root) + 1:] for member in members}
    for name in names.values():  # every name first: a record is judged by its name before its content
        if not MEMBERS.match(name):
            raise UnsafeFileError(f"{what} holds {name}, which torch.jit.save does not write, so it was not "
                                  f"loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
    sizes = {names[m.filename]: m.file_size for m in members}
    traced: set[str] = set()
    with zipfile.ZipFile(path) as archive:
        for member in members:
            name = names[member.filename]
            if name == TRACED_INPUTS:
                data = archive.read(member)
                check_pickle_globals(data, f"{what}: {name}", _traced_input_global, FIX)
                traced = _check_storages(data, "traced_inputs", sizes, f"{what}: {name}", empty_records=True)
            elif name.endswith("pkl"):
                data = archive.read(member)
                check_pickle_globals(data, f"{what}: {name}", _script_global, FIX)
                if name in ("data.pkl", "constants.pkl"):
                    _check_storages(data, name.removesuffix(".pkl"), sizes, f"{what}: {name}")
            elif name.endswith(".py"):
                _check_code(archive.read(member).decode("utf-8", "replace"), f"{what}: {name}")
    _check_traced_records(sizes, traced, what)


TRACED_INPUTS = "traced_inputs.pkl"
"""The example inputs ``torch.jit.trace`` stores (see the module doc: audited, never loaded)."""


def _check_traced_records(sizes: dict[str, int], declared: set[str], what: str) -> None:
    """Every ``traced_inputs/N`` record is one ``traced_inputs.pkl`` declares, as torch writes them."""
    for record in sorted(sizes):
        if record.startswith("traced_inputs/") and record not in declared:
            raise UnsafeFileError(f"{what} holds {record}, which no traced_inputs.pkl in it declares "
                                  f"(torch.jit.save writes one record per traced input), so it was not loaded; {FIX}")


STORAGE_BYTES = {"Float": 4, "Double": 8, "Half": 2, "BFloat16": 2, "Long": 8, "Int": 4, "Short": 2, "Char": 1,
                 "Byte": 1, "Bool": 1, "ComplexFloat": 8, "ComplexDouble": 16}


def _check_storages(data: bytes, folder: str, sizes: dict[str, int], what: str,
                    empty_records: bool = False) -> set[str]:
    """The records of the storages a pickle declares, each checked to fit in its record:
    TorchScript's C++ unpickler sizes a storage from the pickle, so a larger count reads and
    writes past the record's buffer. ``empty_records``: a record may also be empty (torch
    writes traced inputs without their data; nothing reads them, see the module doc)."""
    records: set[str] = set()
    for key, kind, numel in pickle_storages(data, what):
        record = f"{folder}/{key}"
        records.add(record)
        itemsize = STORAGE_BYTES.get(kind.removeprefix("torch ").removesuffix("Storage"))
        if itemsize is None or record not in sizes:
            raise UnsafeFileError(f"{what} declares a {kind} storage {key!r} that the archive does not hold as a "
                                  f"plain record; {FIX}")
        if empty_records and sizes[record] == 0 and isinstance(numel, int) and numel >= 0:
            continue
        if not isinstance(numel, int) or numel < 0 or numel * itemsize > sizes[record]:
            raise UnsafeFileError(f"{what} declares {numel} elements for {record}, which holds {sizes[record]} bytes "
                                  f"(loading it would read and write past the data); the file is damaged or crafted")
    return records


def pickle_storages(data: bytes, what: str) -> list[tuple[str, str, Any]]:
    """(key, storage type, element count) of every ``('storage', type, key, location, numel)``
    persistent id of a TorchScript pickle, read by an unpickler whose globals are inert stubs
    (nothing the pickle names is imported or called)."""
    import io
    import pickle

    class Stub:
        """What every global of the pickle becomes: a class that records nothing and runs nothing."""

        qualified = ""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            pass

        def __setstate__(self, state: Any) -> None:
            pass

    found: list[tuple[str, str, Any]] = []

    class Reader(pickle.Unpickler):
        def find_class(self, module: str, name: str) -> Any:
            return type("Stub", (Stub,), {"qualified": f"{module} {name}"})

        def persistent_load(self, pid: Any) -> Any:
            if isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage":
                found.append((str(pid[2]), str(getattr(pid[1], "qualified", pid[1])), pid[4]))
            return Stub()

    try:
        Reader(io.BytesIO(data)).load()
    except UnsafeFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged pickle: one line
        raise HnfError(f"{what} is not a whole pickle ({type(exc).__name__}); the file is damaged") from None
    return found



def _traced_input_global(name: str) -> bool:
    """Globals of ``traced_inputs.pkl``: tensors and TorchScript's type tags and list helpers;
    never a class (an example input is a tensor, or a list, tuple or dict of them)."""
    return _script_global(name) and not CLASS_GLOBAL.match(name)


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
    """Refuse code that runs at load or beside forward, names file calls, TorchBind classes or
    foreign operator namespaces, or that TorchScript's C++ parser cannot take safely (it
    recurses once per nesting level: Python's parser, which stops at 200, checks it first).
    The text checks give clear messages early; the loaded graphs are what is relied on."""
    import ast

    try:
        ast.parse(code)
    except (SyntaxError, RecursionError, MemoryError, ValueError) as exc:
        raise UnsafeFileError(f"{what} is not code TorchScript writes ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0][:80] if str(exc) else ''}); {FIX}") from None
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


MAX_LOOP_TRIPS = 10**5
"""Largest constant trip count of a loop in a field's methods (a loop without one is refused)."""
CLASS_NAME = re.compile(r"__torch__(?:\.[A-Za-z0-9_]+)+")


def check_script_graph(module: Any, what: str) -> None:
    """Refuse a module whose methods (every method of every submodule, inlined) call anything
    but aten / prim operators that touch no file, or build TorchScript class objects (whose
    methods run outside the graphs: ``__enter__`` / ``__exit__`` of a ``with``), enter
    context managers, cast objects unchecked, fork, call what they cannot inline, loop
    without a constant bound, or run hooks."""
    if getattr(module, "inlined_graph", None) is None:
        raise HnfError(f"{what} has no forward method; {FIX}")
    modules = {sub._c._type().qualified_name() for sub in module.modules() if hasattr(sub, "_c")}
    for sub in module.modules():
        if not hasattr(sub, "_c"):
            continue
        if [*sub._c._get_forward_pre_hooks(), *sub._c._get_forward_hooks()]:
            raise UnsafeFileError(f"{what} has forward hooks (code that runs around forward, outside its graph), so "
                                  f"it was not loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
        for name in sub._c._method_names():
            graph = sub._c._get_method(name).inlined_graph
            _check_block_nodes(graph.nodes(), f"{what} ({name})", modules)


def _check_block_nodes(nodes: Any, what: str, modules: set[str]) -> None:
    for node in nodes:
        namespace, _, name = node.kind().partition("::")
        if namespace == "prim" and name in DENIED_PRIMS:
            raise UnsafeFileError(f"{what} calls prim::{name} (code hnf cannot check), so it was not "
                                  f"loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
        strings = re.findall(r"str\?? (\w+)", node.schema()) if namespace == "aten" else []
        check_operator(namespace, name, strings, what, namespaces=("aten", "prim"))
        for value in [*node.inputs(), *node.outputs()]:
            text = str(value.type())
            if TORCHBIND.search(text):
                raise UnsafeFileError(f"{what} builds a TorchBind object ({text}), so it was not loaded; "
                                      f"{FIX} ({TRUST_FLAG} loads it anyway)")
            classes = set(CLASS_NAME.findall(text)) - modules
            if classes:
                raise UnsafeFileError(f"{what} uses the TorchScript class {sorted(classes)[0]} (its methods run "
                                      f"outside the graphs hnf checks), so it was not loaded; {FIX} ({TRUST_FLAG} "
                                      "loads it anyway)")
        if namespace == "prim" and name == "unchecked_cast" and CLASS_NAME.search(str(node.output().type())):
            raise UnsafeFileError(f"{what} casts an object unchecked, which can read outside it, so it was not "
                                  f"loaded; {FIX}")
        if namespace == "prim" and name == "Loop":
            trips = node.inputsAt(0).node()
            bound = trips.i("value") if trips.kind() == "prim::Constant" and trips.hasAttribute("value") else None
            if not isinstance(bound, int) or bound > MAX_LOOP_TRIPS:
                raise UnsafeFileError(f"{what} has a loop without a constant bound of at most {MAX_LOOP_TRIPS} "
                                      f"trips (it could run for ever), so it was not loaded; {FIX} ({TRUST_FLAG} "
                                      "loads it anyway)")
        for block in node.blocks():
            _check_block_nodes(block.nodes(), what, modules)
        for attribute in node.attributeNames():
            if node.kindOf(attribute) == "g":
                _check_block_nodes(node.g(attribute).nodes(), what, modules)
