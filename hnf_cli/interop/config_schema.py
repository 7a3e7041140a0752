"""Declared schemas for the foreign configs hnf reads: one table of :class:`Setting` per config.

A reader lists every key it uses with its type, range or allowed values and default, and
:func:`read_settings` checks them all before any is used or formatted into a message. The
types are strict, not coerced:

- ``bool``: only ``True`` / ``False`` (YAML ``true`` / ``false``); not 0 / 1, strings or NaN;
- ``int``: only integers, not booleans and not floats, even integral ones (``16.0``): YAML and
  JSON write integers as integers, so a float where the framework's dataclass holds an int was
  not written by it;
- ``float``: integers or floats (returned as float), finite, not booleans;
- ``str``: only strings.

A bad value is quoted only through :func:`short`, which never formats a large or deep structure
(an alias bomb stays a few words). Keys a table does not list are ignored: configs hold many
settings a reader does not use.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from hnf_cli.errors import HnfError

__all__ = ["REQUIRED", "Setting", "read_settings", "short"]

REQUIRED: Any = object()
"""Default of a :class:`Setting` whose key must be present."""

KIND_NAMES = {bool: "a boolean (true or false)", int: "an integer", float: "a finite number", str: "a string"}


@dataclass(frozen=True)
class Setting:
    """One key of a foreign config: its type, default and allowed values."""

    key: str
    """The key in the config's mapping."""
    kind: type
    """``bool``, ``int``, ``float`` or ``str`` (checked strictly, see the module doc)."""
    default: Any = REQUIRED
    """Used when the key is absent (not checked: it is the framework's own default); REQUIRED:
    absence is an error."""
    low: float | None = None
    """Smallest value allowed (inclusive), for ``int`` / ``float``."""
    high: float | None = None
    """Largest value allowed (inclusive), for ``int`` / ``float``."""
    choices: tuple | None = None
    """The values allowed (``str`` / ``int``), or None for any."""
    name: str | None = None
    """The name hnf uses for it in the returned dict, when it differs from ``key``."""


def short(value: Any, limit: int = 40) -> str:
    """A one-line rendering of an untrusted ``value`` for a message, at most about ``limit``
    characters: containers are described, never formatted; long strings and numbers truncated.

    >>> short("sometimes")
    "'sometimes'"
    >>> short("x" * 100, limit=8)
    "'xxxxxxxx'..."
    >>> short([[1, 2]] * 10**6), short({"a": 1}), short(True), short(None), short(float("nan"))
    ('a list of 1000000 items', 'a mapping of 1 key', 'true', 'null', 'nan')
    >>> short(10**5000)
    'an integer of 5001 digits'
    """
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        if value.bit_length() > 3.33 * limit:
            digits = len(str(abs(value))) if value.bit_length() < 14000 else int(value.bit_length() * math.log10(2)) + 1
            return f"an integer of {digits} digits"
        return str(value)
    if isinstance(value, float):
        text = repr(value)
        return text if len(text) <= limit else text[:limit] + "..."
    if isinstance(value, str):
        return repr(value) if len(value) <= limit else repr(value[:limit]) + "..."
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)} item{'' if len(value) == 1 else 's'}"
    if isinstance(value, Mapping):
        return f"a mapping of {len(value)} key{'' if len(value) == 1 else 's'}"
    if isinstance(value, (set, frozenset)):
        return f"a set of {len(value)} item{'' if len(value) == 1 else 's'}"
    if isinstance(value, (bytes, bytearray)):
        return f"{len(value)} bytes"
    return f"a {type(value).__name__}"


def _range_text(setting: Setting) -> str:
    low, high = setting.low, setting.high
    if low is not None and high is not None:
        return f" from {short(low)} to {short(high)}"
    if low is not None:
        return f" of at least {short(low)}"
    if high is not None:
        return f" of at most {short(high)}"
    return ""


def _checked(setting: Setting, value: Any) -> tuple[Any, str | None]:
    """(the value as hnf uses it, None) or (None, what is wrong with it)."""
    kind = setting.kind
    if kind is bool:
        return (value, None) if isinstance(value, bool) else (None, KIND_NAMES[bool])
    if kind is str:
        if not isinstance(value, str):
            return None, KIND_NAMES[str]
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            return None, KIND_NAMES[int] + _range_text(setting)
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return None, KIND_NAMES[float] + _range_text(setting)
        try:
            value = float(value)
        except OverflowError:
            return None, KIND_NAMES[float] + _range_text(setting)
        if not math.isfinite(value):
            return None, KIND_NAMES[float] + _range_text(setting)
    else:
        raise TypeError(f"Setting {setting.key}: kind must be bool, int, float or str, not {kind!r}")
    if kind in (int, float) and ((setting.low is not None and value < setting.low)
                                 or (setting.high is not None and value > setting.high)):
        return None, KIND_NAMES[kind] + _range_text(setting)
    if setting.choices is not None and value not in setting.choices:
        return None, "one of " + ", ".join(short(choice) for choice in setting.choices)
    return value, None


def read_settings(table: Mapping[str, Any], settings: Sequence[Setting], what: str, fix: str = "") -> dict[str, Any]:
    """The values of ``settings`` in ``table`` (or their defaults), keyed by ``name or key``, each
    checked against its declaration; :class:`HnfError` for the first that is missing or wrong.

    >>> table = [Setting("num_levels", int, 16, low=1, high=32), Setting("smoothstep", bool, True),
    ...          Setting("encoding_type", str, "hash", choices=("hash", "periodic")),
    ...          Setting("bias", float, 0.8, name="sphere_radius")]
    >>> read_settings({"num_levels": 8, "bias": 1, "other": [1, 2]}, table, "run x")
    {'num_levels': 8, 'smoothstep': True, 'encoding_type': 'hash', 'sphere_radius': 1.0}
    >>> read_settings({"smoothstep": "sometimes"}, table, "run x", "re-export the run")
    Traceback (most recent call last):
    hnf_cli.errors.HnfError: run x: smoothstep must be a boolean (true or false), got 'sometimes'; re-export the run
    >>> read_settings({"num_levels": 16.0}, table, "run x")
    Traceback (most recent call last):
    hnf_cli.errors.HnfError: run x: num_levels must be an integer from 1 to 32, got 16.0
    >>> read_settings({"encoding_type": "dense"}, table, "run x")
    Traceback (most recent call last):
    hnf_cli.errors.HnfError: run x: encoding_type must be one of 'hash', 'periodic', got 'dense'
    >>> read_settings([1, 2], table, "run x")
    Traceback (most recent call last):
    hnf_cli.errors.HnfError: run x: the settings must be a mapping, got a list of 2 items
    """
    tail = f"; {fix}" if fix else ""
    if not isinstance(table, Mapping):
        raise HnfError(f"{what}: the settings must be a mapping, got {short(table)}{tail}")
    values: dict[str, Any] = {}
    for setting in settings:
        if setting.key not in table:
            if setting.default is REQUIRED:
                raise HnfError(f"{what}: {setting.key} is missing ({KIND_NAMES.get(setting.kind, 'a value')} "
                               f"is needed){tail}")
            values[setting.name or setting.key] = setting.default
            continue
        raw = table[setting.key]
        value, wanted = _checked(setting, raw)
        if wanted is not None:
            raise HnfError(f"{what}: {setting.key} must be {wanted}, got {short(raw)}{tail}")
        values[setting.name or setting.key] = value
    return values
