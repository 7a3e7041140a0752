"""A reference picture from a triangle mesh and the per-pixel errors against it.

:func:`cast_mesh_rays` finds first hits and barycentrically interpolated vertex normals;
:func:`pixel_angle_errors` and :func:`error_stats` compare the field's normals with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hnf_cli.errors import HnfError, HnfUsageError

MESH_BACKENDS: tuple[str, ...] = ("auto", "trimesh", "pcu")
"""Ray casters of :func:`cast_mesh_rays`."""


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
