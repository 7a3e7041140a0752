"""A pinhole camera on an orbit, in the mesh frame, and the view that frames a field's surface.

:func:`orbit_camera` places the camera; :func:`fit_view` and :func:`fit_distance_to_points` find a
target and distance that frame the field's surface; :func:`to_field_frame` maps rays to the field's
normalised frame. Pixels are numbered row-major from the top-left corner.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfUsageError

Field = Callable[[torch.Tensor], torch.Tensor]

UP_AXES: tuple[str, ...] = ("x", "y", "z")
"""Axes of the mesh frame that can point up in the picture."""
MIN_RESOLUTION, MAX_RESOLUTION = 8, 4096
"""Accepted picture width / height, pixels."""

# azimuth 0 looks from the first axis, positive azimuth turns towards the second one
ORBIT_AXES = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}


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


def check_fov(fov_deg: float) -> float:
    """Refuse a vertical field of view outside (0, 180) degrees."""
    if not (math.isfinite(fov_deg) and 0.0 < fov_deg < 180.0):
        raise HnfUsageError(f"--fov must be strictly between 0 and 180 degrees, got {fov_deg}")
    return float(fov_deg)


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
    first, second = ORBIT_AXES[up]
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
