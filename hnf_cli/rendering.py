"""Sphere-traced pictures of a field's zero level set, shaded with each operator's normals.

The work behind ``hnf render``, as plain functions over arrays and tensors:

- a pinhole camera on an orbit around a target (:func:`orbit_camera`), placed in the
  MESH frame (the checkpoint's source frame and units); :func:`fit_view` and
  :func:`fit_distance_to_points` find a target and distance that frame the field's surface;
- sphere tracing of the zero level set (:func:`sphere_trace`) in the field's normalised
  frame x_n = (x - center) * scale, bounded by the field's cube [-1, 1]^3, with a step
  scale below 1 (a neural SDF is not exactly a distance) and a safeguarded secant /
  false-position refinement of every hit to ``|f| <= tolerance``;
- shading of unit normals (:func:`shade`): a normal map, a Lambertian light, or the
  mirror reflection of a procedural sky with a checker pattern (which shows normal
  noise most plainly);
- a reference from a triangle mesh (:func:`cast_mesh_rays`): first hits and
  barycentrically interpolated vertex normals;
- per-pixel angle errors (:func:`pixel_angle_errors`) and one PNG with a labelled panel
  per picture and colour bars for the error panels (:func:`compose_figure`).

Pixels are numbered row-major from the top-left corner: pixel ``(row, col)`` is ray
``row * width + col``.  Normals follow hnf's convention (outward = +grad of the SDF).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError

Field = Callable[[torch.Tensor], torch.Tensor]
Progress = Callable[[int], object]
RGB = tuple[float, float, float]

SHADES: tuple[str, ...] = ("normals", "diffuse", "specular")
"""Shading modes of :func:`shade`."""
UP_AXES: tuple[str, ...] = ("x", "y", "z")
"""Axes of the mesh frame that can point up in the picture."""
MIN_RESOLUTION, MAX_RESOLUTION = 8, 4096
"""Accepted picture width / height, pixels."""
MESH_BACKENDS: tuple[str, ...] = ("auto", "trimesh", "pcu")
"""Ray casters of :func:`cast_mesh_rays`."""

# azimuth 0 looks from the first axis, positive azimuth turns towards the second one
_ORBIT_AXES = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}


# --------------------------------------------------------------------------- parsing


def parse_resolution(text: str | int) -> tuple[int, int]:
    """``"512"`` or ``"640x480"`` -> ``(width, height)`` in pixels.

    Raises
    ------
    HnfUsageError
        Not a number or ``WxH``, or a side outside [8, 4096].
    """
    raw = str(text).strip().lower()
    parts = raw.split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise HnfUsageError(f"--resolution {text!r} is not a size; give N (square) or WIDTHxHEIGHT, "
                            "e.g. 512 or 640x480") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2:
        raise HnfUsageError(f"--resolution {text!r} is not a size; give N or WIDTHxHEIGHT")
    for v in values:
        if not MIN_RESOLUTION <= v <= MAX_RESOLUTION:
            raise HnfUsageError(f"--resolution {text!r}: each side must be between {MIN_RESOLUTION} and "
                                f"{MAX_RESOLUTION} pixels")
    return values[0], values[1]


def parse_background(text: str) -> RGB | None:
    """A background colour: ``transparent`` (None), a matplotlib colour name, ``#rrggbb`` or ``r,g,b`` in [0, 1]."""
    raw = text.strip().lower()
    if raw in ("transparent", "none"):
        return None
    try:
        if "," in raw:
            rgb = tuple(float(v) for v in raw.split(","))
            if len(rgb) != 3 or not all(0.0 <= v <= 1.0 for v in rgb):
                raise ValueError
            return rgb  # type: ignore[return-value]
        from matplotlib.colors import to_rgb

        return tuple(float(v) for v in to_rgb(raw))  # type: ignore[return-value]
    except ValueError:
        raise HnfUsageError(f"--background {text!r} is not a colour; use transparent, a name (white, black), "
                            "#rrggbb or r,g,b in [0, 1]") from None


def check_fov(fov_deg: float) -> float:
    """Refuse a vertical field of view outside (0, 180) degrees."""
    if not (math.isfinite(fov_deg) and 0.0 < fov_deg < 180.0):
        raise HnfUsageError(f"--fov must be strictly between 0 and 180 degrees, got {fov_deg}")
    return float(fov_deg)


def check_shade(name: str) -> str:
    if name not in SHADES:
        raise HnfUsageError(f"unknown --shade {name!r}; choose one of: {', '.join(SHADES)}")
    return name


def up_vector(axis: str) -> np.ndarray:
    """Unit vector (3,) of the mesh-frame axis ``x``, ``y`` or ``z``."""
    if axis not in UP_AXES:
        raise HnfUsageError(f"unknown --up {axis!r}; choose one of: {', '.join(UP_AXES)}")
    out = np.zeros(3)
    out[UP_AXES.index(axis)] = 1.0
    return out


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in the mesh frame.

    Attributes
    ----------
    eye, target : np.ndarray, shape (3,)
        Camera position and the point it looks at (mesh frame, mesh units).
    up : np.ndarray, shape (3,)
        Up direction hint (need not be orthogonal to the view direction).
    fov_deg : float
        Vertical field of view, degrees.
    width, height : int
        Picture size, pixels.
    """

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov_deg: float
    width: int
    height: int

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit ``(forward, right, up)`` vectors (3,) of the image plane, right-handed."""
        forward = np.asarray(self.target, float) - np.asarray(self.eye, float)
        norm = np.linalg.norm(forward)
        if not norm > 0:
            raise HnfUsageError("the camera sits on its target; use a positive --distance")
        forward = forward / norm
        hint = np.asarray(self.up, float)
        right = np.cross(forward, hint)
        if np.linalg.norm(right) < 1e-6:  # looking straight along the up axis: any other axis will do
            hint = np.roll(hint, 1)
            right = np.cross(forward, hint)
        right = right / np.linalg.norm(right)
        return forward, right, np.cross(right, forward)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins and unit directions, each ``(height * width, 3)`` float64, mesh frame.

        Rays pass through pixel centres; pixel ``(row, col)`` is ray ``row * width + col``.
        """
        forward, right, up = self.basis()
        tan_half = math.tan(math.radians(self.fov_deg) / 2)
        aspect = self.width / self.height
        xs = ((np.arange(self.width) + 0.5) / self.width * 2 - 1) * tan_half * aspect
        ys = (1 - (np.arange(self.height) + 0.5) / self.height * 2) * tan_half
        gx, gy = np.meshgrid(xs, ys)
        dirs = forward[None] + gx.reshape(-1, 1) * right[None] + gy.reshape(-1, 1) * up[None]
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        origins = np.broadcast_to(np.asarray(self.eye, float), dirs.shape).copy()
        return origins, dirs

    def describe(self) -> dict[str, Any]:
        return {"eye": [float(v) for v in self.eye], "target": [float(v) for v in self.target],
                "up": [float(v) for v in self.up], "fov_deg": float(self.fov_deg),
                "width": int(self.width), "height": int(self.height)}


def orbit_camera(target: Sequence[float], distance: float, azimuth_deg: float, elevation_deg: float, *,
                 up: str = "y", fov_deg: float = 40.0, width: int = 512, height: int = 512) -> Camera:
    """A camera at ``distance`` from ``target`` (mesh units), looking at it.

    Parameters
    ----------
    target : sequence of 3 floats
        Look-at point, mesh frame.
    distance : float
        Eye-to-target distance, mesh units (> 0).
    azimuth_deg, elevation_deg : float
        Direction from the target to the eye, degrees.  With ``up = y``, azimuth 0 and
        elevation 0 put the eye on the +z side, azimuth 90 on the +x side (``up = z``:
        +x, then +y; ``up = x``: +y, then +z); elevation 90 looks straight down.
    up : {"x", "y", "z"}
        Mesh-frame axis that points up in the picture.
    fov_deg, width, height
        Vertical field of view (degrees) and picture size (pixels).
    """
    check_fov(fov_deg)
    if not (math.isfinite(distance) and distance > 0):
        raise HnfUsageError(f"--distance must be a positive length in mesh units, got {distance}")
    if not (math.isfinite(elevation_deg) and -90.0 <= elevation_deg <= 90.0):
        raise HnfUsageError(f"--elevation must be between -90 and 90 degrees, got {elevation_deg}")
    if not math.isfinite(azimuth_deg):
        raise HnfUsageError(f"--azimuth must be a finite angle in degrees, got {azimuth_deg}")
    up_vec = up_vector(up)
    first, second = _ORBIT_AXES[up]
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    direction = math.sin(el) * up_vec
    direction[first] += math.cos(el) * math.cos(az)
    direction[second] += math.cos(el) * math.sin(az)
    target = np.asarray(target, dtype=float)
    return Camera(eye=target + distance * direction, target=target, up=up_vec, fov_deg=fov_deg, width=width,
                  height=height)


def fit_distance(radius: float, fov_deg: float, width: int, height: int, margin: float = 1.05) -> float:
    """Distance (same unit as ``radius``) at which a ball of ``radius`` fills the narrower field of view."""
    tan_half = math.tan(math.radians(fov_deg) / 2)
    half = math.atan(tan_half * min(1.0, width / height))
    return margin * radius / math.sin(half)


@torch.no_grad()
def surface_samples(field: Field, *, resolution: int = 48, device: torch.device | str = "cpu",
                    chunk: int = 2**16) -> tuple[np.ndarray, float] | None:
    """Grid points inside or near a field's surface, normalised frame.

    Cell centres of a ``resolution^3`` grid over [-1, 1]^3 where ``f`` is below half a
    cell diagonal are kept.

    Returns
    -------
    (points, cell) : tuple of np.ndarray of shape (M, 3) and float, or None
        The kept cell centres and the cell size, or None when no cell is kept.
    """
    cell = 2.0 / resolution
    axis = torch.linspace(-1 + cell / 2, 1 - cell / 2, resolution, device=device)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).reshape(-1, 3)
    keep = []
    for start in range(0, len(grid), chunk):
        pts = grid[start:start + chunk]
        value = field(pts).reshape(-1)
        keep.append(pts[value < cell * math.sqrt(3) / 2])
    near = torch.cat(keep).cpu().double().numpy()
    if len(near) == 0:
        return None
    return near, cell


def fit_view(field: Field, center: Sequence[float], scale: float, *,
             device: torch.device | str = "cpu") -> tuple[np.ndarray, float, np.ndarray]:
    """Where the field's surface is, in the mesh frame and units.

    Returns
    -------
    target : np.ndarray, shape (3,)
        Centre of the bounding box of :func:`surface_samples` (the cube's centre when no
        surface is found), mapped with x = x_n / scale + center.
    radius : float
        Largest distance from ``target`` to a sample, plus one grid cell (the cube's half
        diagonal when no surface is found).
    points : np.ndarray, shape (M, 3)
        The samples, mesh frame (the cube's corners when no surface is found), for
        :func:`fit_distance_to_points`.
    """
    found = surface_samples(field, device=device)
    if found is None:
        near = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
        cell = 0.0
    else:
        near, cell = found
    target_n = (near.min(0) + near.max(0)) / 2
    radius_n = float(np.linalg.norm(near - target_n, axis=1).max()) + cell
    offset = np.asarray(center, dtype=float)
    return target_n / scale + offset, radius_n / scale, near / scale + offset


def fit_distance_to_points(points: np.ndarray, camera: Camera, margin: float = 1.04) -> float:
    """Smallest eye-to-target distance along ``camera``'s view direction that keeps ``points`` in the picture.

    Parameters
    ----------
    points : np.ndarray, shape (M, 3)
        Points to frame (mesh frame), e.g. the samples of :func:`fit_view`.
    camera : Camera
        Gives the target, the view direction, the field of view and the aspect ratio (its
        distance is ignored).
    margin : float
        Points end up within ``1 / margin`` of the picture's half-width and half-height.
    """
    forward, right, up = camera.basis()
    rel = np.asarray(points, dtype=float) - np.asarray(camera.target, dtype=float)
    along = rel @ forward  # towards the far side
    tan_v = math.tan(math.radians(camera.fov_deg) / 2)
    tan_h = tan_v * camera.width / camera.height
    need = along + margin * np.maximum(np.abs(rel @ right) / tan_h, np.abs(rel @ up) / tan_v)
    spread = float(np.linalg.norm(rel, axis=1).max())
    return float(max(need.max(), along.max() + 0.05 * spread, 1e-9))

def to_field_frame(origins: np.ndarray, directions: np.ndarray, center: Sequence[float], scale: float, *,
                   device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from the mesh frame to the field's normalised frame, float32 tensors (N, 3).

    Directions stay unit vectors, so a distance ``t`` along a ray in the field's frame
    is ``t / scale`` in mesh units.
    """
    o = (np.asarray(origins, dtype=np.float64) - np.asarray(center, dtype=np.float64)) * scale
    return (torch.from_numpy(o).float().to(device),
            torch.from_numpy(np.ascontiguousarray(directions, dtype=np.float64)).float().to(device))


# --------------------------------------------------------------------------- sphere tracing


@dataclass
class TraceResult:
    """Result of :func:`sphere_trace` for N rays (tensors on the rays' device).

    Attributes
    ----------
    hit : torch.Tensor, shape (N,), bool
        Whether the ray reached the zero level set inside the cube.
    t : torch.Tensor, shape (N,), float
        Distance along the ray to the hit (units of the traced frame); NaN on misses.
    points : torch.Tensor, shape (N, 3)
        Hit points (NaN on misses).
    sdf : torch.Tensor, shape (N,)
        Field value at the hit points (NaN on misses): ``|sdf| <= tolerance`` when converged.
    steps : torch.Tensor, shape (N,), int
        Field evaluations spent on each ray (tracing and refinement).
    converged : torch.Tensor, shape (N,), bool
        Hits whose refinement reached ``|sdf| <= tolerance`` (grazing near-misses may not).
    tolerance : float
        The refinement tolerance that was asked for.
    """

    hit: torch.Tensor
    t: torch.Tensor
    points: torch.Tensor
    sdf: torch.Tensor
    steps: torch.Tensor
    converged: torch.Tensor
    tolerance: float

    def stats(self) -> dict[str, Any]:
        hits = int(self.hit.sum())
        sdf = self.sdf[self.hit].abs()
        return {"rays": int(self.hit.numel()), "hits": hits,
                "unconverged_hits": int((self.hit & ~self.converged).sum()),
                "max_abs_sdf_at_hits": float(sdf.max()) if hits else float("nan"),
                "mean_steps": float(self.steps.float().mean()) if self.steps.numel() else 0.0,
                "tolerance": self.tolerance}


def ray_box(origins: torch.Tensor, directions: torch.Tensor, bound: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances ``(N,)`` of rays through the cube [-bound, bound]^3 (slab method).

    ``t_near`` is clamped at 0 (an eye inside the cube starts there); a ray that misses the
    cube gets ``t_near > t_far``.
    """
    safe = torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    inv = 1.0 / safe
    t0 = (-bound - origins) * inv
    t1 = (bound - origins) * inv
    t_near = torch.minimum(t0, t1).amax(dim=1).clamp_min(0.0)
    t_far = torch.maximum(t0, t1).amin(dim=1)
    return t_near, t_far


def _evaluate(field: Field, points: torch.Tensor, bound: float) -> torch.Tensor:
    value = field(points.clamp(-bound, bound))
    return value.reshape(-1).to(points.dtype)


@torch.no_grad()
def sphere_trace(field: Field, origins: torch.Tensor, directions: torch.Tensor, *, step_scale: float = 0.9,
                 hit_tolerance: float = 1e-3, tolerance: float = 1e-5, max_steps: int = 256,
                 refine_steps: int = 16, min_step: float = 1e-5, bound: float = 1.0, chunk: int = 2**16,
                 progress: Progress | None = None) -> TraceResult:
    """Sphere tracing of a field's zero level set, refined to the surface.

    Each ray marches ``t <- t + step_scale * max(f, min_step / step_scale)`` from where it
    enters the cube [-bound, bound]^3 until ``f < hit_tolerance`` (a hit) or it leaves the
    cube or runs out of ``max_steps`` (a miss).  Only the rays still marching are
    evaluated.  Each hit is then refined along its ray by at most ``refine_steps`` secant
    steps, switching to false position (Illinois variant) once a sign change brackets
    the root, until ``|f| <= tolerance``.

    Parameters
    ----------
    field : callable
        Maps points ``(M, 3)`` to values ``(M,)`` (a signed distance, negative inside).
    origins, directions : torch.Tensor, shape (N, 3)
        Rays in the field's frame; unit directions.
    step_scale : float
        Fraction of ``f`` stepped each time (< 1: a neural SDF over-estimates distance in places).
    hit_tolerance, tolerance : float
        Distance (field units) that stops the march, and the target ``|f|`` of the refinement.
    max_steps, refine_steps : int
        Field evaluations per ray for the march and for the refinement.
    min_step : float
        Smallest step, so rays that graze the surface still advance.
    bound : float
        Half-width of the cube the field is defined on.
    chunk : int
        Rays traced together (memory).
    progress : callable, optional
        Called after each chunk with the number of rays done.

    Returns
    -------
    TraceResult
    """
    if not 0 < step_scale <= 1:
        raise HnfUsageError(f"step_scale must lie in (0, 1], got {step_scale}")
    if not (0 < tolerance <= hit_tolerance):
        raise HnfUsageError(f"need 0 < tolerance <= hit_tolerance, got {tolerance} and {hit_tolerance}")
    if origins.shape != directions.shape or origins.ndim != 2 or origins.shape[1] != 3:
        raise HnfUsageError(f"rays need origins and directions of shape (N, 3), got {tuple(origins.shape)} "
                            f"and {tuple(directions.shape)}")
    if chunk < 1:
        raise HnfUsageError(f"chunk must be positive, got {chunk}")
    n = origins.shape[0]
    hit = torch.zeros(n, dtype=torch.bool, device=origins.device)
    conv = torch.zeros_like(hit)
    t_out = torch.full((n,), float("nan"), dtype=origins.dtype, device=origins.device)
    sdf_out = torch.full_like(t_out, float("nan"))
    steps_out = torch.zeros(n, dtype=torch.int32, device=origins.device)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        h, t, f, s, c = _trace_chunk(field, origins[start:stop], directions[start:stop], step_scale,
                                     hit_tolerance, tolerance, max_steps, refine_steps, min_step, bound)
        hit[start:stop], t_out[start:stop], sdf_out[start:stop], steps_out[start:stop], conv[start:stop] = h, t, f, s, c
        if progress is not None:
            progress(stop)
    points = origins + t_out[:, None] * directions
    return TraceResult(hit=hit, t=t_out, points=points, sdf=sdf_out, steps=steps_out, converged=conv,
                       tolerance=tolerance)


def _trace_chunk(field, o, d, step_scale, hit_tol, tol, max_steps, refine_steps, min_step, bound):
    n = o.shape[0]
    t_near, t_far = ray_box(o, d, bound)
    t = t_near.clone()
    t_prev = t.clone()
    f_prev = torch.full_like(t, float("inf"))
    f_hit = torch.full_like(t, float("nan"))
    hit = torch.zeros(n, dtype=torch.bool, device=o.device)
    steps = torch.zeros(n, dtype=torch.int32, device=o.device)
    idx = torch.nonzero(t_near < t_far).squeeze(1)
    for _ in range(max_steps):
        if idx.numel() == 0:
            break
        ti = t[idx]
        f = _evaluate(field, o[idx] + ti[:, None] * d[idx], bound)
        steps[idx] += 1
        is_hit = f < hit_tol
        hit[idx[is_hit]] = True
        f_hit[idx[is_hit]] = f[is_hit]
        rest = idx[~is_hit]
        f_rest = f[~is_hit]
        t_prev[rest] = ti[~is_hit]
        f_prev[rest] = f_rest
        t_next = ti[~is_hit] + step_scale * f_rest.clamp_min(min_step / step_scale)
        t[rest] = t_next
        idx = rest[t_next <= t_far[rest]]  # NaN values fail this test: a miss
    # ---- refinement of the hits along their rays
    hi = torch.nonzero(hit).squeeze(1)
    converged = torch.zeros_like(hit)
    if hi.numel() == 0:
        return hit, torch.full_like(t, float("nan")), f_hit, steps, converged
    oo, dd, lo_t, hi_t = o[hi], d[hi], t_near[hi], t_far[hi]
    a, fa = t_prev[hi], f_prev[hi]
    b, fb = t[hi], f_hit[hi]
    ga, gb = fa.clone(), fb.clone()  # working values of false position (Illinois halves them)
    last = torch.zeros_like(a, dtype=torch.int8)  # +1: b moved last, -1: a moved last (bracketed)
    best_t, best_f = b.clone(), fb.clone()  # the sample with the smallest |f| so far
    # entering the cube inside the surface (no outside sample): the hit is the cube face
    clipped = (fb < 0) & ~torch.isfinite(fa)
    for _ in range(refine_steps):
        sel = torch.nonzero((best_f.abs() > tol) & ~clipped).squeeze(1)
        if sel.numel() == 0:
            break
        sa, sb, sfa, sfb, sga, sgb = a[sel], b[sel], fa[sel], fb[sel], ga[sel], gb[sel]
        bracket = (sfb < 0) & (sfa > 0) & torch.isfinite(sfa)
        denom = sgb - sga
        secant = sb - sgb * (sb - sa) / denom
        ok = torch.isfinite(secant) & (denom < 0)
        t_new = torch.where(ok, secant, sb + sfb)  # fallback assumes slope -1 (a true distance)
        # unbracketed steps stay close to the last point; bracketed ones stay inside the bracket
        reach = 8 * hit_tol
        t_new = torch.where(bracket, t_new, torch.minimum(torch.maximum(t_new, sb - reach), sb + reach))
        inside = (t_new > torch.minimum(sa, sb)) & (t_new < torch.maximum(sa, sb))
        t_new = torch.where(bracket & ~inside, 0.5 * (sa + sb), t_new)
        t_new = torch.minimum(torch.maximum(t_new, lo_t[sel]), hi_t[sel])
        fn = _evaluate(field, oo[sel] + t_new[:, None] * dd[sel], bound)
        steps[hi[sel]] += 1
        better = fn.abs() < best_f[sel].abs()
        best_t[sel[better]], best_f[sel[better]] = t_new[better], fn[better]
        lst = last[sel]
        # bracketed (a outside, b inside): replace the endpoint of the same sign; Illinois:
        # halve the working value of the other endpoint when it stays twice in a row
        neg = bracket & (fn < 0)
        pos = bracket & ~(fn < 0)
        na, nfa, nga = sa.clone(), sfa.clone(), sga.clone()
        nb, nfb, ngb = sb.clone(), sfb.clone(), sgb.clone()
        nlst = lst.clone()
        nb[neg], nfb[neg], ngb[neg] = t_new[neg], fn[neg], fn[neg]
        nga[neg & (lst == 1)] *= 0.5
        nlst[neg] = 1
        na[pos], nfa[pos], nga[pos] = t_new[pos], fn[pos], fn[pos]
        ngb[pos & (lst == -1)] *= 0.5
        nlst[pos] = -1
        # unbracketed: plain secant on the two latest points (a sign change makes a bracket)
        free = ~bracket
        na[free], nfa[free], nga[free] = sb[free], sfb[free], sfb[free]
        nb[free], nfb[free], ngb[free] = t_new[free], fn[free], fn[free]
        nlst[free] = 0
        a[sel], fa[sel], ga[sel], b[sel], fb[sel], gb[sel], last[sel] = na, nfa, nga, nb, nfb, ngb, nlst
    t_all = torch.full_like(t, float("nan"))
    t_all[hi] = best_t
    f_hit[hi] = best_f
    converged[hi] = (best_f.abs() <= tol) | clipped
    return hit, t_all, f_hit, steps, converged


# --------------------------------------------------------------------------- normals


def field_normals(field: Field, points: torch.Tensor, method: str, settings: Any,
                  progress: Progress | None = None) -> np.ndarray:
    """Unit normals ``(N, 3)`` float64 at points of the field's frame by one operator.

    Parameters
    ----------
    method : str
        One of :data:`hnf_cli.evaluation.evaluate.NORMAL_METHODS` (``ad``, ``fd``, ``gad``,
        ``sfd``, ``sfd256``, ``polyfit``), called through :func:`hnf_cli.operators.gradient`.
    settings : MethodSettings
        Lengths (normalised frame), ``k``, sampler, degree, seed and chunk of the operators
        (:class:`hnf_cli.evaluation.evaluate.MethodSettings`).

    Returns
    -------
    np.ndarray, shape (N, 3)
        ``grad / |grad|``; a zero or non-finite gradient gives NaN.
    """
    from hnf_cli.evaluation.evaluate import normal_gradient

    if len(points) == 0:
        return np.zeros((0, 3))
    grad = normal_gradient(field, points, method, settings.value(method), settings, progress)
    g = grad.detach().double().cpu().numpy()
    length = np.linalg.norm(g, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((length > 0) & np.isfinite(length), g / length, np.nan)


# --------------------------------------------------------------------------- shading


def shade_normal_map(normals: np.ndarray) -> np.ndarray:
    """Normal map: RGB ``(N, 3)`` in [0, 1] = ``(n + 1) / 2`` of mesh-frame unit normals; NaN -> grey."""
    n = np.asarray(normals, dtype=np.float64)
    rgb = np.clip((n + 1) / 2, 0, 1)
    rgb[~np.isfinite(n).all(axis=1)] = 0.5
    return rgb


def decode_normal_map(rgb: np.ndarray) -> np.ndarray:
    """Unit normals ``(N, 3)`` from normal-map colours (floats in [0, 1] or uint8)."""
    c = np.asarray(rgb)
    c = c / 255.0 if c.dtype == np.uint8 else c.astype(np.float64)
    n = c[..., :3] * 2 - 1
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def headlight(camera: Camera) -> np.ndarray:
    """Unit direction (3,) towards the light of the diffuse shading: behind the camera, up and to the left."""
    forward, right, up = camera.basis()
    light = -forward + 0.7 * up - 0.5 * right
    return light / np.linalg.norm(light)


def shade_diffuse(normals: np.ndarray, light: np.ndarray, *, albedo: RGB = (0.82, 0.80, 0.76),
                  ambient: float = 0.12) -> np.ndarray:
    """Lambertian shading: ``albedo * (ambient + (1 - ambient) * max(n . l, 0))``, RGB ``(N, 3)``.

    ``light`` (3,) points from the surface towards the light; NaN normals get the ambient term.
    """
    n = np.nan_to_num(np.asarray(normals, dtype=np.float64))
    cos = np.clip(n @ np.asarray(light, dtype=np.float64), 0.0, 1.0)
    return np.asarray(albedo)[None] * (ambient + (1 - ambient) * cos)[:, None]


def environment(directions: np.ndarray, up: str = "y", *, tiles: int = 8) -> np.ndarray:
    """A procedural sky, RGB ``(N, 3)`` seen along unit ``directions`` (N, 3), mesh frame.

    A blue sky above the horizon and a brown ground below it (around the ``up`` axis),
    with a checker of ``tiles`` x ``tiles / 2`` squares in longitude / latitude, whose
    straight edges make distortions of a mirror reflection (normal noise) easy to see.
    """
    d = np.asarray(directions, dtype=np.float64)
    first, second = _ORBIT_AXES[up]
    k = UP_AXES.index(up)
    elev = np.arcsin(np.clip(d[:, k], -1, 1))
    azim = np.arctan2(d[:, second], d[:, first])
    h = np.clip(elev / (np.pi / 2), -1, 1)[:, None]
    horizon, zenith = np.array([0.93, 0.95, 1.0]), np.array([0.20, 0.42, 0.82])
    ground_near, ground_far = np.array([0.55, 0.47, 0.38]), np.array([0.22, 0.18, 0.14])
    sky = horizon + (zenith - horizon) * np.sqrt(np.clip(h, 0, 1))
    ground = ground_near + (ground_far - ground_near) * np.sqrt(np.clip(-h, 0, 1))
    base = np.where(h >= 0, sky, ground)
    u = np.floor((azim + np.pi) / (2 * np.pi) * tiles)
    v = np.floor((elev + np.pi / 2) / np.pi * (tiles // 2))
    checker = ((u + v) % 2)[:, None]
    return base * (0.62 + 0.38 * checker)


def shade_specular(normals: np.ndarray, view: np.ndarray, light: np.ndarray, *, up: str = "y",
                   mirror: float = 0.85) -> np.ndarray:
    """Mirror reflection of :func:`environment` mixed with a little diffuse light, RGB ``(N, 3)``.

    ``view`` (N, 3) are the unit ray directions (camera to surface); the reflected direction
    ``r = v - 2 (v . n) n`` turns twice as fast as the normal, so normal noise shows plainly.
    """
    n = np.nan_to_num(np.asarray(normals, dtype=np.float64))
    v = np.asarray(view, dtype=np.float64)
    r = v - 2 * np.einsum("ij,ij->i", v, n)[:, None] * n
    r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
    diffuse = shade_diffuse(normals, light, albedo=(0.9, 0.9, 0.9), ambient=0.2)
    out = mirror * environment(r, up) + (1 - mirror) * diffuse
    out[~np.isfinite(np.asarray(normals)).all(axis=1)] = 0.5
    return out


def shade(normals: np.ndarray, mode: str, *, camera: Camera, view: np.ndarray | None = None,
          up: str = "y") -> np.ndarray:
    """RGB ``(N, 3)`` in [0, 1] of unit normals ``(N, 3)`` (mesh frame) by ``mode`` of :data:`SHADES`.

    ``view`` (N, 3) holds the unit directions of the rays that hit the points (needed by
    ``specular``); ``camera`` places the light of ``diffuse`` and ``specular``.
    """
    check_shade(mode)
    if mode == "normals":
        return shade_normal_map(normals)
    light = headlight(camera)
    if mode == "diffuse":
        return shade_diffuse(normals, light)
    if view is None:
        raise HnfUsageError("specular shading needs the view directions")
    return np.clip(shade_specular(normals, view, light, up=up), 0, 1)


def to_image(values: np.ndarray, hit: np.ndarray, width: int, height: int,
             background: RGB | None = (1.0, 1.0, 1.0)) -> np.ndarray:
    """Scatter per-hit colours into an RGBA picture ``(height, width, 4)`` float in [0, 1].

    Parameters
    ----------
    values : np.ndarray, shape (H, 3)
        Colours of the hit pixels, in pixel order.
    hit : np.ndarray, shape (height * width,), bool
        Which pixels are hit.
    background : (r, g, b) or None
        Colour of the other pixels; None makes them transparent.
    """
    img = np.zeros((height * width, 4))
    if background is not None:
        img[:, :3] = background
        img[:, 3] = 1.0
    img[hit, :3] = values
    img[hit, 3] = 1.0
    return img.reshape(height, width, 4)


# --------------------------------------------------------------------------- mesh reference


@dataclass
class MeshHits:
    """First hits of N rays on a triangle mesh.

    Attributes
    ----------
    hit : np.ndarray, shape (N,), bool
    t : np.ndarray, shape (N,)
        Distance along each ray (units of the rays' frame); NaN on misses.
    normals : np.ndarray, shape (N, 3)
        Unit outward normals at the hits, interpolated barycentrically from the vertex
        normals; NaN on misses.
    face : np.ndarray, shape (N,), int
        Triangle hit, -1 on misses.
    backend : str
        Ray caster used.
    """

    hit: np.ndarray
    t: np.ndarray
    normals: np.ndarray
    face: np.ndarray
    backend: str


def _have_embree_for_trimesh() -> bool:
    try:
        import embreex  # noqa: F401
    except ImportError:
        return False
    return True


def _have_rtree() -> bool:
    try:
        import rtree  # noqa: F401
    except ImportError:
        return False
    return True


def cast_mesh_rays(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray, *,
                   backend: str = "auto", vertex_normals: np.ndarray | None = None) -> MeshHits:
    """First intersections of rays with a triangle mesh and its interpolated vertex normals.

    Parameters
    ----------
    vertices : np.ndarray, shape (V, 3)
    faces : np.ndarray, shape (F, 3), int
    origins, directions : np.ndarray, shape (N, 3)
        Rays in the mesh's frame; unit directions.
    backend : {"auto", "trimesh", "pcu"}
        ``trimesh``: trimesh's ray module (embree when ``embreex`` is installed, else its
        triangle intersector, which needs ``rtree``); ``pcu``: point-cloud-utils' ray
        caster (embree, bundled with that hnf dependency).  ``auto``: trimesh with
        embree if present, else point-cloud-utils, else trimesh's triangle intersector.
    vertex_normals : np.ndarray, shape (V, 3), optional
        Unit outward vertex normals; libigl's area-weighted ones by default (as the ground
        truth of ``hnf evaluate``).

    Returns
    -------
    MeshHits
    """
    from hnf_cli.evaluation.ground_truth import interpolate_vertex_values
    from hnf_cli.evaluation.ground_truth import vertex_normals as area_vertex_normals
    from hnf_cli.geometry.mesh import check_mesh_arrays

    V, F = check_mesh_arrays(vertices, faces)
    o = np.ascontiguousarray(origins, dtype=np.float64)
    d = np.ascontiguousarray(directions, dtype=np.float64)
    if backend not in MESH_BACKENDS:
        raise HnfUsageError(f"unknown mesh ray caster {backend!r}; choose one of: {', '.join(MESH_BACKENDS)}")
    if backend == "auto":
        backend = "trimesh" if _have_embree_for_trimesh() else "pcu"
        if backend == "pcu":
            try:
                import point_cloud_utils  # noqa: F401
            except ImportError:
                backend = "trimesh"
    n = len(o)
    if backend == "pcu":
        import point_cloud_utils as pcu

        face, bary, t = pcu.ray_mesh_intersection(V, F.astype(np.int32), o, d)
        face = np.asarray(face, dtype=np.int64)
        bary = np.asarray(bary, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        hit = (face >= 0) & np.isfinite(t)
    else:
        import trimesh

        if not _have_embree_for_trimesh() and not _have_rtree():
            raise HnfError("trimesh's ray casting needs the rtree package (pip install rtree) or embreex; "
                           "or use the pcu ray caster")
        mesh = trimesh.Trimesh(V, F, process=False)
        tri, ray, loc = mesh.ray.intersects_id(o, d, multiple_hits=False, return_locations=True)
        tri, ray, loc = np.asarray(tri, dtype=np.int64), np.asarray(ray, dtype=np.int64), np.asarray(loc)
        dist = np.einsum("ij,ij->i", loc - o[ray], d[ray]) if len(ray) else np.zeros(0)
        # keep the nearest hit of each ray (the triangle intersector may report several)
        order = np.lexsort((dist, ray))
        tri, ray, loc, dist = tri[order], ray[order], loc[order], dist[order]
        first = np.ones(len(ray), dtype=bool)
        first[1:] = ray[1:] != ray[:-1]
        tri, ray, loc, dist = tri[first], ray[first], loc[first], dist[first]
        face = np.full(n, -1, dtype=np.int64)
        t = np.full(n, np.inf)
        bary = np.zeros((n, 3))
        face[ray], t[ray] = tri, dist
        if len(ray):
            bary[ray] = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], loc)
        hit = face >= 0
    if vertex_normals is None:
        vertex_normals = area_vertex_normals(V, F)
    normals = np.full((n, 3), np.nan)
    if hit.any():
        nrm = interpolate_vertex_values(np.nan_to_num(vertex_normals), F, face[hit], bary[hit])
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            normals[hit] = np.where(length > 0, nrm / length, np.nan)
    return MeshHits(hit=hit, t=np.where(hit, t, np.nan), normals=normals, face=np.where(hit, face, -1),
                    backend=backend)


# --------------------------------------------------------------------------- errors


def pixel_angle_errors(normals: np.ndarray, reference: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Angle (degrees) between per-pixel normals and reference normals, NaN where not ``valid``.

    Parameters
    ----------
    normals, reference : np.ndarray, shape (P, 3)
        Per-pixel normals (any length; NaN where unknown).
    valid : np.ndarray, shape (P,), bool
        Pixels to compare (both hit, same surface).

    Returns
    -------
    np.ndarray, shape (P,), degrees in [0, 180]
        Sign-sensitive (a flipped normal is 180; an invalid prediction counts 180, as in
        :func:`hnf_cli.evaluation.metrics.angle_errors_deg`).
    """
    from hnf_cli.evaluation.metrics import angle_errors_deg

    out = np.full(len(valid), np.nan)
    if valid.any():
        out[valid] = angle_errors_deg(np.asarray(normals)[valid], np.asarray(reference)[valid])
    return out


def compared_pixels(field_hit: np.ndarray, field_t: np.ndarray, mesh: MeshHits, depth_tolerance: float) -> np.ndarray:
    """Pixels where the field and the mesh show the same surface: both hit, depths within ``depth_tolerance``.

    ``field_t`` and ``mesh.t`` must be in the same unit (mesh units).  Pixels where one
    of them hits and the other does not, or where they hit different parts (silhouettes,
    a part the field misses), are left out of the error statistics.
    """
    both = np.asarray(field_hit) & mesh.hit
    with np.errstate(invalid="ignore"):
        return both & (np.abs(np.asarray(field_t) - mesh.t) <= depth_tolerance)


def error_stats(errors: np.ndarray) -> dict[str, float | int]:
    """Mean, median, 95th percentile (degrees) and count of the finite per-pixel errors."""
    e = errors[np.isfinite(errors)]
    if len(e) == 0:
        return {"mean_error_deg": float("nan"), "median_error_deg": float("nan"), "p95_error_deg": float("nan"),
                "pixels_compared": 0}
    return {"mean_error_deg": float(e.mean()), "median_error_deg": float(np.median(e)),
            "p95_error_deg": float(np.percentile(e, 95)), "pixels_compared": int(len(e))}


# --------------------------------------------------------------------------- figure


@dataclass
class Panel:
    """One picture of the figure.

    Attributes
    ----------
    title : str
        Label above the picture.
    image : np.ndarray, shape (H, W, 4)
        RGBA in [0, 1] (a shaded picture), or None for an error panel.
    errors : np.ndarray, shape (H, W)
        Per-pixel angle errors in degrees (NaN where not compared), for an error panel.
    mask : np.ndarray, shape (H, W), bool
        Error panels: pixels where the field shows a surface (the NaN errors among them
        are drawn grey, as not compared).
    vmax : float
        Top of the error colour scale, degrees.
    text : str
        A text-only panel (settings), when neither ``image`` nor ``errors`` is given.
    """

    title: str = ""
    image: np.ndarray | None = None
    errors: np.ndarray | None = None
    mask: np.ndarray | None = None
    vmax: float = 10.0
    text: str = ""


def error_image(panel: Panel, background: RGB | None, cmap: str = "inferno") -> np.ndarray:
    """RGBA ``(H, W, 4)`` of an error panel: colour-mapped errors, grey where the field hit but nothing was compared."""
    import matplotlib

    errors = np.asarray(panel.errors, dtype=np.float64)
    h, w = errors.shape
    img = np.zeros((h, w, 4))
    if background is not None:
        img[..., :3] = background
        img[..., 3] = 1
    mask = np.zeros((h, w), bool) if panel.mask is None else np.asarray(panel.mask, bool)
    img[mask] = (0.62, 0.62, 0.62, 1.0)
    finite = np.isfinite(errors)
    colours = matplotlib.colormaps[cmap](np.clip(np.where(finite, errors, 0) / panel.vmax, 0, 1))
    img[finite] = colours[finite]
    return img


def compose_figure(rows: Sequence[Sequence[Panel | None]], path: str | Path, *,
                   background: RGB | None = (1.0, 1.0, 1.0), dpi: int = 100, cmap: str = "inferno") -> None:
    """Draw panels in a grid, pixel for pixel, with titles and colour bars; save as PNG.

    Parameters
    ----------
    rows : sequence of sequences of Panel or None
        Grid of panels (None leaves a cell empty); every picture has the same size.
    path : str or Path
        PNG file to write (the format does not depend on the suffix).
    background : (r, g, b) or None
        Figure and picture background; None saves a transparent PNG.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    pictures = [p for row in rows for p in row if p is not None and (p.image is not None or p.errors is not None)]
    if not pictures:
        raise HnfError("internal error: a figure needs at least one picture")
    first = pictures[0].image if pictures[0].image is not None else pictures[0].errors
    ph, pw = first.shape[:2]
    ncols = max(len(row) for row in rows)
    font = float(np.clip(pw / 26, 7, 13))
    pad, title_h = 8, int(font * 2.4)
    cbar_h = int(font * 4.2)
    has_bar = [any(p is not None and p.errors is not None for p in row) for row in rows]
    row_h = [title_h + ph + (cbar_h if bar else 0) + pad for bar in has_bar]
    fig_w, fig_h = ncols * pw + (ncols + 1) * pad, sum(row_h) + pad
    colour = "none" if background is None else background
    text_colour = "black" if background is None or sum(background) > 1.5 else "white"
    fig = Figure(figsize=(fig_w / dpi, fig_h / dpi), dpi=dpi, facecolor=colour)
    FigureCanvasAgg(fig)
    top = fig_h - pad
    for row, height in zip(rows, row_h):
        for j, panel in enumerate(row):
            if panel is None:
                continue
            left = pad + j * (pw + pad)
            bottom = top - title_h - ph
            ax = fig.add_axes((left / fig_w, bottom / fig_h, pw / fig_w, ph / fig_h))
            ax.set_axis_off()
            if panel.image is None and panel.errors is None:
                ax.text(0.02, 0.98, panel.text, va="top", ha="left", fontsize=font * 0.85, color=text_colour,
                        family="monospace", transform=ax.transAxes)
                continue
            img = panel.image if panel.image is not None else error_image(panel, background, cmap)
            ax.imshow(img, interpolation="nearest", aspect="equal")
            ax.set_xlim(-0.5, pw - 0.5)
            ax.set_ylim(ph - 0.5, -0.5)
            # font sizes are in points (1/72 inch); a character is about 0.6 em wide
            fit = min(font, pw / (0.62 * max(len(panel.title), 1)) * 72 / dpi)
            fig.text((left + pw / 2) / fig_w, (bottom + ph + title_h * 0.35) / fig_h, panel.title, ha="center",
                     va="bottom", fontsize=fit, color=text_colour)
            if panel.errors is not None:
                cax = fig.add_axes(((left + 0.1 * pw) / fig_w, (bottom - cbar_h * 0.42) / fig_h, 0.8 * pw / fig_w,
                                    cbar_h * 0.2 / fig_h))
                bar_ = fig.colorbar(ScalarMappable(norm=Normalize(0, panel.vmax), cmap=cmap), cax=cax,
                                    orientation="horizontal", extend="max")
                bar_.ax.tick_params(labelsize=font * 0.75, colors=text_colour, length=2)
                bar_.outline.set_edgecolor(text_colour)
                bar_.set_label("angle error (deg)", fontsize=font * 0.75, color=text_colour, labelpad=1)
        top -= height
    fig.savefig(str(path), format="png", dpi=dpi, facecolor=colour, transparent=background is None)
