"""Time integrators for ``du/dt = L(u)`` written once for every representation of ``u``.

A state ``u`` (a refitted neural field, grid values, a Fourier spectrum, a number) is
advanced through three callables:

- ``values(u)``: the state's values at the step's points (any array type ``T`` with
  ``+`` and scalar ``*``);
- ``rate(u)``: ``L(u)`` at the same points (type ``T``);
- ``fit(target, warm)``: a new state whose values are ``target``, started from the
  state ``warm`` (for a neural field: a refit warm-started from ``warm``; for grid
  values or a spectrum: ``target`` itself, with the boundary condition imposed).

Schemes (``dt`` in the units of ``L``'s time):

- ``euler``: ``u^{n+1} = u^n + dt L(u^n)``; 1 fit and 1 rate per step.
- ``midpoint``: the implicit midpoint rule ``u^{n+1} = u^n + dt L((u^n + u^{n+1}) / 2)``
  for a linear ``L`` (as in INSR, Chen et al. 2023), solved by ``M`` fixed-point
  iterations ``v_{m+1} = fit(u^n + dt (L(u^n) + L(v_m)) / 2)`` from ``v_0 = u^n``
  (``M = 1`` is forward Euler, ``M = 2`` Heun's method); ``M`` fits and ``M`` rates per
  step. For ``du/dt = lambda u`` the step multiplies ``u`` by
  ``1 + z + z^2/2 + z^3/4 + ... + z^M / 2^{M-1}`` (``z = lambda dt``), which tends to
  ``(1 + z/2) / (1 - z/2)`` (modulus 1 for imaginary ``z``) when ``|z| < 2``.
- ``rk4``: the classical explicit Runge-Kutta method; 4 fits (three stage states and
  the result) and 4 rates per step.

Example
-------
>>> import math
>>> y = 1.0
>>> for _ in range(10):
...     y = step(y, 0.1, values=lambda u: u, rate=lambda u: -u, fit=lambda t, w: t, scheme=Scheme("rk4"))
>>> abs(y - math.exp(-1.0)) < 1e-6
True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from hnf_cli.errors import HnfUsageError

S = TypeVar("S")

INTEGRATORS = ("euler", "midpoint", "rk4")
"""The schemes :func:`step` knows."""


@dataclass(frozen=True)
class Scheme:
    """A time integrator: ``name`` (one of :data:`INTEGRATORS`) and, for ``midpoint``,
    the number of fixed-point iterations per step."""

    name: str = "euler"
    fixed_point_iters: int = 2
    """Fixed-point iterations (fits) per midpoint step; ignored by the other schemes."""

    def validated(self) -> Scheme:
        if self.name not in INTEGRATORS:
            raise HnfUsageError(f"unknown integrator {self.name!r}; choose one of {', '.join(INTEGRATORS)}")
        if self.fixed_point_iters < 1:
            raise HnfUsageError(f"midpoint fixed-point iterations must be at least 1, got {self.fixed_point_iters}")
        return self

    @property
    def fits_per_step(self) -> int:
        """Fits (refits of a neural field) per step; as many rates (gradients) per step."""
        return {"euler": 1, "midpoint": self.fixed_point_iters, "rk4": 4}[self.name]

    @property
    def label(self) -> str:
        return f"midpoint ({self.fixed_point_iters} fixed-point its)" if self.name == "midpoint" else self.name


def step(u: S, dt: float, *, values: Callable[[S], Any], rate: Callable[[S], Any],
         fit: Callable[[Any, S], S], scheme: Scheme = Scheme()) -> S:
    """Advance the state ``u`` by one step of ``dt`` with ``scheme``; returns the new
    state (the result of the step's last ``fit``). See the module docstring for the
    callables."""
    scheme = scheme.validated()
    u_values = values(u)
    r0 = rate(u)
    if scheme.name == "euler":
        return fit(u_values + dt * r0, u)
    if scheme.name == "midpoint":
        v = fit(u_values + dt * r0, u)
        for _ in range(scheme.fixed_point_iters - 1):
            v = fit(u_values + (0.5 * dt) * (r0 + rate(v)), v)
        return v
    s2 = fit(u_values + (0.5 * dt) * r0, u)
    r2 = rate(s2)
    s3 = fit(u_values + (0.5 * dt) * r2, s2)
    r3 = rate(s3)
    s4 = fit(u_values + dt * r3, s3)
    r4 = rate(s4)
    return fit(u_values + (dt / 6.0) * (r0 + 2.0 * r2 + 2.0 * r3 + r4), s4)


def amplification(z: Any, scheme: Scheme) -> Any:
    """The factor by which one step multiplies ``u`` for ``du/dt = lambda u``,
    ``z = lambda dt`` (a number or array): what :func:`step` computes with exact
    fits, in closed form."""
    return step(1.0 + 0.0 * z, 1.0, values=lambda u: u, rate=lambda u: z * u, fit=lambda t, w: t, scheme=scheme)
