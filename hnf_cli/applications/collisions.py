"""Elastic head-on collisions of two identical spheres whose contact normal comes from a
neural SDF (paper section 5.2).

Set-up (the paper gives only its outline; the randomisation below is this module's):

* Two rigid spheres A and B of equal mass share one SDF ``sdf`` defined in their local
  (body) frame, centred at the body's centre; the field is queried at **local**
  coordinates of the contact point, as a simulator with neural SDF bodies would.
* Each trial draws a direction of approach ``d`` (unit, uniform in the xy plane, the
  plane of motion: A moves along +d, B along -d), speeds ``s_A, s_B`` (uniform in
  ``speed_range``) and a uniformly random orientation ``R_A, R_B`` in SO(3) for each
  body, so that the local contact points cover the whole sphere surface.
* Contact: head-on, the bodies touch when the distance of their centres equals
  ``r_A + r_B``, the distances from each centre to its own surface along the line of
  centres. :func:`contact_distance` finds them on the field by a bracketed root
  search along that line (field values only, no derivative). The contact point is ``c_A + r_A d``; in A's
  frame ``r_A R_A^T d``, in B's frame ``-r_B R_B^T d``.
* Impulse direction: ``n = normalise(n_A - n_B)``, the mean of A's outward normal and
  the reversed outward normal of B (each rotated back to the world frame), from the
  operator under test (autodiff, polynomial fit, or the exact sphere normal).
* Perfectly elastic impulse of equal masses along ``n`` (:func:`collide`). The correct
  result is the exchange of the normal velocities: ``v_A' = -s_B d``, ``v_B' = s_A d``,
  i.e. rebound along the line of centres. The error of a trial is the angle between
  the simulated and the correct post-collision velocity, for each body
  (:func:`rebound_angles`, degrees).

A normal error of theta at equal speeds turns the rebound by 2 theta (the impulse keeps
the component of the incoming velocity across ``n``).

Units: positions and radii in the field's normalised units (the analytic sphere has
radius 0.5 in [-1, 1]^3), velocities in units per unit time, angles in degrees.
Everything is batched over trials: tensors have a leading trial axis ``n``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from hnf_cli.errors import HnfUsageError

Field = Callable[[torch.Tensor], torch.Tensor]
NormalFn = Callable[[torch.Tensor], torch.Tensor]
"""``(N, 3)`` local points -> ``(N, 3)`` normals (any length; normalised here)."""


@dataclass
class CollisionTrials:
    """A batch of random head-on impact configurations (world frame).

    Attributes
    ----------
    direction : torch.Tensor
        ``(n, 3)`` unit direction from A's centre to B's, in the xy plane.
    rot_a, rot_b : torch.Tensor
        ``(n, 3, 3)`` body orientations (local -> world rotations).
    speed_a, speed_b : torch.Tensor
        ``(n,)`` speeds; A moves along +direction, B along -direction.
    """

    direction: torch.Tensor
    rot_a: torch.Tensor
    rot_b: torch.Tensor
    speed_a: torch.Tensor
    speed_b: torch.Tensor

    def __len__(self) -> int:
        return self.direction.shape[0]

    def subset(self, index: slice | torch.Tensor) -> CollisionTrials:
        return CollisionTrials(self.direction[index], self.rot_a[index], self.rot_b[index],
                               self.speed_a[index], self.speed_b[index])

    @property
    def velocity_a(self) -> torch.Tensor:
        """``(n, 3)`` incoming velocity of A."""
        return self.speed_a[:, None] * self.direction

    @property
    def velocity_b(self) -> torch.Tensor:
        """``(n, 3)`` incoming velocity of B."""
        return -self.speed_b[:, None] * self.direction

    def correct_rebound(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact post-collision velocities ``(-s_B d, s_A d)``, each ``(n, 3)``."""
        return -self.speed_b[:, None] * self.direction, self.speed_a[:, None] * self.direction


def random_rotations(n: int, generator: torch.Generator, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``(n, 3, 3)`` rotation matrices uniform on SO(3) (normalised Gaussian quaternions)."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=1).reshape(n, 3, 3)


def random_trials(n: int, seed: int = 0, speed_range: tuple[float, float] = (0.5, 1.5),
                  dtype: torch.dtype = torch.float64) -> CollisionTrials:
    """``n`` random head-on impacts (see the module docstring); reproducible by ``seed``."""
    if n < 1:
        raise HnfUsageError(f"the number of trials must be positive, got {n}")
    lo, hi = speed_range
    if not 0 < lo <= hi:
        raise HnfUsageError(f"speed_range must satisfy 0 < low <= high, got {speed_range}")
    gen = torch.Generator().manual_seed(seed)
    phi = torch.rand(n, generator=gen, dtype=dtype) * (2 * math.pi)
    direction = torch.stack([phi.cos(), phi.sin(), torch.zeros_like(phi)], dim=1)
    rot_a = random_rotations(n, gen, dtype)
    rot_b = random_rotations(n, gen, dtype)
    speeds = lo + (hi - lo) * torch.rand(2, n, generator=gen, dtype=dtype)
    return CollisionTrials(direction, rot_a, rot_b, speeds[0], speeds[1])


def to_local(rot: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """World vectors ``(n, 3)`` -> body frame: ``R^T v`` per trial."""
    return torch.einsum("nji,nj->ni", rot, v)


def to_world(rot: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Body-frame vectors ``(n, 3)`` -> world frame: ``R v`` per trial."""
    return torch.einsum("nij,nj->ni", rot, v)


@torch.no_grad()
def contact_distance(sdf: Field, directions: torch.Tensor, start: float = 1.0, scan: int = 8, iters: int = 8,
                     chunk: int = 2**16) -> torch.Tensor:
    """Distance from the body's centre to its (outermost) surface along unit ``directions``.

    Field values only, no derivative: ``scan`` equal steps from ``t = start`` (outside)
    towards the centre find the first sign change of ``t -> sdf(t u)``, then ``iters``
    steps of the Illinois variant of regula falsi refine the root in that bracket
    (exact in one step where the field is linear along the ray). Scanning from
    outside keeps the contact on the outer surface even where a trained field has
    spurious zero crossings deep inside. Evaluated in float32 like a trained field.

    Parameters
    ----------
    sdf
        Signed distance in the body frame, ``(N, 3) -> (N,)``.
    directions
        ``(n, 3)`` unit vectors in the body frame.
    start
        Outer end of the search (outside the surface, inside the field's domain).
    scan, iters
        Coarse steps over ``[0, start]`` and refinement steps (field evaluations per
        direction: ``scan + 1 + iters``).

    Returns
    -------
    torch.Tensor
        ``(n,)`` distances, dtype of ``directions``.

    Raises
    ------
    HnfUsageError
        If a ray has no sign change (the field is not negative anywhere on it).
    """

    def values(t: torch.Tensor) -> torch.Tensor:
        parts = []
        for i in range(0, len(t), chunk):
            x = (t[i:i + chunk, None] * directions[i:i + chunk]).float()
            parts.append(sdf(x).reshape(-1).to(directions.dtype))
        return torch.cat(parts)

    n = directions.shape[0]
    dtype = directions.dtype
    hi = torch.full((n,), float(start), dtype=dtype)
    f_hi = values(hi)
    if bool((f_hi <= 0).any()):
        raise HnfUsageError(f"contact_distance: the field is not positive at distance start={start}")
    lo, f_lo = hi.clone(), f_hi.clone()
    found = torch.zeros(n, dtype=torch.bool)
    for j in range(1, scan + 1):
        t = torch.full((n,), float(start) * (1 - j / scan), dtype=dtype)
        f_t = values(t)
        new = ~found & (f_t < 0)
        lo, f_lo = torch.where(new, t, lo), torch.where(new, f_t, f_lo)
        keep = ~found & ~new
        hi, f_hi = torch.where(keep, t, hi), torch.where(keep, f_t, f_hi)
        found |= new
    if not bool(found.all()):
        raise HnfUsageError(f"contact_distance: {int((~found).sum())} rays never reach negative values")
    side = torch.zeros(n, dtype=torch.int8)  # end kept at the last step: +1 hi, -1 lo
    t = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
    for _ in range(iters):
        f_t = values(t)
        below = f_t < 0
        # Illinois: halve the value at an end that is kept twice in a row
        f_hi = torch.where(below & (side == 1), f_hi / 2, f_hi)
        f_lo = torch.where(~below & (side == -1), f_lo / 2, f_lo)
        lo, f_lo = torch.where(below, t, lo), torch.where(below, f_t, f_lo)
        hi, f_hi = torch.where(below, hi, t), torch.where(below, f_hi, f_t)
        side = torch.where(below, torch.ones_like(side), -torch.ones_like(side))
        t = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
    return t


def collide(v_a: torch.Tensor, v_b: torch.Tensor, normal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Perfectly elastic collision of two equal masses with impulse along ``normal``.

    Parameters
    ----------
    v_a, v_b
        ``(n, 3)`` incoming velocities.
    normal
        ``(n, 3)`` contact normal pointing from A towards B (normalised here).

    Returns
    -------
    tuple of torch.Tensor
        Outgoing velocities ``(v_a', v_b')``: ``v_a' = v_a - j n``, ``v_b' = v_b + j n``
        with ``j = max((v_a - v_b) . n, 0)`` (no impulse when the bodies already
        separate along ``n``). Momentum and kinetic energy are conserved.
    """
    n = normal / normal.norm(dim=-1, keepdim=True)
    j = ((v_a - v_b) * n).sum(-1, keepdim=True).clamp_min(0.0)
    return v_a - j * n, v_b + j * n


def angle_deg(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``(n,)`` angle in degrees between the rows of ``u`` and ``v`` (robust ``atan2`` form)."""
    u = u / u.norm(dim=-1, keepdim=True)
    v = v / v.norm(dim=-1, keepdim=True)
    cos = (u * v).sum(-1)
    sin = (u - cos[:, None] * v).norm(dim=-1)
    return torch.rad2deg(torch.atan2(sin, cos))


def rebound_angles(trials: CollisionTrials, v_a: torch.Tensor, v_b: torch.Tensor) -> torch.Tensor:
    """``(n, 2)`` angles (degrees) of A's and B's simulated rebound from the correct one."""
    ca, cb = trials.correct_rebound()
    return torch.stack([angle_deg(v_a, ca), angle_deg(v_b, cb)], dim=1)


@dataclass
class CollisionResult:
    """Outcome of a batch of collisions for one normal operator.

    Attributes
    ----------
    v_a, v_b : torch.Tensor
        ``(n, 3)`` simulated post-collision velocities.
    normal : torch.Tensor
        ``(n, 3)`` unit contact normal used (world frame, A towards B).
    angles : torch.Tensor
        ``(n, 2)`` rebound errors of A and B (degrees).
    normal_error : torch.Tensor
        ``(n, 2)`` angle (degrees) of A's and B's estimated normal from the exact
        direction of the line of centres.
    seconds : float
        Wall time of the normal queries.
    """

    v_a: torch.Tensor
    v_b: torch.Tensor
    normal: torch.Tensor
    angles: torch.Tensor
    normal_error: torch.Tensor
    seconds: float

    def summary(self) -> dict[str, float]:
        a = self.angles.reshape(-1)
        return {
            "mean_angle_deg": float(a.mean()),
            "median_angle_deg": float(a.median()),
            "p95_angle_deg": float(torch.quantile(a.float(), 0.95)),
            "max_angle_deg": float(a.max()),
            "mean_normal_error_deg": float(self.normal_error.mean()),
            "normal_seconds": self.seconds,
        }


def contact_points(trials: CollisionTrials, radius_a: torch.Tensor,
                   radius_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Local contact points ``(r_A R_A^T d, -r_B R_B^T d)``, each ``(n, 3)``."""
    d = trials.direction
    return radius_a[:, None] * to_local(trials.rot_a, d), -radius_b[:, None] * to_local(trials.rot_b, d)


def simulate_collisions(normal_fn: NormalFn, trials: CollisionTrials, radius_a: torch.Tensor,
                        radius_b: torch.Tensor) -> CollisionResult:
    """Collide every trial with contact normals from ``normal_fn``.

    Parameters
    ----------
    normal_fn
        Normal operator on the shared body-frame field, ``(N, 3) -> (N, 3)``; it gets
        A's and B's local contact points in one batch of ``2 n`` points.
    trials
        The impact configurations.
    radius_a, radius_b
        ``(n,)`` centre-to-surface distances along the line of centres (from
        :func:`contact_distance`, or the exact radius).

    Returns
    -------
    CollisionResult
    """
    n = len(trials)
    pa, pb = contact_points(trials, radius_a, radius_b)
    start = time.perf_counter()
    local = normal_fn(torch.cat([pa, pb]).float()).to(trials.direction.dtype)
    seconds = time.perf_counter() - start
    if local.shape != (2 * n, 3):
        raise HnfUsageError(f"normal_fn returned shape {tuple(local.shape)} for {2 * n} points; expected (N, 3)")
    na = to_world(trials.rot_a, local[:n])
    nb = to_world(trials.rot_b, local[n:])
    na = na / na.norm(dim=-1, keepdim=True)
    nb = nb / nb.norm(dim=-1, keepdim=True)
    normal = na - nb
    normal = normal / normal.norm(dim=-1, keepdim=True)
    v_a, v_b = collide(trials.velocity_a, trials.velocity_b, normal)
    d = trials.direction
    normal_error = torch.stack([angle_deg(na, d), angle_deg(nb, -d)], dim=1)
    return CollisionResult(v_a, v_b, normal, rebound_angles(trials, v_a, v_b), normal_error, seconds)


def trajectories(trials: CollisionTrials, v_a: torch.Tensor, v_b: torch.Tensor, radius_a: torch.Tensor,
                 radius_b: torch.Tensor, duration: float = 1.0, samples: int = 2) -> dict[str, torch.Tensor]:
    """Centre paths of A and B around the contact (contact at the origin at t = 0).

    Returns ``before_a``, ``before_b`` (``t`` in [-duration, 0]) and ``after_a``,
    ``after_b`` (``t`` in [0, duration]), each ``(n, samples, 3)``.
    """
    t = torch.linspace(0.0, duration, samples, dtype=v_a.dtype)
    ca = -radius_a[:, None] * trials.direction
    cb = radius_b[:, None] * trials.direction
    path = lambda c, v, s: c[:, None] + s * t[None, :, None] * v[:, None]  # noqa: E731
    return {
        "before_a": path(ca, trials.velocity_a, -1.0).flip(1),
        "before_b": path(cb, trials.velocity_b, -1.0).flip(1),
        "after_a": path(ca, v_a, 1.0),
        "after_b": path(cb, v_b, 1.0),
    }


def train_sphere_field(arch: str = "ngp", radius: float = 0.5, steps: int = 400, batch: int = 2**14,
                       pool_size: int = 2**20, seed: int = 0,
                       progress: Callable[[int, float], None] | None = None,
                       **config_overrides: Any) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Fit a 3D hybrid field to the exact SDF of a sphere with the library's training loop.

    Parameters
    ----------
    arch
        ``ngp`` (hash grid, the default here), ``dense`` or ``triplane``, with the
        preset's settings (:meth:`~hnf_cli.fields.config.FieldConfig.preset`) and
        ``config_overrides`` (e.g. ``max_res=128``).
    radius
        Sphere radius (normalised units, inside [-1, 1]^3).
    steps, batch, pool_size, seed
        :class:`~hnf_cli.training.train.TrainConfig` settings (the pool is the
        library's mix of on-, near- and off-surface samples of the exact SDF).

    Returns
    -------
    tuple
        The trained :class:`~hnf_cli.fields.field.HybridField` (eval mode, frozen) and
        the training summary of :func:`~hnf_cli.training.train.train_sdf`.
    """
    from hnf_cli.fields.config import FieldConfig
    from hnf_cli.fields.field import HybridField
    from hnf_cli.geometry.sdf_samples import shape_pool
    from hnf_cli.geometry.shapes import Sphere
    from hnf_cli.training.train import TrainConfig, train_sdf

    config = TrainConfig(steps=steps, batch=batch, pool_size=pool_size, seed=seed).validated()
    pool = shape_pool(Sphere(radius), pool_size, config.holdout, seed)
    torch.manual_seed(seed)
    field = HybridField(FieldConfig.preset(arch, dim=3, **config_overrides))
    summary = train_sdf(field, pool, config, progress=progress)
    return field.eval().requires_grad_(False), summary


def sphere_normal_error(normal_fn: NormalFn, radius: float = 0.5, count: int = 2048, seed: int = 1) -> float:
    """Mean angle (degrees) of ``normal_fn`` from the exact normals at ``count``
    random points of the sphere's surface (for choosing an operator's sigma)."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.randn(count, 3, generator=gen, dtype=torch.float64)
    u = u / u.norm(dim=1, keepdim=True)
    return float(angle_deg(normal_fn((radius * u).float()).double(), u).mean())
