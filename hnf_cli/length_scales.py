"""What a field says about its own length scales: its finest active grid cell and the
numerical gradient its framework uses for normals.

A field module (``ckpt.field``, evaluated at points of the normalised frame the operators
work in) may define either method; fields without them (an MLP, a torch.export program of
unknown structure) give None, and the callers keep the fixed defaults of
:mod:`hnf_cli.methods`.

- ``finest_cell() -> float | None``: edge length of the finest *active* grid cell, in the
  units of the field's normalised input frame (for hnf's own fields on [-1, 1]^3 with finest
  resolution 2048, about 2 / 2048). A coarse-to-fine mask that leaves fine levels inactive
  makes it the last active level's cell.
- ``native_gradient() -> NativeGradient | None``: the numerical gradient the field's own
  framework computes its normals with (Neuralangelo's 4- or 6-tap differences at
  ``1 / resolution`` of its last active level, instant-nsr-pl's central differences at its
  ``finite_difference_eps``), expressed in the same normalised frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["NativeGradient", "finest_cell", "native_gradient"]


@dataclass(frozen=True)
class NativeGradient:
    """A framework's own numerical gradient of its SDF."""

    framework: str
    """Who computes normals this way (``"Neuralangelo"``, ``"instant-nsr-pl"``)."""
    taps: int
    """4 (the tetrahedron stencil, ``x +- eps`` along the cube's 4 diagonals) or 6 (central
    differences along the axes)."""
    epsilon: float
    """The step, in the field's normalised input frame."""
    rule: str
    """How the framework sets the step, for reports (``"1 / resolution of the last active level"``)."""

    def to_dict(self) -> dict[str, Any]:
        return {"framework": self.framework, "taps": self.taps, "epsilon": self.epsilon, "rule": self.rule}


def _unwrap(field: Any) -> Any:
    """The innermost field module (compiled wrappers and frame wrappers keep it as ``field``)."""
    seen = 0
    while not hasattr(field, "finest_cell") and not hasattr(field, "native_gradient") \
            and hasattr(field, "field") and seen < 8:
        field, seen = field.field, seen + 1
    return field


def finest_cell(field: Any) -> float | None:
    """The field's finest active cell edge (normalised frame), or None without a grid.

    >>> finest_cell(object()) is None
    True
    """
    method = getattr(_unwrap(field), "finest_cell", None)
    value = method() if callable(method) else None
    return float(value) if value is not None and value > 0 else None


def native_gradient(field: Any) -> NativeGradient | None:
    """The field framework's own numerical gradient, or None.

    >>> native_gradient(object()) is None
    True
    """
    method = getattr(_unwrap(field), "native_gradient", None)
    return method() if callable(method) else None
