"""Analytic shapes with exact signed distance, normals and mean curvature.

Sign convention everywhere in hnf: the SDF is negative inside, the outward normal is
+grad(SDF), and a sphere of radius r has mean curvature H = +1/r.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch

from hnf_cli.errors import HnfUsageError

SHAPES = ("sphere", "torus")


@dataclass(frozen=True)
class Sphere:
    """Sphere of ``radius`` centred at the origin (a circle in 2D)."""

    radius: float = 0.5
    name: str = "sphere"

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        return x.norm(dim=-1) - self.radius

    def normals(self, x: torch.Tensor) -> torch.Tensor:
        return x / x.norm(dim=-1, keepdim=True)

    def mean_curvature(self, x: torch.Tensor) -> torch.Tensor:
        """Mean curvature of the level set through x (3D: 1/|x|)."""
        return 1.0 / x.norm(dim=-1)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        return self.normals(x) * self.radius

    def params(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if k != "name"}


@dataclass(frozen=True)
class Torus:
    """Torus around the z axis: tube radius ``minor`` at distance ``major`` from the axis."""

    major: float = 0.55
    minor: float = 0.25
    name: str = "torus"

    def _ring(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rho = x[..., :2].norm(dim=-1)
        return rho, torch.stack([rho - self.major, x[..., 2]], dim=-1)

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        return self._ring(x)[1].norm(dim=-1) - self.minor

    def normals(self, x: torch.Tensor) -> torch.Tensor:
        rho, q = self._ring(x)
        qn = q / q.norm(dim=-1, keepdim=True)
        radial = x[..., :2] / rho.unsqueeze(-1)
        return torch.cat([radial * qn[..., :1], qn[..., 1:]], dim=-1)

    def mean_curvature(self, x: torch.Tensor) -> torch.Tensor:
        """H = (R + 2 d cos v) / (2 d (R + d cos v)) on the level set at tube distance d."""
        rho, q = self._ring(x)
        d = q.norm(dim=-1)
        cos_v = q[..., 0] / d
        return (self.major + 2 * d * cos_v) / (2 * d * (self.major + d * cos_v))

    def project(self, x: torch.Tensor) -> torch.Tensor:
        return x - self.sdf(x).unsqueeze(-1) * self.normals(x)

    def params(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if k != "name"}


SHAPE_BOUNDS = {"sphere": {"radius": (0.1, 1.0)}, "torus": {"major": (0.1, 0.95), "minor": (0.05, 0.45)}}
"""Accepted range (low, high) of each shape parameter, in the units of the normalised cube
[-1, 1]^m that analytic fields are fitted in. The surface must lie inside the cube (sphere
radius <= 1; torus major + minor <= 1) and be a ring torus (minor < major); the lower ends
keep its area above about 0.1, where :func:`sample_shape_surface`'s shell sampling of the
whole cube still takes seconds (a sphere of radius 0.05 took 14 s for 20000 samples on a
loaded machine; an absurd radius such as 1e308 would sample forever)."""


def make_shape(name: str, **params: Any) -> Sphere | Torus:
    """Build an analytic shape by name (``sphere`` or ``torus``), its parameters checked against
    :data:`SHAPE_BOUNDS` (an :class:`HnfUsageError` naming the parameter otherwise)."""
    import math

    if not isinstance(name, str) or name not in SHAPE_BOUNDS:
        raise HnfUsageError(f"unknown shape {str(name)[:40]!r}; choose one of {', '.join(SHAPES)}")
    bounds = SHAPE_BOUNDS[name]
    for key, value in params.items():
        if key not in bounds:
            raise HnfUsageError(f"shape {name} has no parameter {str(key)[:40]!r}; it takes {', '.join(bounds)}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise HnfUsageError(f"shape {name} parameter {key} must be a finite number, got {repr(value)[:40]}")
        low, high = bounds[key]
        if not low <= value <= high:
            raise HnfUsageError(f"shape {name} parameter {key} = {value:.6g} is outside {low:g}..{high:g} (units of "
                                "the normalised cube [-1, 1])")
    values = {key: float(value) for key, value in params.items()}
    shape = Sphere(**values) if name == "sphere" else Torus(**values)
    if isinstance(shape, Torus) and not (shape.minor < shape.major and shape.major + shape.minor <= 1.0):
        raise HnfUsageError(f"shape torus needs minor < major and major + minor <= 1 (a ring torus inside the "
                            f"normalised cube), got major {shape.major:.6g}, minor {shape.minor:.6g}")
    return shape


def sample_shape_surface(shape: Sphere | Torus, count: int, generator: torch.Generator, dim: int = 3) -> torch.Tensor:
    """About-uniform surface samples: uniform points in a thin shell, projected on the surface."""
    out = []
    have = 0
    while have < count:
        x = torch.rand(4 * count, dim, generator=generator, dtype=torch.float64) * 2 - 1
        x = x[shape.sdf(x).abs() < 0.02]
        out.append(shape.project(x))
        have += len(x)
    return torch.cat(out)[:count]
