"""2D advection of a Gaussian pulse with a hybrid neural field as the spatial
representation (paper section 5.3 and appendix D).

Problem: ``u_t = -a . grad u`` on the square [-1, 1]^2 with a constant velocity
``a = (0.25, 0.25)``, initial condition a Gaussian pulse
``u_0(x) = exp(-|x - mu|^2 / (2 s^2))`` with ``mu = (-0.6, -0.6)``, ``s = 0.1``, and the
zero Dirichlet condition ``u = 0`` on the boundary. The analytic solution is the
translated pulse ``u(x, t) = u_0(x - a t)`` (:func:`analytic_solution`); with the pulse
at least 3.5 standard deviations from the boundary up to t = 5 it differs from the bounded problem
by less than 3e-3 at the boundary.

Neural solver (the neural-spatial-representation scheme of INSR, Chen et al. 2023): the
solution at step n is a 2D hybrid field ``u^n``. A time integrator
(:mod:`hnf_cli.applications.integrators`: forward Euler, the paper's text,
``u^{n+1}(x) = u^n(x) - dt a . grad u^n(x)``; the implicit midpoint rule, INSR's, by
fixed-point iterations; RK4) is imposed by *refitting* the field (:func:`advection_step`):
frozen copies of the step's states give targets at uniformly sampled points of the
square, with ``grad`` by autodiff or by the polynomial fit (``method``), and a field,
warm-started from the last state, is fitted to each target by Adam together with
``u = 0`` at points of the boundary.

Reference solvers: first-order upwind finite differences on a uniform grid with the
same integrators (:func:`fd_advection`; with forward Euler stable for
``dt (|a_x| + |a_y|) / h <= 1``), and the ideal scheme in Fourier space
(:func:`spectral_ideal`: the integrator with the exact gradient of the smoothed solution).

Units: lengths in the square's units, time in seconds, ``dt`` in seconds, velocity in
length per second. Points are ``(N, 2)`` tensors; fields map them to ``(N,)``.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from hnf_cli.applications import integrators
from hnf_cli.applications.integrators import Scheme
from hnf_cli.errors import HnfUsageError

Field = Callable[[torch.Tensor], torch.Tensor]

VELOCITY = (0.25, 0.25)
"""Advection velocity a (length / s)."""
CENTER = (-0.6, -0.6)
"""Initial pulse centre mu."""
PULSE_STD = 0.1
"""Initial pulse standard deviation s (length)."""
DT = 0.05
"""Time step (s)."""
STEPS = 100
"""Number of time steps (t = 0 .. 5 s)."""


def gaussian_pulse(points: torch.Tensor, center: Sequence[float] = CENTER, std: float = PULSE_STD) -> torch.Tensor:
    """``exp(-|x - center|^2 / (2 std^2))`` at ``points`` ``(N, 2)`` -> ``(N,)``."""
    c = torch.as_tensor(center, dtype=points.dtype, device=points.device)
    return torch.exp(-((points - c) ** 2).sum(-1) / (2 * std**2))


def analytic_solution(points: torch.Tensor, t: float, velocity: Sequence[float] = VELOCITY,
                      center: Sequence[float] = CENTER, std: float = PULSE_STD) -> torch.Tensor:
    """Exact solution ``u_0(x - a t)`` at time ``t`` (s) and ``points`` ``(N, 2)`` -> ``(N,)``."""
    shift = [c + v * t for c, v in zip(center, velocity)]
    return gaussian_pulse(points, shift, std)


def advection_field_config(**overrides: Any):
    """The paper's advection field (appendix D): a 2D dense grid of 4 levels, resolutions
    16..128, 2 features per vertex, then the preset's MLP (2 x 64 ReLU)."""
    from hnf_cli.fields.config import FieldConfig

    settings = {"levels": 4, "min_res": 16, "max_res": 128}
    settings.update(overrides)
    return FieldConfig.preset("dense", dim=2, **settings)


def sample_square(n: int, generator: torch.Generator) -> torch.Tensor:
    """``(n, 2)`` points uniform in [-1, 1]^2 (float32)."""
    return torch.rand(n, 2, generator=generator) * 2 - 1


def sample_boundary(n: int, generator: torch.Generator) -> torch.Tensor:
    """``(n, 2)`` points uniform on the boundary of [-1, 1]^2 (float32)."""
    side = torch.randint(4, (n,), generator=generator)
    s = torch.rand(n, generator=generator) * 2 - 1
    fixed = torch.where(side % 2 == 0, -1.0, 1.0)
    x = torch.where(side < 2, fixed, s)
    y = torch.where(side < 2, s, fixed)
    return torch.stack([x, y], dim=1)


def grid_points(resolution: int) -> torch.Tensor:
    """``(resolution^2, 2)`` nodes of a uniform grid over [-1, 1]^2 including the
    boundary, row-major with x along the first index."""
    s = torch.linspace(-1.0, 1.0, resolution, dtype=torch.float64)
    gx, gy = torch.meshgrid(s, s, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1)


def zero_extended(u: Field) -> Field:
    """``u`` inside [-1, 1]^2 and 0 outside: the Dirichlet value continued outwards.

    The polynomial fit samples a neighbourhood of each point, which near the boundary
    reaches outside the square, where a trained field is never constrained; the
    solution there is the boundary value 0.
    """

    def extended(points: torch.Tensor) -> torch.Tensor:
        inside = (points.abs() <= 1.0).all(dim=-1)
        return torch.where(inside, u(points).reshape(-1), torch.zeros((), dtype=points.dtype))

    return extended


def gradient_rate(u: Field, points: torch.Tensor, *, method: str = "polyfit", velocity: Sequence[float] = VELOCITY,
                  sigma: float | None = None, k: int = 64, sampler: str = "iid", seed: int | None = 0) -> torch.Tensor:
    """The advection rate ``-a . grad u`` at ``points`` ``(N, 2)`` -> ``(N,)``, with
    ``grad u`` by ``method`` as in :func:`euler_target` (detached)."""
    from hnf_cli.operators import gradient

    if method == "fd":
        g = gradient(u, points, "fd", h=sigma)
    else:
        g = gradient(u, points, method, sigma=sigma, k=k, sampler=sampler, seed=seed)
    a = torch.as_tensor(velocity, dtype=g.dtype)
    return -(g * a).sum(-1).detach()


def euler_target(u: Field, points: torch.Tensor, *, method: str = "polyfit", velocity: Sequence[float] = VELOCITY,
                 dt: float = DT, sigma: float | None = None, k: int = 64, sampler: str = "iid",
                 seed: int | None = 0) -> torch.Tensor:
    """Forward-Euler update ``u(x) - dt a . grad u(x)`` at ``points`` ``(N, 2)`` -> ``(N,)``.

    ``grad u`` comes from :func:`hnf_cli.operators.gradient` with ``method`` (``ad``,
    ``polyfit``, ``fd``, ...) and its options ``sigma`` (polyfit, gad: sample width),
    ``k``, ``sampler``, ``seed``; ``fd`` uses ``sigma`` as its step ``h``.
    """
    rate = gradient_rate(u, points, method=method, velocity=velocity, sigma=sigma, k=k, sampler=sampler, seed=seed)
    with torch.no_grad():
        value = u(points).reshape(-1)
    return (value + dt * rate.to(value.dtype)).detach()


@dataclass(frozen=True)
class RefitConfig:
    """Settings of the per-step refit (Adam on MSE, warm-started from the previous field)."""

    iters: int = 60
    """Adam steps per refit; a time step makes ``Scheme.fits_per_step`` refits (1 for
    forward Euler, the fixed-point iterations for midpoint, 4 for RK4)."""
    points: int = 2**14
    """Uniform interior points per time step (fresh each step, shared by its refits;
    each target is computed once)."""
    batch: int = 2**13
    """Points per Adam step, drawn from those."""
    boundary_points: int = 512
    """Boundary points per Adam step (target 0)."""
    boundary_weight: float = 1.0
    """Weight of the boundary MSE."""
    lr: float = 2e-3
    """Adam learning rate (constant)."""
    init_iters: int = 1500
    """Adam steps of the initial fit to u_0 (learning rate decaying from ``init_lr``
    to ``lr``)."""
    init_lr: float = 1e-2
    """Initial learning rate of the initial fit."""

    def validated(self) -> RefitConfig:
        for name in ("iters", "points", "batch", "boundary_points", "init_iters"):
            if getattr(self, name) < 1:
                raise HnfUsageError(f"refit setting {name} must be positive, got {getattr(self, name)}")
        for name in ("lr", "init_lr", "boundary_weight"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise HnfUsageError(f"refit setting {name} must be a positive number, got {value}")
        return self


def fit_to_targets(field_: torch.nn.Module, points: torch.Tensor, targets: torch.Tensor, *, iters: int,
                   batch: int, boundary_points: int, boundary_weight: float, lr: float,
                   generator: torch.Generator, lr_final: float | None = None) -> float:
    """Fit ``field_`` in place: Adam on ``MSE(interior) + w MSE(boundary, 0)``.

    Each step draws ``batch`` of the ``(P, 2)`` ``points`` with their ``(P,)``
    ``targets`` and ``boundary_points`` fresh boundary points. The learning rate
    decays exponentially from ``lr`` to ``lr_final`` (constant when None). Returns the
    mean loss of the last (up to) 5 steps; ``nan`` when the loss became non-finite.
    """
    from hnf_cli.training.train import make_adam

    device = points.device
    optimizer = make_adam(list(field_.parameters()), lr, device)
    scheduler = None
    if lr_final is not None and iters > 1:
        gamma = (lr_final / lr) ** (1.0 / (iters - 1))
        scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=gamma)
    field_.train()
    tail: list[float] = []
    for _ in range(iters):
        idx = torch.randint(len(points), (min(batch, len(points)),), generator=generator)
        loss = torch.mean((field_(points[idx]) - targets[idx]) ** 2)
        edge = sample_boundary(boundary_points, generator)
        loss = loss + boundary_weight * torch.mean(field_(edge) ** 2)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        value = float(loss.detach())
        if not math.isfinite(value):
            field_.eval()
            return float("nan")
        tail = (tail + [value])[-5:]
    field_.eval()
    return sum(tail) / len(tail)


def fit_initial_condition(field_: torch.nn.Module, refit: RefitConfig = RefitConfig(), seed: int = 0,
                          initial: Field | None = None) -> float:
    """Fit ``field_`` to the initial condition (default: the Gaussian pulse) on
    uniform points of the square with u = 0 on the boundary; returns the final loss."""
    refit = refit.validated()
    gen = torch.Generator().manual_seed(seed)
    points = sample_square(max(refit.points, 2**14) * 4, gen)
    u0 = initial or gaussian_pulse
    with torch.no_grad():
        targets = u0(points).reshape(-1).float()
    return fit_to_targets(field_, points, targets, iters=refit.init_iters, batch=refit.batch,
                          boundary_points=refit.boundary_points, boundary_weight=refit.boundary_weight,
                          lr=refit.init_lr, lr_final=refit.lr, generator=gen)


class _Diverged(Exception):
    """A refit target or loss became non-finite."""


def advection_step(field_: torch.nn.Module, *, method: str = "polyfit", velocity: Sequence[float] = VELOCITY,
                   dt: float = DT, sigma: float | None = None, k: int = 64, sampler: str = "iid",
                   refit: RefitConfig = RefitConfig(), seed: int = 0, scheme: Scheme = Scheme()) -> float:
    """Advance a field by one step of ``dt`` seconds with the integrator ``scheme``, in place.

    The step's ``refit.points`` uniform points ``P`` are fixed for the step. Each rate
    is ``-a . grad v`` at ``P`` (:func:`gradient_rate` with ``method``, ``sigma``,
    ``k``, ``sampler``) of a frozen state ``v`` continued by 0 outside the square
    (:func:`zero_extended`); each fit is a copy of a state (warm start) fitted by
    ``refit.iters`` Adam steps to its target at ``P`` with u = 0 on the boundary
    (:func:`fit_to_targets`). Forward Euler makes one fit, the implicit midpoint rule
    ``scheme.fixed_point_iters``, RK4 four (:func:`hnf_cli.applications.integrators.step`).
    ``seed`` seeds the points, batches and the polynomial fit's samples (use the step
    index).

    Returns
    -------
    float
        The last refit's final loss (``nan`` if a target or a refit diverged).
    """
    refit = refit.validated()
    scheme = scheme.validated()
    gen = torch.Generator().manual_seed(seed)
    points = sample_square(refit.points, gen)
    calls = [0]
    losses: list[float] = []

    def values(u: torch.nn.Module) -> torch.Tensor:
        with torch.no_grad():
            return u(points).reshape(-1).float()

    def rate(u: torch.nn.Module) -> torch.Tensor:
        calls[0] += 1
        frozen = u.eval().requires_grad_(False)
        r = gradient_rate(zero_extended(frozen), points, method=method, velocity=velocity, sigma=sigma, k=k,
                          sampler=sampler, seed=seed if calls[0] == 1 else seed * 7919 + calls[0]).float()
        if not bool(torch.isfinite(r).all()):
            raise _Diverged
        return r

    def fit(target: torch.Tensor, warm: torch.nn.Module) -> torch.nn.Module:
        if not bool(torch.isfinite(target).all()):
            raise _Diverged
        new = copy.deepcopy(warm).requires_grad_(True)
        loss = fit_to_targets(new, points, target, iters=refit.iters, batch=refit.batch,
                              boundary_points=refit.boundary_points, boundary_weight=refit.boundary_weight,
                              lr=refit.lr, generator=gen)
        if not math.isfinite(loss):
            raise _Diverged
        losses.append(loss)
        return new.eval()

    start = copy.deepcopy(field_).eval()
    try:
        result = integrators.step(start, dt, values=values, rate=rate, fit=fit, scheme=scheme)
    except _Diverged:
        return float("nan")
    field_.load_state_dict(result.state_dict())
    field_.eval()
    return losses[-1]


@torch.no_grad()
def field_mse(u: Field, t: float, resolution: int = 129, velocity: Sequence[float] = VELOCITY,
              center: Sequence[float] = CENTER, std: float = PULSE_STD) -> float:
    """Mean squared error of ``u`` against the analytic solution (pulse ``center``,
    ``std``) at time ``t`` (s) on the ``resolution^2`` nodes of a uniform grid over [-1, 1]^2."""
    pts = grid_points(resolution)
    err = u(pts.float()).reshape(-1).double() - analytic_solution(pts, t, velocity, center, std)
    return float(torch.mean(err**2))


@torch.no_grad()
def field_image(u: Field, resolution: int = 129) -> np.ndarray:
    """``(resolution, resolution)`` values of ``u`` on the grid of :func:`grid_points`
    (first index x, second y)."""
    return u(grid_points(resolution).float()).reshape(resolution, resolution).double().numpy()


def upwind_rate(u: np.ndarray, h: float, velocity: Sequence[float] = VELOCITY) -> np.ndarray:
    """The first-order upwind semi-discretisation ``-a . grad_h u`` on grid nodes (first
    index x): ``(n, n)`` including the boundary nodes, where it is 0 (Dirichlet)."""
    ax, ay = velocity
    out = np.zeros_like(u)
    c = u[1:-1, 1:-1]
    dx = (c - u[:-2, 1:-1]) / h if ax >= 0 else (u[2:, 1:-1] - c) / h
    dy = (c - u[1:-1, :-2]) / h if ay >= 0 else (u[1:-1, 2:] - c) / h
    out[1:-1, 1:-1] = -(ax * dx + ay * dy)
    return out


def upwind_step(u: np.ndarray, h: float, dt: float, velocity: Sequence[float] = VELOCITY,
                scheme: Scheme = Scheme()) -> np.ndarray:
    """One step of the upwind semi-discretisation (:func:`upwind_rate`) with ``scheme``
    (default forward Euler: the classic first-order upwind scheme) on grid nodes.

    ``u`` is ``(n, n)`` including the boundary nodes, which stay 0 (Dirichlet).
    """

    def fit(target: np.ndarray, warm: np.ndarray) -> np.ndarray:
        out = np.array(target, copy=True)
        out[0, :] = out[-1, :] = out[:, 0] = out[:, -1] = 0.0
        return out

    return integrators.step(u, dt, values=lambda v: v, rate=lambda v: upwind_rate(v, h, velocity), fit=fit,
                            scheme=scheme)


@dataclass
class AdvectionRun:
    """Error history and snapshots of one solver.

    Attributes
    ----------
    name : str
        Solver label.
    times : list of float
        Times (s) of the entries of ``mse``, from 0.
    mse : list of float
        MSE against the analytic solution at each time (``nan`` after a crash).
    snapshots : dict
        Time (s, rounded to 1e-6) -> ``(r, r)`` array of the solution on the grid of
        :func:`grid_points`.
    crashed_at : float or None
        Time (s) at which the solver produced non-finite values, if it did.
    seconds : float
        Wall time.
    info : dict
        Settings and per-step losses.
    """

    name: str
    times: list[float] = field(default_factory=list)
    mse: list[float] = field(default_factory=list)
    snapshots: dict[float, np.ndarray] = field(default_factory=dict)
    crashed_at: float | None = None
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        finite = [m for m in self.mse if math.isfinite(m)]
        at = {f"mse_t{t:g}": self.mse[i] for i, t in enumerate(self.times)
              if abs(t - round(t)) < 1e-9 and i > 0}
        return {"name": self.name, "final_mse": self.mse[-1], "max_mse": max(finite) if finite else None,
                "crashed_at": self.crashed_at, "seconds": self.seconds, **at}


def fd_advection(resolution: int = 65, steps: int = STEPS, dt: float = DT, velocity: Sequence[float] = VELOCITY,
                 snapshot_steps: Sequence[int] = (), image_resolution: int = 129,
                 scheme: Scheme = Scheme(), center: Sequence[float] = CENTER, std: float = PULSE_STD) -> AdvectionRun:
    """Finite-difference grid solver: upwind in space, ``scheme`` in time (default
    forward Euler) on ``resolution^2`` nodes.

    Raises HnfUsageError when the step violates the CFL condition
    ``dt (|a_x| + |a_y|) / h <= 1`` (``h = 2 / (resolution - 1)``). The MSE is over
    the solver's own nodes; snapshots are bilinearly resampled to ``image_resolution``.
    """
    h = 2.0 / (resolution - 1)
    courant = dt * (abs(velocity[0]) + abs(velocity[1])) / h
    if courant > 1.0:
        raise HnfUsageError(f"upwind grid solver unstable: Courant number {courant:.3f} > 1 "
                            f"(use at most {int(2 / (dt * (abs(velocity[0]) + abs(velocity[1])))) + 1} nodes per axis)")
    start = time.perf_counter()
    pts = grid_points(resolution)
    u = analytic_solution(pts, 0.0, velocity, center, std).reshape(resolution, resolution).numpy()
    u[0, :] = u[-1, :] = u[:, 0] = u[:, -1] = 0.0
    scheme = scheme.validated()
    name = f"FD grid ({resolution}^2 nodes, upwind" + ("" if scheme.name == "euler" else f", {scheme.label}") + ")"
    run = AdvectionRun(name, info={"resolution": resolution, "h": h, "courant": courant, "integrator": scheme.name})
    snaps = set(snapshot_steps)

    def record(step: int) -> None:
        t = step * dt
        exact = analytic_solution(pts, t, velocity, center, std).reshape(resolution, resolution).numpy()
        run.times.append(t)
        run.mse.append(float(np.mean((u - exact) ** 2)))
        if step in snaps:
            run.snapshots[round(t, 6)] = resample(u, image_resolution)

    record(0)
    for step in range(1, steps + 1):
        u = upwind_step(u, h, dt, velocity, scheme)
        record(step)
    run.seconds = time.perf_counter() - start
    return run


def spectral_ideal(sigma: float = 0.0, steps: int = STEPS, dt: float = DT, velocity: Sequence[float] = VELOCITY,
                   resolution: int = 256, scheme: Scheme = Scheme(), center: Sequence[float] = CENTER,
                   std: float = PULSE_STD) -> AdvectionRun:
    """The ideal scheme: ``scheme`` in time with the exact gradient of the
    Gaussian-smoothed solution, ``u_t = -a . grad(G_sigma * u)``.

    Solved exactly in Fourier space on a periodic ``resolution^2`` grid over [-1, 1)^2
    (the pulse stays far from the boundary, so periodicity does not matter), with exact
    fits. With ``sigma > 0`` this is the limit of the linear polynomial fit for
    infinitely many Gaussian samples (its expected gradient is the gradient of the field
    smoothed by N(0, sigma^2 I)); it isolates the error of the time integrator and the
    smoothing from that of the field and its sampling. Each Fourier mode is multiplied
    per step by :func:`~hnf_cli.applications.integrators.amplification` of
    ``z = -i dt (a . k) exp(-sigma^2 |k|^2 / 2)``: forward Euler's factor has modulus
    > 1 (it amplifies every mode the smoothing leaves), RK4's and the converged
    midpoint rule's at most 1 for ``|z| < 2``. MSE over the grid nodes.
    """
    scheme = scheme.validated()
    start = time.perf_counter()
    h = 2.0 / resolution
    s = np.linspace(-1.0, 1.0, resolution, endpoint=False)
    gx, gy = np.meshgrid(s, s, indexing="ij")
    pts = torch.from_numpy(np.stack([gx.ravel(), gy.ravel()], axis=1))
    k = 2 * np.pi * np.fft.fftfreq(resolution, d=h)
    kx, ky = np.meshgrid(k, k, indexing="ij")
    z = -1j * dt * (velocity[0] * kx + velocity[1] * ky) * np.exp(-(sigma**2) * (kx**2 + ky**2) / 2)
    with np.errstate(over="ignore", invalid="ignore"):
        factor = integrators.amplification(z, scheme)
    spectrum = np.fft.fft2(analytic_solution(pts, 0.0, velocity, center, std).reshape(resolution, resolution).numpy())
    run = AdvectionRun(f"ideal {scheme.label}, exact grad of G_sigma*u (sigma={sigma:g})",
                       info={"sigma": sigma, "resolution": resolution, "integrator": scheme.name,
                             "max_amplification": float(np.abs(factor).max())})
    with np.errstate(over="ignore", invalid="ignore"):  # sigma = 0 overflows: Euler is unstable
        for step in range(steps + 1):
            if step > 0:
                spectrum = spectrum * factor
            exact = analytic_solution(pts, step * dt, velocity, center, std).reshape(resolution, resolution).numpy()
            run.times.append(step * dt)
            run.mse.append(float(np.mean((np.fft.ifft2(spectrum).real - exact) ** 2)))
    run.seconds = time.perf_counter() - start
    return run


def spectral_euler(sigma: float = 0.0, steps: int = STEPS, dt: float = DT, velocity: Sequence[float] = VELOCITY,
                   resolution: int = 256) -> AdvectionRun:
    """:func:`spectral_ideal` with forward Euler."""
    return spectral_ideal(sigma, steps, dt, velocity, resolution, Scheme("euler"))


def max_amplification(sigma: float, dt: float = DT, scheme: Scheme = Scheme(), velocity: Sequence[float] = VELOCITY,
                      max_wavenumber: float = 2000.0) -> float:
    """Largest factor by which one step of ``scheme`` with the ``sigma``-smoothed
    gradient multiplies any Fourier mode, ``max |R(-i dt |a| kappa exp(-sigma^2 kappa^2 / 2))|``
    over wavenumbers ``0 <= kappa <= max_wavenumber`` (rad per length unit; the worst
    direction, k along a). Above 1 some mode grows every step: noise in the field there
    is amplified exponentially."""
    kappa = np.linspace(0.0, max_wavenumber, 200001)
    speed = math.hypot(*velocity)
    y = dt * speed * kappa * np.exp(-(sigma**2) * kappa**2 / 2)
    return float(np.abs(integrators.amplification(-1j * y, scheme)).max())


def stable_sigma(dt: float = DT, scheme: Scheme = Scheme(), velocity: Sequence[float] = VELOCITY,
                 candidates: Sequence[float] = (0.005, 0.01, 0.02, 0.04, 0.08)) -> float:
    """The stability rule for the polynomial fit's ``sigma``: the smallest of
    ``candidates`` at which no Fourier mode grows (:func:`max_amplification` <= 1).

    It needs neither the solution nor the field, only ``dt``, the velocity and the
    integrator. Raises HnfUsageError when no candidate is stable (forward Euler never
    is: ``|1 + i y| > 1``).
    """
    for sigma in sorted(candidates):
        if max_amplification(sigma, dt, scheme, velocity) <= 1.0 + 1e-12:
            return sigma
    raise HnfUsageError(f"no sigma in {list(candidates)} keeps {scheme.validated().label} with dt = {dt:g} stable")


def resample(grid: np.ndarray, resolution: int) -> np.ndarray:
    """Bilinear resampling of node values on [-1, 1]^2 to ``resolution^2`` nodes."""
    t = torch.from_numpy(np.ascontiguousarray(grid))[None, None]
    out = torch.nn.functional.interpolate(t, size=(resolution, resolution), mode="bilinear", align_corners=True)
    return out[0, 0].numpy()


def neural_advection(method: str, *, sigma: float | None = None, k: int = 64, sampler: str = "iid",
                     steps: int = STEPS, dt: float = DT, velocity: Sequence[float] = VELOCITY,
                     refit: RefitConfig = RefitConfig(), seed: int = 0, snapshot_steps: Sequence[int] = (),
                     image_resolution: int = 129, eval_resolution: int = 129, config_overrides: dict | None = None,
                     initial_state: dict[str, torch.Tensor] | None = None,
                     progress: Callable[[int, float], None] | None = None,
                     blowup: float = 1e3, scheme: Scheme = Scheme(), center: Sequence[float] = CENTER,
                     std: float = PULSE_STD) -> AdvectionRun:
    """Run the neural solver for ``steps`` steps of the integrator ``scheme`` (default
    forward Euler) with ``grad u`` by ``method``.

    The field (:func:`advection_field_config` with ``config_overrides``) is first
    fitted to the pulse (:func:`fit_initial_condition`) unless ``initial_state``
    (a state dict of such a field) is given, so that several methods can start from
    the same fitted u_0. A run stops (``crashed_at``) when a refit diverges or the
    solution exceeds ``blowup`` in magnitude on the evaluation grid.
    ``progress(step, mse)`` is called after each step.
    """
    from hnf_cli.fields.field import HybridField

    start = time.perf_counter()
    torch.manual_seed(seed)
    u = HybridField(advection_field_config(**(config_overrides or {})))
    init_loss = None
    if initial_state is not None:
        u.load_state_dict(initial_state)
    else:
        init_loss = fit_initial_condition(u, refit, seed=seed, initial=lambda x: gaussian_pulse(x, center, std))
    u.eval()
    scheme = scheme.validated()
    label = "AD" if method == "ad" else method if sigma is None else f"{method} (sigma={sigma:g}, k={k})"
    label = f"{label}, {scheme.label}"
    run = AdvectionRun(label, info={"method": method, "sigma": sigma, "k": k, "sampler": sampler,
                                    "integrator": scheme.name, "fixed_point_iters": scheme.fixed_point_iters,
                                    "refits_per_step": scheme.fits_per_step,
                                    "refit": asdict(refit), "init_loss": init_loss, "losses": []})
    snaps = set(snapshot_steps)

    def record(step: int) -> bool:
        t = step * dt
        img = field_image(u, eval_resolution)
        exact = analytic_solution(grid_points(eval_resolution), t, velocity, center, std).reshape(img.shape).numpy()
        ok = bool(np.isfinite(img).all()) and float(np.abs(img).max()) < blowup
        run.times.append(t)
        run.mse.append(float(np.mean((img - exact) ** 2)) if ok else float("nan"))
        if step in snaps and ok:
            run.snapshots[round(t, 6)] = img if eval_resolution == image_resolution else field_image(
                u, image_resolution)
        return ok

    record(0)
    for step in range(1, steps + 1):
        loss = advection_step(u, method=method, velocity=velocity, dt=dt, sigma=sigma, k=k, sampler=sampler,
                              refit=refit, seed=seed * 100003 + step, scheme=scheme)
        run.info["losses"].append(loss)
        if not math.isfinite(loss) or not record(step):
            run.crashed_at = step * dt
            if len(run.times) < step + 1:
                run.times.append(step * dt)
                run.mse.append(float("nan"))
            break
        if progress is not None:
            progress(step, run.mse[-1])
    run.seconds = time.perf_counter() - start
    return run
