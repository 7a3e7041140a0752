"""The field framework's own numerical gradient (method ``native``): the normals a user of that
framework got from it, as a named baseline.

A field imported from a framework that computes its normals by finite differences says how
(:func:`hnf_cli.length_scales.native_gradient`: taps and epsilon in the normalised frame).
Two stencils, each with its points at distance ``eps`` from the query x:

- 6 taps: central differences ``(f(x + eps e_i) - f(x - eps e_i)) / (2 eps)``;
- 4 taps (3-D): the tetrahedron ``k_1 = (1, -1, -1), k_2 = (-1, -1, 1), k_3 = (-1, 1, -1),
  k_4 = (1, 1, 1)``, ``d = eps / sqrt(3)``: ``sum_j k_j f(x + d k_j) / (4 d)`` (exact for
  linear f, as the k_j sum to 0 and ``sum_j k_j k_j^T = 4 I``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.length_scales import NativeGradient, native_gradient
from hnf_cli.operators.engine import check_points, run_chunked

__all__ = ["TETRAHEDRON", "field_native_gradient", "native_difference_gradient"]

TETRAHEDRON = ((1.0, -1.0, -1.0), (-1.0, -1.0, 1.0), (-1.0, 1.0, -1.0), (1.0, 1.0, 1.0))
"""The 4-tap stencil's directions (unnormalised cube diagonals)."""


def stencil(taps: int, epsilon: float, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(offsets (s, m), weights (s, m)) with ``gradient = sum_j weights_j f(x + offsets_j)``, float64.

    >>> offsets, weights = stencil(4, 3 ** 0.5, 3)
    >>> offsets[3].tolist(), weights[3].tolist()
    ([1.0, 1.0, 1.0], [0.25, 0.25, 0.25])
    """
    if taps == 6:
        eye = torch.eye(m, dtype=torch.float64)
        return torch.cat([epsilon * eye, -epsilon * eye]), torch.cat([eye, -eye]) / (2 * epsilon)
    if taps == 4:
        if m != 3:
            raise HnfUsageError(f"the 4-tap (tetrahedron) gradient is 3-D; this field is {m}-D")
        k = torch.tensor(TETRAHEDRON, dtype=torch.float64)
        step = epsilon / math.sqrt(3.0)
        return step * k, k / (4 * step)
    raise HnfUsageError(f"a native gradient has 4 or 6 taps, not {taps}")


def native_difference_gradient(field: Callable[[torch.Tensor], torch.Tensor], points: torch.Tensor,
                               native: NativeGradient, *, chunk: int | None = None,
                               max_memory_mb: float | None = None,
                               progress: Callable[[int], object] | None = None) -> torch.Tensor:
    """Gradient ``(N, m)`` by ``native``'s stencil (module doc), at normalised-frame ``points``."""
    check_points(points)
    if not (native.epsilon > 0 and math.isfinite(native.epsilon)):
        raise HnfUsageError(f"the native gradient's epsilon must be a positive number, got {native.epsilon}")
    offsets, weights = stencil(native.taps, native.epsilon, points.shape[1])
    step = float(offsets.abs().max())
    if len(points):
        # the taps x + offset are rounded to the points' dtype: a step under a few units in the
        # last place of the largest coordinate leaves f(x + offset) - f(x - offset) mostly zero
        largest = float(points.detach().abs().max())
        resolution = largest * torch.finfo(points.dtype).eps * 8  # float32: |x| 2^-20
        if step < resolution:
            raise HnfError(f"the native gradient's stencil step {step:.3g} (normalised frame) is below the "
                           f"{str(points.dtype).removeprefix('torch.')} resolution {resolution:.3g} of the points "
                           f"(largest coordinate {largest:.3g}): its differences would vanish; use -m polyfit, ad "
                           "or fd")

    def run(q: torch.Tensor, start: int) -> torch.Tensor:
        x = (q.detach().to(torch.float64).unsqueeze(1) + offsets.to(q.device)).to(q.dtype)  # (n, s, m)
        n, s, m = x.shape
        with torch.no_grad():
            values = field(x.reshape(n * s, m)).reshape(n, s).to(torch.float64)
        return (values @ weights.to(q.device)).to(q.dtype)

    gradient = run_chunked(run, points, chunk=chunk, max_memory_mb=max_memory_mb, samples_per_point=len(offsets),
                           progress=progress)
    if len(points) and not bool(gradient.any()):
        raise HnfError(f"the native gradient (step {step:.3g}) is zero at every one of the {len(points)} points: its "
                       "differences vanish (a step too small for the field, or a constant field); use -m polyfit, "
                       "ad or fd")
    return gradient


def field_native_gradient(field: Callable[[torch.Tensor], torch.Tensor], points: torch.Tensor,
                          **chunking: object) -> torch.Tensor:
    """``method="native"``: the gradient by the field's own framework's stencil; a usage error for a
    field without one."""
    native = native_gradient(field)
    if native is None:
        raise HnfUsageError("method native is the numerical gradient of the framework a field was imported from "
                            "(Neuralangelo, instant-nsr-pl); this field has none (an hnf field, or a run whose "
                            "normals are autodiff's: use -m ad). Use polyfit, ad or fd")
    return native_difference_gradient(field, points, native, **chunking)
