"""JSON from files hnf did not write, parsed with bounds: nesting depth, NaN and infinities.

Python's :func:`json.loads` recurses once per nesting level (a file of 100,000 ``[`` raises
:class:`RecursionError`) and accepts ``NaN`` / ``Infinity``, which no tiny-cuda-nn config
holds. :func:`parse_json` measures the depth first, with a linear scan that skips strings,
and turns every failure into one :class:`~hnf_cli.errors.HnfError` that names the file.
"""

from __future__ import annotations

import json
import math
from typing import Any

from hnf_cli.errors import HnfError

__all__ = ["MAX_JSON_DEPTH", "json_depth", "parse_json"]

MAX_JSON_DEPTH = 64
"""Deepest nesting accepted by default (tiny-cuda-nn configs nest 3 levels, torch.export
programs about 20)."""


def json_depth(text: str) -> int:
    """The deepest nesting of ``[`` / ``{`` in JSON ``text``, brackets inside strings ignored.

    >>> json_depth('{"a": [1, {"b": "[[["}]}')
    3
    """
    depth = deepest = 0
    in_string = escaped = False
    for char in text:
        if in_string:
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif char in "]}":
            depth -= 1
    return deepest


def _refuse_constant(name: str) -> None:
    raise ValueError(f"{name} is not a number JSON allows")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"the number {text[:40]} overflows to infinity")
    return value


def parse_json(text: str | bytes, what: str, *, max_depth: int = MAX_JSON_DEPTH, allow_nonfinite: bool = False,
               fix: str = "") -> Any:
    """The value of JSON ``text``; :class:`HnfError` naming ``what`` if it is not valid JSON,
    nests deeper than ``max_depth`` or (unless ``allow_nonfinite``) holds NaN or Infinity.

    >>> parse_json('{"n_neurons": 64}', "config")
    {'n_neurons': 64}
    >>> parse_json('{"n_neurons": NaN}', "config")
    Traceback (most recent call last):
    ...
    hnf_cli.errors.HnfError: config is not valid JSON (NaN is not a number JSON allows)
    """
    suffix = f"; {fix}" if fix else ""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError:
            raise HnfError(f"{what} is not UTF-8 text{suffix}") from None
    depth = json_depth(text)
    if depth > max_depth:
        raise HnfError(f"{what} nests {depth} levels deep, more than the {max_depth} hnf reads{suffix}")
    try:
        if allow_nonfinite:
            return json.loads(text)
        return json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        reason = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        raise HnfError(f"{what} is not valid JSON ({reason}){suffix}") from None
