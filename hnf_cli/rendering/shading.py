"""Unit normals to colours: a normal map, a Lambertian light, or the mirror reflection of a
procedural sky with a checker pattern (which shows normal noise most plainly).

Normals follow hnf's convention (outward = +grad of the SDF).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.rendering.camera import ORBIT_AXES, UP_AXES, Camera

Field = Callable[[torch.Tensor], torch.Tensor]
Progress = Callable[[int], object]
RGB = tuple[float, float, float]


SHADES: tuple[str, ...] = ("normals", "diffuse", "specular")
"""Shading modes of :func:`shade`."""


# --------------------------------------------------------------------------- normals


def field_normals(field: Field, points: torch.Tensor, method: str, settings: Any,
                  progress: Progress | None = None) -> np.ndarray:
    """Unit normals ``(N, 3)`` float64 at points of the field's frame by one operator.

    Parameters
    ----------
    method : str
        One of :data:`hnf_cli.methods.NORMAL_METHODS` (``ad``, ``fd``, ``gad``,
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


def check_shade(name: str) -> str:
    if name not in SHADES:
        raise HnfUsageError(f"unknown --shade {name!r}; choose one of: {', '.join(SHADES)}")
    return name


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
    first, second = ORBIT_AXES[up]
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
