"""Conversions for writing: per-point columns, colours, JSON and HDF5 attribute values."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfUsageError

__all__ = ["colormap", "flatten_columns", "hdf5_attr", "have_matplotlib", "to_jsonable"]


def flatten_columns(points: np.ndarray, values: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flatten points and per-point values into named 1D columns.

    Parameters
    ----------
    points : np.ndarray, shape (N, m)
        Points; columns ``x y z`` for ``m <= 3``, else ``x0 .. x{m-1}``.
    values : mapping of str to np.ndarray of shape (N,) or (N, k)
        ``normals`` of shape (N, 3) become ``nx ny nz``; other (N, 3) arrays
        ``{name}_x {name}_y {name}_z``; (N, k) arrays ``{name}_0 ..``.

    Returns
    -------
    dict of str to np.ndarray of shape (N,)
        Ordered columns.
    """
    points = np.asarray(points)
    cols: dict[str, np.ndarray] = {}
    m = points.shape[1]
    axes = "xyz"[:m] if m <= 3 else [f"x{i}" for i in range(m)]
    for i, axis in enumerate(axes):
        cols[axis] = points[:, i]
    for name, arr in values.items():
        arr = np.asarray(arr)
        if arr.ndim == 1:
            cols[name] = arr
        elif name == "normals" and arr.shape[1] == 3:
            cols.update(nx=arr[:, 0], ny=arr[:, 1], nz=arr[:, 2])
        elif arr.shape[1] == 3:
            for i, axis in enumerate("xyz"):
                cols[f"{name}_{axis}"] = arr[:, i]
        else:
            for i in range(arr.shape[1]):
                cols[f"{name}_{i}"] = arr[:, i]
    return cols


def colormap(
    values: np.ndarray,
    name: str = "coolwarm",
    vmin: float | None = None,
    vmax: float | None = None,
) -> np.ndarray:
    """Map scalars to RGB colours with a matplotlib colormap.

    Parameters
    ----------
    values : np.ndarray, shape (N,)
        Scalars; NaN or infinite values are coloured mid-grey.
    name : str, default "coolwarm"
        A matplotlib colormap name.
    vmin, vmax : float, optional
        Colour range. By default it is symmetric around 0: ``[-a, a]`` with
        ``a`` the larger magnitude of the 2nd and 98th percentiles of the
        finite values (robust to outliers); ``a = 1`` when all are zero.

    Returns
    -------
    np.ndarray, shape (N, 3), uint8
        RGB colours.

    Raises
    ------
    HnfError
        matplotlib is not installed.
    HnfUsageError
        Unknown colormap name, or ``vmin >= vmax``.
    """
    try:
        import matplotlib
    except ImportError as exc:
        raise HnfError("colouring points needs matplotlib; pip install matplotlib") from exc
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    finite = np.isfinite(values)
    if vmin is None or vmax is None:
        if finite.any():
            lo, hi = np.percentile(values[finite], [2.0, 98.0])
            a = float(max(abs(lo), abs(hi)))
        else:
            a = 0.0
        a = a if a > 0 else 1.0
        vmin = -a if vmin is None else vmin
        vmax = a if vmax is None else vmax
    if not vmin < vmax:
        raise HnfUsageError(f"colour range needs vmin < vmax, got {vmin} and {vmax}")
    try:
        cmap = matplotlib.colormaps[name]
    except KeyError as exc:
        raise HnfUsageError(f"unknown colormap {name!r}; try coolwarm, viridis, RdBu or seismic") from exc
    t = np.clip((np.where(finite, values, 0.0) - vmin) / (vmax - vmin), 0.0, 1.0)
    rgb = np.asarray(cmap(t))[:, :3]
    out = np.rint(rgb * 255.0).astype(np.uint8)
    out[~finite] = 128
    return out


def to_jsonable(obj: Any) -> Any:
    """Convert numpy types, paths, tuples and non-finite floats for :func:`json.dumps`.

    NaN and infinite floats become ``None`` (``null``); mapping keys become strings.
    """
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [to_jsonable(v) for v in obj.tolist()] if obj.ndim else to_jsonable(obj.item())
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, bool) or obj is None or isinstance(obj, (int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise HnfError(f"internal error: cannot store a {type(obj).__name__} in a JSON report")


def hdf5_attr(key: str, value: Any) -> Any:
    if value is None:
        return "none"
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, int) and not isinstance(value, bool) and not -(2**63) <= value < 2**63:
        return str(value)  # HDF5 integers hold 64 bits; a larger Python int is kept exactly as text
    if isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (Mapping, list, tuple)):
        return json.dumps(to_jsonable(value))
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value
    raise HnfError(
        f"internal error: attribute {key!r} has type {type(value).__name__}; use str, int, "
        "float, bool, None or a JSON-able dict"
    )


def have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True
