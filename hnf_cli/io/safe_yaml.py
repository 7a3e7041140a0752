"""YAML from files hnf did not write, read as plain data with bounds on size, depth and aliases.

Training frameworks save their configs with ``yaml.dump`` of Python objects (nerfstudio's
``config.yml`` is all ``!!python/object:...`` tags). hnf never builds those objects: its loader
is PyYAML's ``SafeLoader`` with every ``!!python/...`` tag read as data:

- ``!!python/object:mod.Class`` -> the mapping, with ``"__class__": "mod.Class"`` added;
- ``!!python/object/apply:f`` / ``object/new:f`` -> ``{"__apply__": "f", "args": [...]}``,
  except ``pathlib.*Path``, which becomes the path as one string (``"data/scan65"``);
- ``!!python/name:mod.f`` / ``module:mod`` -> the dotted name as a string;
- any other ``!!python/...`` (tuple, str, bool, ...) -> the plain value.

YAML aliases share one node among many places, so a file of a few hundred bytes can stand for
billions of values ("billion laughs"); PyYAML shares the constructed objects too, but any code
that walks or formats the result expands them. :func:`parse_plain_yaml` therefore composes the
node graph first (refusing it as soon as it holds more than ``max_nodes`` nodes or nests deeper
than ``max_depth``), then counts the nodes and depth the document has with every alias expanded
(memoised per node: linear in the composed graph) and refuses more than ``max_nodes`` nodes or
``max_depth`` levels, or a recursive alias, before anything is constructed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from hnf_cli.errors import HnfError
from hnf_cli.io.limits import check_regular_file

__all__ = ["MAX_YAML_DEPTH", "MAX_YAML_NODES", "PlainLoader", "load_plain_yaml", "parse_plain_yaml"]

MAX_YAML_NODES = 200_000
"""Most nodes (scalars, sequences, mappings; aliases expanded) a document may hold by default
(a nerfstudio ``config.yml`` holds about a thousand)."""
MAX_YAML_DEPTH = 64
"""Deepest nesting accepted by default, aliases expanded (nerfstudio configs nest about 8 levels)."""
MAX_YAML_BYTES = 4 * 2**20
"""Largest file :func:`load_plain_yaml` reads by default."""


class YamlBoundsError(yaml.YAMLError):
    """The document is larger or deeper than the bounds (raised while composing)."""


class PlainLoader(yaml.SafeLoader):
    """``SafeLoader`` that reads Python tags as plain data (see the module doc) and stops composing
    a document of more than :attr:`max_nodes` nodes or :attr:`max_depth` levels."""

    max_nodes = MAX_YAML_NODES
    max_depth = MAX_YAML_DEPTH

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self.composed_nodes = 0
        self.compose_depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:  # one call per node, aliases included
        self.compose_depth += 1
        self.composed_nodes += 1
        try:
            if self.compose_depth > self.max_depth:
                raise YamlBoundsError(f"it nests deeper than {self.max_depth} levels")
            if self.composed_nodes > self.max_nodes:
                raise YamlBoundsError(f"it holds more than {self.max_nodes} nodes")
            return super().compose_node(parent, index)
        finally:
            self.compose_depth -= 1


def _construct(loader: Any, node: Any) -> Any:
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


def _python_object(loader: Any, suffix: str, node: Any) -> Any:
    value = _construct(loader, node)
    if isinstance(value, dict):
        return {**value, "__class__": suffix}
    return value


def _python_apply(loader: Any, suffix: str, node: Any) -> Any:
    value = _construct(loader, node)
    args = value.get("args", []) if isinstance(value, dict) else value
    if suffix.split(".")[-1].endswith("Path"):  # pathlib.PosixPath (3.11: parts; 3.13: one string)
        parts = args if isinstance(args, list) else [args]
        return "/".join(str(p) for p in parts) if parts else "."
    return {"__apply__": suffix, "args": args}


def _python_name(loader: Any, suffix: str, node: Any) -> Any:
    return suffix


def _python_scalar(loader: Any, suffix: str, node: Any) -> Any:
    return _construct(loader, node)  # !!python/tuple, /str, /bool, ...: the plain value


_PREFIX = "tag:yaml.org,2002:python/"
PlainLoader.add_multi_constructor(_PREFIX + "object/apply:", _python_apply)
PlainLoader.add_multi_constructor(_PREFIX + "object/new:", _python_apply)
PlainLoader.add_multi_constructor(_PREFIX + "object:", _python_object)
PlainLoader.add_multi_constructor(_PREFIX + "name:", _python_name)
PlainLoader.add_multi_constructor(_PREFIX + "module:", _python_name)
PlainLoader.add_multi_constructor(_PREFIX, _python_scalar)


def expanded_extent(root: Any, max_nodes: int = MAX_YAML_NODES, max_depth: int = MAX_YAML_DEPTH) -> tuple[int, int]:
    """(nodes, depth) of a composed YAML node graph with every alias expanded, counted without
    expanding (memoised per node); :class:`YamlBoundsError` above the bounds or for a recursive alias.

    >>> loader = PlainLoader("a: &x [1, 2, 3]\\nb: [*x, *x]\\n")
    >>> expanded_extent(loader.get_single_node())  # 1 + (1 + 4) + (1 + 1 + 2 * 4)
    (16, 4)
    """
    extent: dict[int, tuple[int, int]] = {}
    on_path: set[int] = set()

    def visit(node: Any, depth: int) -> tuple[int, int]:
        key = id(node)
        if key in on_path:
            raise YamlBoundsError("an alias refers to a node that holds it (a recursive structure)")
        known = extent.get(key)
        if known is None:
            if depth > max_depth:
                raise YamlBoundsError(f"it nests deeper than {max_depth} levels once its aliases are expanded")
            nodes, height = 1, 1
            if isinstance(node, (yaml.SequenceNode, yaml.MappingNode)):
                on_path.add(key)
                children = node.value if isinstance(node, yaml.SequenceNode) else \
                    [item for pair in node.value for item in pair]
                for child in children:
                    child_nodes, child_height = visit(child, depth + 1)
                    nodes += child_nodes
                    height = max(height, child_height + 1)
                    if nodes > max_nodes:
                        break
                on_path.discard(key)
            known = extent[key] = (nodes, height)
        if depth - 1 + known[1] > max_depth:
            raise YamlBoundsError(f"it nests deeper than {max_depth} levels once its aliases are expanded")
        if known[0] > max_nodes:
            raise YamlBoundsError(f"it holds more than {max_nodes} nodes once its aliases are expanded")
        return known

    total = visit(root, 1) if root is not None else (0, 0)
    return total


def _reason(exc: BaseException) -> str:
    """One short line for a parse or construction error (PyYAML's own quote the document: dropped)."""
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem:
        mark = exc.problem_mark
        text = " ".join(part for part in (exc.context, exc.problem) if part)
        text += f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
    else:
        text = str(exc).strip() or type(exc).__name__
    text = " ".join(text.split())
    return text if len(text) <= 160 else text[:160] + "..."


def parse_plain_yaml(text: str, what: str, fix: str, *, max_nodes: int = MAX_YAML_NODES,
                     max_depth: int = MAX_YAML_DEPTH) -> Any:
    """One YAML document ``text`` as plain data (dicts, lists, str, int, float, bool, None, dates),
    within the node / depth bounds (aliases expanded); :class:`HnfError` naming ``what`` otherwise.

    >>> parse_plain_yaml("m: !!python/object:pkg.Model {width: 64}\\np: !!python/name:pkg.f ''\\n", "cfg", "fix")
    {'m': {'width': 64, '__class__': 'pkg.Model'}, 'p': 'pkg.f'}
    >>> parse_plain_yaml("a: &a [x, x]\\nb: &b [*a, *a]\\nc: [*b, *b]\\n", "cfg", "fix", max_nodes=20)
    Traceback (most recent call last):
    hnf_cli.errors.HnfError: cfg is not readable YAML (it holds more than 20 nodes once its aliases are expanded); fix
    """
    loader = PlainLoader(text)
    loader.max_nodes, loader.max_depth = max_nodes, max_depth
    try:
        node = loader.get_single_node()
        expanded_extent(node, max_nodes, max_depth)
        return None if node is None else loader.construct_document(node)
    except HnfError:
        raise
    except Exception as exc:  # noqa: BLE001 - a malformed document in any way: one line, nothing built
        raise HnfError(f"{what} is not readable YAML ({_reason(exc)}); {fix}") from None
    finally:
        loader.dispose()


def load_plain_yaml(path: Path, what: str, fix: str, *, max_bytes: int = MAX_YAML_BYTES,
                    max_nodes: int = MAX_YAML_NODES, max_depth: int = MAX_YAML_DEPTH) -> Any:
    """The YAML file ``path`` as plain data (see :func:`parse_plain_yaml`): a regular file of at
    most ``max_bytes``, UTF-8; :class:`HnfError` naming ``what`` and ``fix`` otherwise."""
    path = Path(path)
    size = check_regular_file(path, what)
    if size > max_bytes:
        raise HnfError(f"{what} {path} is {size} bytes, larger than the {max_bytes} a config may be; {fix}")
    try:
        with path.open("rb") as handle:
            data = handle.read(max_bytes + 1)
    except OSError as exc:
        raise HnfError(f"cannot read {what} {path} ({exc.strerror or type(exc).__name__}); {fix}") from None
    if len(data) > max_bytes:
        raise HnfError(f"{what} {path} is larger than the {max_bytes} bytes a config may be; {fix}")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise HnfError(f"{what} {path} is not UTF-8 text (byte {exc.start}); {fix}") from None
    return parse_plain_yaml(text, f"{what} {path}", fix, max_nodes=max_nodes, max_depth=max_depth)
