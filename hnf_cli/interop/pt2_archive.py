"""``torch.export`` archives (``.pt2``) read without running anything from the file.

``torch.export.load`` (torch 2.13) trusts its file: weights and constants marked
``use_pickle`` are read with ``torch.load(weights_only=False)``, object constants with
``pickle.loads``, example inputs fall back to ``weights_only=False``, AOTInductor members are
``dlopen``-ed, symbolic shapes are parsed by ``sympy.sympify`` (which calls ``eval``), the
program's ``guards_code`` strings are ``exec``-ed when the module first runs, and names and
stack traces are pasted into the Python source torch.fx generates and ``exec``-s. Each of
these ran a shell command from a crafted archive (``tests/test_untrusted_programs.py``).

:func:`read_pt2_program` therefore reads the archive itself:

1. every member must be one ``torch.export.save`` writes for a plain field (the program JSON,
   its weight and constant configs, raw tensor records, version files; example inputs and
   ``extra/`` files are never read): pickled payloads, AOTInductor code and unknown members
   are refused by name;
2. the program JSON is parsed with bounded depth; debug metadata and guard code are dropped;
   every name must be a plain identifier path, every shape expression a sympy expression of
   an allowed form (checked on its syntax tree, before sympy sees it), every operator a
   built-in aten / prims operator that touches no file;
3. weights and constants are rebuilt from the raw bytes of their records (bounds checked),
   and only then handed, with the checked program, to torch's deserializer.

``trust_code=True`` (``--trust-file-code``) skips all this and calls ``torch.export.load``.
"""

from __future__ import annotations

import ast
import io
import keyword
import math
import re
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfError
from hnf_cli.interop.untrusted import (
    TOKEN,
    TRUST_FLAG,
    UnsafeFileError,
    archive_members,
    check_name,
    check_operator,
    check_pickle_globals,
    is_tensor_global,
)
from hnf_cli.io.limits import check_torch_archive
from hnf_cli.io.safe_json import parse_json

__all__ = ["read_pt2_program", "check_shape_expression"]

FIX = "re-export the field with torch.export.save (plain tensors, no compiled code)"
MAX_PROGRAM_DEPTH = 128
FIXED_MEMBERS = frozenset({"archive_format", "archive_version", "byteorder", ".data/version",
                           ".data/serialization_id", "models/model.json", "data/weights/model_weights_config.json",
                           "data/constants/model_constants_config.json", "data/sample_inputs/model.pt"})
RECORD_MEMBERS = re.compile(r"(data/weights/weight_|data/constants/tensor_)\d+\Z")
IGNORED_MEMBERS = re.compile(r"extra/[^/]+\Z")  # torch.export.save(extra_files=...): text, never read
IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
SYMBOL_NAME = re.compile(r"[a-z]+[0-9]{1,6}\Z")  # torch's shape symbols: s0, s77, u3, zuf0, ...
SHAPE_SYMBOL = SYMBOL_NAME  # (torch counts up to an unbacked symbol's number: six digits at most)
SAFE_TEXT = re.compile(r"[A-Za-z0-9_ ,.\->]*\Z")  # operator strings: tanh, mean, einsum's ij,jk->ik, ...

GUARD = re.compile(r"L(\['[A-Za-z_][A-Za-z0-9_]*'\]|\[\d+\])+\.(size|stride)\(\)\[\d+\] "
                   r"(==|!=|<=|>=|<|>) -?\d+\Z")
"""The size checks torch.export writes as ``guards_code`` (``L['x'].size()[1] == 3``)."""
NAME_KEYS = frozenset({"parameter_name", "buffer_name", "tensor_constant_name", "custom_obj_name"})
IDENTIFIER_KEYS = frozenset({"name", "as_name", "forward_arg_names"})
TEXT_KEYS = frozenset({"as_string", "as_strings"})
REFUSED_KEYS = {"as_custom_obj": "a custom (TorchBind) object", "as_graph": "a subgraph of a higher-order operator",
                "as_opaque_obj": "an opaque Python object"}

# the sympy forms torch.export writes (sympy.srepr of shape expressions); nothing that parses text or imports
SYMPY_CALLS = frozenset({
    "Symbol", "Integer", "Rational", "Float", "Add", "Mul", "Pow", "Max", "Min", "Mod", "Abs", "floor", "ceiling",
    "Eq", "Ne", "Lt", "Le", "Gt", "Ge", "StrictLessThan", "StrictGreaterThan", "LessThan", "GreaterThan",
    "Equality", "Unequality", "And", "Or", "Not", "Piecewise", "ExprCondPair", "IntInfinity", "NegativeIntInfinity",
    "FloorDiv", "ModularIndexing", "Where", "PythonMod", "CleanDiv", "CeilToInt", "FloorToInt", "CeilDiv", "LShift",
    "RShift", "PowByNatural", "FloatPow", "FloatTrueDiv", "IntTrueDiv", "IsNonOverlappingAndDenseIndicator",
    "TruncToFloat", "TruncToInt", "RoundToInt", "RoundDecimal", "ToFloat", "Identity"})
SYMPY_NAMES = frozenset({"oo", "zoo", "nan", "int_oo", "true", "false", "S"})
SYMPY_KEYWORDS = frozenset({"integer", "positive", "nonnegative", "negative", "nonpositive", "real", "finite",
                            "zero", "nonzero", "commutative", "evaluate", "precision", "extended_real"})
POWER_CALLS = frozenset({"Pow", "PowByNatural", "FloatPow"})
MAX_EXPRESSION_CHARS = 4096
MAX_EXPRESSION_NODES = 256
MAX_CALL_ARGUMENTS = 8
MAX_PRECISION = 128
MAX_LITERAL = 2**63
DECIMAL = re.compile(r"-?\d{1,20}(\.\d{1,20})?(e-?\d{1,3})?\Z")


def read_pt2_program(path: Path, budget_bytes: int, *, trust_code: bool = False) -> torch.nn.Module:
    """The module of a ``torch.export.save`` archive, read as the module doc says.

    Raises :class:`~hnf_cli.interop.untrusted.UnsafeFileError` for a member, name, expression
    or operator hnf does not load, :class:`HnfError` for a damaged archive.
    """
    what = f"torch.export program {path}"
    if trust_code:
        try:
            return torch.export.load(str(path)).module()
        except Exception as exc:  # noqa: BLE001 - a damaged or foreign archive: one line
            raise HnfError(f"cannot load {what} ({type(exc).__name__}: {_first_line(exc)}); {FIX}") from None
    check_torch_archive(path, budget_bytes, "torch.export program", FIX)
    root, members = archive_members(path, what, FIX)
    names = {m.filename[len(root) + 1:] for m in members}
    for name in sorted(names):
        _check_member(name, what)
    with zipfile.ZipFile(path) as archive:
        def read(name: str) -> bytes:
            if name not in names:
                raise HnfError(f"{what} has no {name}; it was not written by torch.export.save ({FIX})")
            return archive.read(f"{root}/{name}")

        _check_versions(read, what)
        if "data/sample_inputs/model.pt" in names:  # never loaded, but refused if it is not plain tensors
            _check_tensor_pickle(read("data/sample_inputs/model.pt"), f"{what}: data/sample_inputs/model.pt")
        program = parse_json(read("models/model.json"), f"{what}: models/model.json", max_depth=MAX_PROGRAM_DEPTH,
                             allow_nonfinite=True, fix=FIX)
        program = checked_program(program, what)
        weights = _payload(read, "data/weights/", "model_weights_config.json", what, "weight")
        constants = _payload(read, "data/constants/", "model_constants_config.json", what, "constant")
    check_program_sizes(program, budget_bytes, what)
    return _deserialize(program, weights, constants, what)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:160] if text else ""


def _check_member(name: str, what: str) -> None:
    if name in FIXED_MEMBERS or RECORD_MEMBERS.match(name) or IGNORED_MEMBERS.match(name):
        return
    lowered = name.lower()
    if name.startswith("data/aotinductor/") or lowered.endswith((".so", ".cpp", ".dll", ".dylib", ".o", ".cubin")):
        problem = "compiled code (AOTInductor), which loading would run"
    elif re.match(r"data/constants/(custom_obj_|opaque_obj_)", name):
        problem = "a pickled Python object constant, which loading would unpickle (and could run code)"
    elif name in ("data/weights/model.pt", "data/constants/model.pt") or lowered.endswith(".pkl"):
        problem = "pickled weights, which loading would unpickle (and could run code)"
    elif name.startswith(("serialized_", "data/executorch/", "data/mtia", "xl_model_weights/")):
        problem = "a part of an older or special torch.export format hnf does not read"
    else:
        problem = "a member torch.export.save does not write for a field"
    raise UnsafeFileError(f"{what} holds {name}: {problem}, so it was not loaded; {FIX} "
                          f"({TRUST_FLAG} loads it anyway and runs its code)")


def check_program_sizes(program: dict[str, Any], budget_bytes: int, what: str) -> None:
    """The tensors the graph declares fit the memory budget together at a batch of one point
    (torch's shape symbols counted as 1; hnf's chunks scale it): four ``aten.ones([2**31])``
    or a size of ``s0 * 2**40`` are refused before anything runs."""
    from torch._export.serde.serialize import deserialize_scalar_type

    values = program["graph_module"].get("graph", {}).get("tensor_values") or {}
    total = 0
    for name, meta in values.items():
        sizes = meta.get("sizes") if isinstance(meta, dict) else None
        if not isinstance(sizes, list):
            continue
        numel = 1
        for size in sizes:
            numel *= _size_at_one(size, what)
        try:
            itemsize = torch.empty((), dtype=deserialize_scalar_type(meta.get("dtype"))).element_size()
        except Exception:  # noqa: BLE001 - an unknown dtype: the deserializer will say so
            itemsize = 8
        total += numel * itemsize
        if total > budget_bytes:
            raise UnsafeFileError(f"{what}: its graph's tensors (up to {name}: {numel:,} elements) need "
                                  f"{total / 2**20:,.0f} MiB per point, over the memory budget of "
                                  f"{budget_bytes / 2**20:,.0f} MiB; {FIX}")


def _size_at_one(size: Any, what: str) -> int:
    """A serialized size (``as_int`` or a checked ``as_expr``) with every shape symbol at 1."""
    if isinstance(size, dict) and isinstance(size.get("as_int"), int):
        return max(size["as_int"], 0)
    expression = (size.get("as_expr") or {}).get("expr_str") if isinstance(size, dict) else None
    if not isinstance(expression, str):
        return 1
    return max(int(_evaluate_at_one(ast.parse(expression, mode="eval").body)), 0)


def _evaluate_at_one(node: ast.AST) -> float:
    """The value of a checked shape expression with its symbols at 1 (unknown functions: the
    largest argument, a bound for sizes)."""
    if isinstance(node, ast.Constant):
        return float(node.value) if isinstance(node.value, (int, float)) and not isinstance(node.value, bool) else 1.0
    if isinstance(node, ast.UnaryOp):
        return -_evaluate_at_one(node.operand)
    if isinstance(node, ast.Name):
        return float(MAX_LITERAL) if node.id in ("oo", "int_oo", "zoo") else 1.0
    if not isinstance(node, ast.Call):
        return 1.0
    name = node.func.id
    if name == "Symbol":
        return 1.0
    args = [_evaluate_at_one(a) for a in node.args if not (isinstance(a, ast.Constant) and isinstance(a.value, str))]
    if name in ("Integer", "Float", "Rational") and args:
        return args[0] / (args[1] if len(args) > 1 and args[1] else 1.0)
    if name == "Add":
        return sum(args)
    if name == "Mul":
        return math.prod(args)
    if name in ("FloorDiv", "CleanDiv", "IntTrueDiv", "FloatTrueDiv") and len(args) == 2 and args[1]:
        return args[0] / args[1]
    if name == "CeilDiv" and len(args) == 2 and args[1]:
        return -(-args[0] // args[1])
    if name in POWER_CALLS:
        return 1.0  # a symbol's power (the only power the check admits)
    return max(args, default=1.0)


def _check_tensor_pickle(data: bytes, what: str) -> None:
    """A ``torch.save`` archive inside the archive holds only tensors (its pickles read, not run)."""
    if not data:
        return
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as inner:
            for member in inner.infolist():
                if member.compress_type != zipfile.ZIP_STORED:
                    raise HnfError(f"{what} has a compressed member ({member.filename}); {FIX}")
                if member.filename.endswith(".pkl"):
                    check_pickle_globals(inner.read(member), what, is_tensor_global, FIX)
    except zipfile.BadZipFile:
        check_pickle_globals(data, what, is_tensor_global, FIX)  # a bare pickle (older torch.save)


def _check_versions(read: Callable[[str], bytes], what: str) -> None:
    expected = {"archive_format": "pt2", "byteorder": "little"}
    try:
        from torch.export.pt2_archive.constants import ARCHIVE_VERSION_VALUE

        expected["archive_version"] = ARCHIVE_VERSION_VALUE
    except ImportError:
        pass
    for name, value in expected.items():
        found = read(name).decode("utf-8", "replace").strip()
        if found != value:
            raise HnfError(f"{what}: {name} is {found[:20]!r}, this torch reads {value!r}; {FIX} with this torch")


def checked_program(program: Any, what: str) -> dict[str, Any]:
    """The program JSON with debug metadata and guard code dropped, every string checked.

    Raises :class:`UnsafeFileError` naming the first string that is not what
    ``torch.export.save`` writes for a field (see the module doc).
    """
    if not isinstance(program, dict) or not isinstance(program.get("graph_module"), dict):
        raise HnfError(f"{what}: models/model.json is not a torch.export program (no graph_module); {FIX}")
    checked = _walk(program, None, what)
    ranges = checked.get("range_constraints")
    if not isinstance(ranges, dict) or not all(SHAPE_SYMBOL.match(k) for k in ranges):
        raise UnsafeFileError(f"{what}: its range constraints name symbols other than torch's (s0, u3, ...); {FIX}")
    for entry in checked["graph_module"].get("module_call_graph") or []:
        signature = entry.get("signature") if isinstance(entry, dict) else None
        names = signature.get("forward_arg_names") if isinstance(signature, dict) else ["x"]
        if not names or len(set(names)) != len(names) or any(keyword.iskeyword(n) or keyword.issoftkeyword(n)
                                                             or n == "self" for n in names):
            raise UnsafeFileError(f"{what}: its forward's argument names {names!r:.60} are missing, repeated or "
                                  f"Python keywords (hnf needs a forward taking the points); {FIX}")
    guards = checked.get("guards_code") or []
    if not isinstance(guards, list) or not all(isinstance(g, str) and GUARD.match(g) for g in guards):
        shown = str(guards[0] if isinstance(guards, list) and guards else guards)[:60]
        raise UnsafeFileError(f"{what}: its guard code {shown!r} is not a plain size check (torch would run it as "
                              f"Python), so it was not loaded; {FIX} ({TRUST_FLAG} loads it anyway and runs it)")
    # checked, and dropped all the same: torch exec()s guard code; hnf checks its input itself
    checked["guards_code"] = []
    return checked


def _walk(value: Any, key: str | None, what: str) -> Any:
    if isinstance(value, dict):
        if key == "metadata":  # stack traces, module paths, annotations: debug text torch.fx pastes into code
            return {}
        out = {}
        for k, v in value.items():
            if k in REFUSED_KEYS:
                raise UnsafeFileError(f"{what} passes {REFUSED_KEYS[k]} to an operator, which hnf does not load; "
                                      f"{FIX} ({TRUST_FLAG} loads it anyway)")
            if not TOKEN.match(k):
                raise UnsafeFileError(f"{what}: the key {k[:60]!r} of its program is not a plain name; {FIX}")
            out[k] = _walk(v, k, what)
        return out
    if isinstance(value, list):
        return [_walk(v, key, what) for v in value]
    if isinstance(value, str):
        _check_string(value, key, what)
    return value


def _check_string(value: str, key: str | None, what: str) -> None:
    if key == "guards_code":
        return  # checked against GUARD, then dropped, by checked_program
    if key == "expr_str":
        check_shape_expression(value, what)
    elif key in ("in_spec", "out_spec"):
        _check_treespec(value, what)
    elif key in ("target", "as_operator"):
        _check_target(value, what)
    elif key in TEXT_KEYS:
        if not SAFE_TEXT.match(value):
            raise UnsafeFileError(f"{what} passes the string {value[:60]!r} to an operator; operators of a field take "
                                  f"names and equations (letters, digits, ',', '.', '->'), so it was not loaded; {FIX}")
    elif key in NAME_KEYS:
        check_name(value, what, key.replace("_", " "))
    elif key in IDENTIFIER_KEYS:
        if not IDENTIFIER.match(value):
            raise UnsafeFileError(f"{what}: the name {value[:60]!r} is not an identifier; {FIX}")
    elif key == "fqn":
        if value:
            check_name(value, what, "module path")
    elif not TOKEN.match(value):
        raise UnsafeFileError(f"{what}: its program holds the string {value[:60]!r} under {key!r}, which "
                              f"torch.export.save does not write for a field; {FIX}")


def check_shape_expression(text: str, what: str = "program") -> None:
    """Refuse a shape expression that is not one of the sympy forms torch.export writes.

    sympy parses these strings with ``eval``; this checks the Python syntax tree first:
    calls of sympy constructors and torch's integer functions by name, with at most
    :data:`MAX_CALL_ARGUMENTS` arguments, symbols by name, integer literals below 2^63, a
    decimal string for ``Float`` and a symbol name for ``Symbol`` (sympy computes with
    whatever a string says: ``Rational('1e999999999')`` never finishes), a precision of at most
    :data:`MAX_PRECISION` bits; at most :data:`MAX_EXPRESSION_NODES` nodes. No operators,
    attributes, subscripts or lambdas.

    >>> check_shape_expression("Mul(Integer(2), Symbol('s77', positive=True, integer=True))")
    >>> check_shape_expression("__import__('os').system('id')")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    hnf_cli.interop.untrusted.UnsafeFileError: program: the shape expression ... is not a plain sympy expression ...
    """
    def refuse() -> None:
        raise UnsafeFileError(f"{what}: the shape expression {text[:60]!r} is not a plain sympy expression (sympy "
                              f"would evaluate it as Python code), so it was not loaded; {FIX}")

    if len(text) > MAX_EXPRESSION_CHARS:
        refuse()
    try:
        tree = ast.parse(text, mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError):
        refuse()
    nodes = list(ast.walk(tree))
    if len(nodes) > MAX_EXPRESSION_NODES:
        refuse()
    for node in nodes:
        if isinstance(node, ast.Call):
            name = node.func.id if isinstance(node.func, ast.Name) else None
            if name not in SYMPY_CALLS or len(node.args) + len(node.keywords) > MAX_CALL_ARGUMENTS:
                refuse()
            if any(k.arg not in SYMPY_KEYWORDS for k in node.keywords):
                refuse()
            if name in POWER_CALLS and not _symbol_power(node):
                refuse()
            strings = [a for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            if name == "Symbol":
                if not (node.args and node.args[0] in strings and SYMBOL_NAME.match(node.args[0].value)):
                    refuse()
            elif name == "Float":
                if strings and not (node.args[0] in strings and DECIMAL.match(node.args[0].value)):
                    refuse()
            elif strings:
                refuse()
        elif isinstance(node, ast.Name):
            known = node.id in SYMPY_CALLS or node.id in SYMPY_NAMES or SYMBOL_NAME.match(node.id)
            if not known or not isinstance(node.ctx, ast.Load):
                refuse()
        elif isinstance(node, ast.keyword):
            value = node.value.value if isinstance(node.value, ast.Constant) else None
            if not isinstance(value, (bool, int)) or (node.arg == "precision" and not
                                                      (isinstance(value, int) and 1 <= value <= MAX_PRECISION)):
                refuse()
        elif isinstance(node, ast.Constant):
            value = node.value
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                if abs(value) >= MAX_LITERAL:
                    refuse()
            elif not isinstance(value, (bool, str)) and value is not None:
                refuse()
        elif isinstance(node, ast.UnaryOp):
            if not (isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant)
                    and isinstance(node.operand.value, int) and not isinstance(node.operand.value, bool)):
                refuse()
        elif not isinstance(node, (ast.Expression, ast.Load, ast.USub)):
            refuse()


def _symbol_power(call: ast.Call) -> bool:
    """A power of a symbol by an integer literal of at most 64 (sympy evaluates powers of numbers
    eagerly: nested powers of an integer would never finish)."""
    if len(call.args) != 2:
        return False
    base, exponent = call.args
    if not (isinstance(base, ast.Call) and getattr(base.func, "id", None) == "Symbol"):
        return False
    if isinstance(exponent, ast.Call) and getattr(exponent.func, "id", None) == "Integer" and exponent.args:
        exponent = exponent.args[0]
    if isinstance(exponent, ast.UnaryOp):
        exponent = exponent.operand
    return isinstance(exponent, ast.Constant) and isinstance(exponent.value, int) and abs(exponent.value) <= 64


TREESPEC_TYPES = frozenset({None, "builtins.tuple", "builtins.list", "builtins.dict", "collections.OrderedDict"})
"""Containers a field's input or output spec may hold (anything else is a registered class or an enum,
which torch's treespec reader imports by name)."""


def _check_treespec(text: str, what: str) -> None:
    """A pytree spec: ``[version, node]`` of tuples, lists and dicts whose keys are identifiers.

    torch's reader imports the module an ``__enum__`` object names and follows its attribute
    path, and torch.fx writes dictionary keys into the forward's source: both are refused.
    """
    def refuse(detail: str) -> None:
        raise UnsafeFileError(f"{what}: its input or output spec {detail}, which a field's plain tensor inputs "
                              f"never need, so it was not loaded; {FIX}")

    def node(value: Any, depth: int = 0) -> None:
        if depth > 16 or not isinstance(value, dict) or set(value) != {"type", "context", "children_spec"}:
            refuse("is not a plain container spec")
        if value["type"] not in TREESPEC_TYPES:
            refuse(f"names the type {str(value['type'])[:60]!r}")
        context = value["context"]
        if value["type"] in ("builtins.dict", "collections.OrderedDict"):
            keys = parse_json(context, f"{what}: an input spec", fix=FIX) if isinstance(context, str) else None
            if not isinstance(keys, list) or not all(isinstance(k, str) and IDENTIFIER.match(k) for k in keys):
                refuse("has dictionary keys that are not identifiers")
        elif context not in (None, "null"):
            refuse("has a context where none belongs")
        children = value["children_spec"]
        if not isinstance(children, list):
            refuse("is not a plain container spec")
        for child in children:
            node(child, depth + 1)

    spec = parse_json(text, f"{what}: an input spec", fix=FIX)
    if not (isinstance(spec, list) and len(spec) == 2 and isinstance(spec[0], int)):
        refuse("is not a versioned spec")
    node(spec[1])


def _check_target(target: str, what: str) -> None:
    """Operators: ``torch.ops.aten|prims.NAME.OVERLOAD`` or a symbolic-shape operator."""
    from torch._export.serde.serialize import _SYM_OPS

    parts = target.split(".")
    if len(parts) == 5 and parts[:2] == ["torch", "ops"] and all(IDENTIFIER.match(p) for p in parts[2:]):
        namespace, name, overload = parts[2:]
        check_operator(namespace, name, [], what, namespaces=("aten", "prims"))
        packet = getattr(getattr(torch.ops, namespace), name, None)
        op = getattr(packet, overload, None) if packet is not None else None
        if not isinstance(op, torch._ops.OpOverload):
            raise UnsafeFileError(f"{what} calls {namespace}::{name}.{overload}, which this torch does not know; "
                                  f"{FIX} with this torch")
        strings = [a.name for a in op._schema.arguments if str(a.type).rstrip("?") == "str"]
        check_operator(namespace, name, strings, what, namespaces=("aten", "prims"))
        return
    module = {"_operator": "operator", "math": "math", "torch": "torch"}.get(parts[0])
    if module is not None and len(parts) == 2 and IDENTIFIER.match(parts[1]):
        import importlib

        function = getattr(importlib.import_module(module), parts[1], None)
        if function is not None and function in _SYM_OPS:
            return
    raise UnsafeFileError(f"{what} calls {target[:80]!r}, which is not a built-in tensor operator (aten, prims) "
                          f"nor a shape operation, so it was not loaded; {FIX} ({TRUST_FLAG} loads it anyway and "
                          "runs it)")


def _payload(read: Callable[[str], bytes], folder: str, config_name: str, what: str,
             kind: str) -> dict[str, torch.Tensor]:
    """Weights or constants from their config and raw records (aliases share storage)."""
    config = parse_json(read(folder + config_name), f"{what}: {folder}{config_name}", fix=FIX)
    entries = config.get("config") if isinstance(config, dict) else None
    if not isinstance(entries, dict):
        raise HnfError(f"{what}: {folder}{config_name} has no config table; {FIX}")
    flat: dict[str, torch.Tensor] = {}
    out: dict[str, torch.Tensor] = {}
    for fqn, entry in entries.items():
        check_name(fqn, what, f"{kind} name")
        if not isinstance(entry, dict) or entry.get("use_pickle") is not False:
            raise UnsafeFileError(f"{what}: its {kind} {fqn} is pickled (use_pickle), which loading would unpickle "
                                  f"and could run code, so it was not loaded; {FIX} ({TRUST_FLAG} loads it anyway)")
        record = entry.get("path_name")
        if not isinstance(record, str) or not RECORD_MEMBERS.match(folder + record):
            raise UnsafeFileError(f"{what}: its {kind} {fqn} points at {str(record)[:40]!r}, not a raw tensor "
                                  f"record; {FIX}")
        meta = entry.get("tensor_meta")
        dtype, sizes, strides, offset = _tensor_meta(meta, f"{what}: {kind} {fqn}")
        if record not in flat:
            flat[record] = _raw_record(read(folder + record), dtype, f"{what}: {folder}{record}")
        storage = flat[record]
        if storage.dtype != dtype:
            raise HnfError(f"{what}: {kind} {fqn} reads {folder}{record} as {dtype}, another entry as "
                           f"{storage.dtype}; {FIX}")
        if sizes and all(s > 0 for s in sizes):
            if math.prod(sizes) > storage.numel():  # a zero stride would make one number look like many
                raise UnsafeFileError(f"{what}: {kind} {fqn} of shape {sizes} views more elements than its "
                                      f"{storage.numel()}-element record holds; {FIX}")
            last = offset + sum((s - 1) * st for s, st in zip(sizes, strides))
            if last >= storage.numel():
                raise HnfError(f"{what}: {kind} {fqn} reaches element {last} of a {storage.numel()}-element "
                               f"record; the file is damaged; {FIX}")
            tensor = torch.as_strided(storage, sizes, strides, offset)
        else:
            tensor = torch.zeros(sizes, dtype=dtype)
        if entry.get("is_param") is True:
            tensor = torch.nn.Parameter(tensor, requires_grad=bool(meta.get("requires_grad")))
        out[fqn] = tensor
    return out


DTYPES = {"float16", "bfloat16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool"}


def _tensor_meta(meta: Any, what: str) -> tuple[torch.dtype, list[int], list[int], int]:
    from torch._export.serde.serialize import deserialize_scalar_type

    def ints(items: Any) -> list[int]:
        if not isinstance(items, list) or len(items) > 16:
            raise HnfError(f"{what}: malformed tensor sizes; {FIX}")
        values = [item.get("as_int") if isinstance(item, dict) else None for item in items]
        if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < MAX_LITERAL for v in values):
            raise HnfError(f"{what}: tensor sizes and strides must be non-negative integers; {FIX}")
        return values

    if not isinstance(meta, dict):
        raise HnfError(f"{what} has no tensor_meta; {FIX}")
    try:
        dtype = deserialize_scalar_type(meta.get("dtype"))
    except Exception:  # noqa: BLE001 - an unknown code
        raise HnfError(f"{what}: unknown dtype code {meta.get('dtype')!r}; {FIX}") from None
    if str(dtype).removeprefix("torch.") not in DTYPES:
        raise HnfError(f"{what} holds {dtype}, not a plain number type; {FIX}")
    sizes, strides = ints(meta.get("sizes")), ints(meta.get("strides"))
    offset = ints([meta.get("storage_offset")])[0]
    if len(sizes) != len(strides):
        raise HnfError(f"{what}: {len(sizes)} sizes but {len(strides)} strides; {FIX}")
    return dtype, sizes, strides, offset


def _raw_record(data: bytes, dtype: torch.dtype, what: str) -> torch.Tensor:
    itemsize = torch.empty((), dtype=dtype).element_size()
    if len(data) % itemsize:
        raise HnfError(f"{what} ({len(data)} bytes) is not a whole number of {dtype} values; {FIX}")
    if not data:
        return torch.empty(0, dtype=dtype)
    return torch.frombuffer(bytearray(data), dtype=dtype)


def _deserialize(program: dict[str, Any], weights: dict[str, torch.Tensor], constants: dict[str, torch.Tensor],
                 what: str) -> torch.nn.Module:
    """torch's deserializer on the checked program, with tensors hnf built (no example inputs),
    and the module it makes."""
    try:
        from torch._export.serde import schema
        from torch._export.serde.serialize import ExportedProgramDeserializer, _dict_to_dataclass
    except ImportError:
        raise HnfError(f"{what}: this torch ({torch.__version__}) lacks the torch.export deserializer hnf reads "
                       f"archives with; use torch >= 2.6 ({TRUST_FLAG} uses torch.export.load)") from None
    try:
        serialized = _dict_to_dataclass(schema.ExportedProgram, program)
        return ExportedProgramDeserializer().deserialize(serialized, weights, constants, None).module()
    except HnfError:
        raise
    except Exception as exc:  # noqa: BLE001 - damaged or from another torch: one line
        raise HnfError(f"cannot load {what} ({type(exc).__name__}: {_first_line(exc)}); {FIX}") from None
