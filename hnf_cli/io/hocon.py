"""A bounded reader of the HOCON subset that NeuS ``.conf`` files use, running no code.

NeuS (and its forks) parse their configs with pyhocon, which follows ``include`` (files,
URLs) and evaluates ``${...}`` substitutions (environment variables among them). hnf only
needs a few plain values, so it reads plain data and refuses the rest:

- objects ``a { b = 1 }`` / ``a = { ... }`` / ``a : { ... }``, the root with or without braces;
  a repeated key whose old and new values are both objects merges them, otherwise the later
  value wins (as in HOCON); dotted keys ``a.b.c = 1`` (a quoted key is one segment);
- fields and list items separated by commas or newlines (trailing commas allowed);
- lists ``[1, 2]``; strings ``"quoted"`` (JSON escapes), ``\"\"\"triple quoted\"\"\"`` and
  unquoted (up to the end of the line, a comma, a bracket or a comment; trimmed);
- numbers as JSON writes them (int without ``.``/exponent, else float), ``true`` / ``false``
  (any case, as pyhocon reads them), ``null``; ``yes`` / ``no`` / ``on`` / ``off`` stay strings,
  as in pyhocon's grammar (only its ``get_bool`` converts them, and NeuS passes
  ``model.sdf_network`` to ``SDFNetwork(**...)`` as parsed, where ``"no"`` is truthy), so a
  boolean setting given one is refused by its schema rather than guessed;
- comments ``#`` and ``//`` to the end of the line.

Refused with one :class:`~hnf_cli.errors.HnfError` line naming the line number: ``include``,
substitutions ``${...}``, ``+=``, files over :data:`MAX_HOCON_BYTES`, more than
:data:`MAX_ENTRIES` fields and list items, nesting deeper than :data:`MAX_DEPTH`, numbers longer
than :data:`MAX_NUMBER_CHARS`, anything else it does not parse.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from hnf_cli.errors import HnfError
from hnf_cli.io.limits import check_regular_file

__all__ = ["MAX_DEPTH", "MAX_ENTRIES", "MAX_HOCON_BYTES", "load_hocon", "parse_hocon"]

MAX_HOCON_BYTES = 64 * 2**10
"""Largest config read (NeuS's are about 2 kB; the parser takes tens of microseconds a field)."""
MAX_ENTRIES = 10_000
"""Most fields and list items in one config (NeuS's have about a hundred)."""
MAX_DEPTH = 32
"""Deepest nesting of objects and lists (NeuS's are 3 deep)."""
MAX_NUMBER_CHARS = 64
"""Longest number literal (a longer one is a crafted file: Python's int() of it is slow)."""

NUMBER = re.compile(r"-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][+-]?[0-9]+)?\Z")
KEY_WORD = re.compile(r'[^ \t\r\n=:{}\[\],#"+$.]*')
"""An unquoted key segment (up to ``//`` too, cut after matching)."""
VALUE_WORD = re.compile(r"[^\r\n,}\]#]*")
"""An unquoted value: to the end of the line, a separator or a comment (``//`` cut after matching)."""


class _Parser:
    """Recursive descent over the text; ``depth`` bounds the recursion."""

    def __init__(self, text: str, what: str, fix: str):
        self.text, self.what, self.fix = text, what, fix
        self.pos, self.depth, self.entries = 0, 0, 0

    def fail(self, problem: str) -> HnfError:
        line = self.text.count("\n", 0, self.pos) + 1
        return HnfError(f"{self.what}, line {line}: {problem}; {self.fix}")

    def peek(self, count: int = 1) -> str:
        return self.text[self.pos:self.pos + count]

    def skip(self, newlines: bool) -> None:
        """Skip spaces and comments, and newlines too when ``newlines``."""
        text = self.text
        while self.pos < len(text):
            char = text[self.pos]
            if char in " \t\ufeff" or (newlines and char in "\r\n"):
                self.pos += 1
            elif char == "#" or text.startswith("//", self.pos):
                end = text.find("\n", self.pos)
                self.pos = len(text) if end < 0 else end
            else:
                return

    def count(self) -> None:
        """One more field or list item: more than :data:`MAX_ENTRIES` is a crafted file."""
        self.entries += 1
        if self.entries > MAX_ENTRIES:
            raise self.fail(f"more than {MAX_ENTRIES:,} fields and list items (a NeuS config has about a hundred)")

    def enter(self) -> None:
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise self.fail(f"nested deeper than {MAX_DEPTH} levels (a NeuS config is 3 deep)")

    def document(self) -> dict[str, Any]:
        self.skip(newlines=True)
        if self.peek() == "{":
            self.pos += 1
            root = self.fields("}")
        else:
            root = self.fields(None)
        self.skip(newlines=True)
        if self.pos < len(self.text):
            raise self.fail(f"unexpected {self.peek()!r} after the configuration")
        return root

    def fields(self, close: str | None) -> dict[str, Any]:
        """The fields of an object up to ``close`` (consumed) or the end of the text."""
        self.enter()
        table: dict[str, Any] = {}
        while True:
            self.skip(newlines=True)
            while self.peek() == ",":
                self.pos += 1
                self.skip(newlines=True)
            if self.pos >= len(self.text):
                if close is not None:
                    raise self.fail(f"an object is not closed with {close!r}")
                break
            if self.peek() == close:
                self.pos += 1
                break
            if re.match(r"include\b", self.text[self.pos:self.pos + 8]):
                raise self.fail("'include' is not read (hnf reads one self-contained config; pass the "
                                "config with the included settings written out)")
            self.count()
            path = self.key()
            if self.depth + len(path) - 1 > MAX_DEPTH:
                raise self.fail(f"a dotted key nests deeper than {MAX_DEPTH} levels")
            self.skip(newlines=False)
            if self.peek(2) == "+=":
                raise self.fail("'+=' (appending to a value) is not read")
            if self.peek() == "{":
                value: Any = self.value()
            elif self.peek() in ("=", ":"):
                self.pos += 1
                self.skip(newlines=True)
                value = self.value()
            else:
                raise self.fail(f"expected '=', ':' or '{{' after the key {'.'.join(path)!r}")
            self.separator(close)
            _assign(table, path, value)
        self.depth -= 1
        return table

    def separator(self, close: str | None) -> None:
        """After a value: a comma, a newline, the closing bracket or the end must follow."""
        self.skip(newlines=False)
        if self.pos < len(self.text) and self.peek() not in ("\r", "\n", ",") and self.peek() != close:
            if self.peek(2) == "${":
                raise self.fail("substitutions ${...} are not read (hnf runs nothing from a config)")
            raise self.fail(f"unexpected {self.peek()!r} after a value")

    def key(self) -> list[str]:
        """A key path: segments separated by dots, each quoted or unquoted."""
        segments = []
        while True:
            if self.peek() == '"':
                segments.append(self.quoted())
            else:
                word = KEY_WORD.match(self.text, self.pos).group(0).split("//", 1)[0]
                if not word:
                    raise self.fail(f"expected a key, found {self.peek()!r}")
                segments.append(word)
                self.pos += len(word)
            if self.peek() != ".":
                return segments
            self.pos += 1

    def quoted(self) -> str:
        """A JSON-style string (the opening quote at ``pos``), or a triple-quoted one."""
        if self.text.startswith('"""', self.pos):
            end = self.text.find('"""', self.pos + 3)
            if end < 0:
                raise self.fail('a """ string is not closed')
            value = self.text[self.pos + 3:end]
            self.pos = end + 3
            return value
        match = re.compile(r'"(?:[^"\\\r\n]|\\.)*"').match(self.text, self.pos)
        if match is None:
            raise self.fail("a quoted string is not closed on its line")
        try:
            value = json.loads(match.group(0))
        except ValueError:
            raise self.fail("a quoted string has a bad escape") from None
        self.pos = match.end()
        return value

    def value(self) -> Any:
        char = self.peek()
        if char == "{":
            self.pos += 1
            return self.fields("}")
        if char == "[":
            self.pos += 1
            return self.items()
        if char == '"':
            return self.quoted()
        if self.peek(2) == "${":
            raise self.fail("substitutions ${...} are not read (hnf runs nothing from a config)")
        raw = VALUE_WORD.match(self.text, self.pos).group(0).split("//", 1)[0]
        if "${" in raw:
            raise self.fail("substitutions ${...} are not read (hnf runs nothing from a config)")
        joined = next((char for char in raw if char in '"{['), None)
        if joined is not None:
            raise self.fail(f"a value joins {joined!r} to unquoted text, which hnf does not read")
        self.pos += len(raw)
        word = raw.strip()
        if not word:
            raise self.fail("a key has no value")
        return self.scalar(word)

    def scalar(self, word: str) -> Any:
        lower = word.lower()
        if lower in ("true", "false"):
            return lower == "true"
        if word == "null":
            return None
        if word[0] in "-0123456789" and NUMBER.match(word[:MAX_NUMBER_CHARS + 1]):
            if len(word) > MAX_NUMBER_CHARS:
                raise self.fail(f"a number of {len(word)} characters (at most {MAX_NUMBER_CHARS} are read)")
            return int(word) if NUMBER.match(word).group(2) is None and NUMBER.match(word).group(3) is None \
                else float(word)
        return word

    def items(self) -> list[Any]:
        self.enter()
        values: list[Any] = []
        while True:
            self.skip(newlines=True)
            while self.peek() == ",":
                self.pos += 1
                self.skip(newlines=True)
            if self.pos >= len(self.text):
                raise self.fail("a list is not closed with ']'")
            if self.peek() == "]":
                self.pos += 1
                break
            self.count()
            values.append(self.value())
            self.separator("]")
        self.depth -= 1
        return values


def _assign(table: dict[str, Any], path: list[str], value: Any) -> None:
    """Set ``table[path[0]][path[1]]... = value``, merging objects as HOCON does."""
    for segment in path[:-1]:
        if not isinstance(table.get(segment), dict):
            table[segment] = {}
        table = table[segment]
    old = table.get(path[-1])
    if isinstance(old, dict) and isinstance(value, dict):
        _merge_into(old, value)
    else:
        table[path[-1]] = value


def _merge_into(old: dict[str, Any], new: dict[str, Any]) -> None:
    """Merge ``new`` into ``old`` in place: work in proportion to ``new`` (a file that repeats an
    object many times stays linear)."""
    for key, value in new.items():
        if isinstance(old.get(key), dict) and isinstance(value, dict):
            _merge_into(old[key], value)
        else:
            old[key] = value


def parse_hocon(text: str, what: str, fix: str) -> dict[str, Any]:
    """The plain data of a HOCON text (the subset of the module doc).

    >>> parse_hocon('a { b = 1, c: [x, "y"] }\\na.d = 2.5  # note', "conf", "fix it")
    {'a': {'b': 1, 'c': ['x', 'y'], 'd': 2.5}}
    >>> parse_hocon("a = ${HOME}", "conf", "fix it")
    Traceback (most recent call last):
    hnf_cli.errors.HnfError: conf, line 1: substitutions ${...} are not read (hnf runs nothing from a config); fix it
    """
    if len(text) > MAX_HOCON_BYTES:
        raise HnfError(f"{what} is {len(text)} characters, far larger than a NeuS config; {fix}")
    try:
        return _Parser(text, what, fix).document()
    except RecursionError:  # pragma: no cover - MAX_DEPTH keeps the recursion short
        raise HnfError(f"{what} is nested too deeply; {fix}") from None


def load_hocon(path: str | Path, what: str, fix: str) -> dict[str, Any]:
    """:func:`parse_hocon` of the file ``path`` (a regular file of at most :data:`MAX_HOCON_BYTES`)."""
    size = check_regular_file(path, what)
    if size > MAX_HOCON_BYTES:
        raise HnfError(f"{what} {path} is {size} bytes, far larger than a NeuS config; {fix}")
    with open(path, "rb") as handle:
        raw = handle.read(MAX_HOCON_BYTES + 1)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise HnfError(f"{what} {path} is not UTF-8 text; {fix}") from None
    return parse_hocon(text, f"{what} {path}", fix)
