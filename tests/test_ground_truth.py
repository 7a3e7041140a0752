"""Tests of hnf_cli.evaluation.ground_truth on analytic shapes and shared meshes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.evaluation import ground_truth as gtmod
from hnf_cli.evaluation.ground_truth import (
    cached_mesh_ground_truth,
    default_cache_dir,
    load_mesh_arrays,
    mesh_ground_truth,
    sample_surface,
    vertex_mean_curvature,
    vertex_normals,
)

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def torus_mesh(R: float = 1.0, r: float = 0.6, nu: int = 96, nv: int = 64):
    """Closed parametric torus, faces wound so normals point outward."""
    u = np.arange(nu) * 2 * np.pi / nu
    v = np.arange(nv) * 2 * np.pi / nv
    uu, vv = np.meshgrid(u, v, indexing="ij")
    ring = R + r * np.cos(vv)
    verts = np.stack([ring * np.cos(uu), ring * np.sin(uu), r * np.sin(vv)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return verts, faces


def torus_mean_curvature(points, R, r):
    """Analytic mean curvature (average of principal curvatures, outward normal)."""
    rho = np.hypot(points[:, 0], points[:, 1])
    cos_v = (rho - R) / r
    return (R + 2 * r * cos_v) / (2 * r * (R + r * cos_v))


def test_sphere_normals_and_curvature(sphere):
    V, F = sphere
    gt = mesh_ground_truth(V, F, n_samples=20000, seed=1)
    assert gt["points"].shape == (20000, 3) and gt["normals"].shape == (20000, 3)
    assert gt["mean_curvature"].shape == (20000,) and gt["face_index"].dtype == np.int64
    np.testing.assert_allclose(np.linalg.norm(gt["normals"], axis=1), 1.0, atol=1e-12)
    radial = gt["points"] / np.linalg.norm(gt["points"], axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.sum(radial * gt["normals"], 1), -1, 1)))
    assert angle.max() < 1.0
    # +1/r with outward normals: a sphere of radius 0.5 has H = +2
    assert abs(gt["mean_curvature"].mean() - 2.0) < 0.02
    np.testing.assert_allclose(gt["mean_curvature"], 2.0, rtol=0.03)


def test_sphere_vertex_values(sphere):
    V, F = sphere
    n = vertex_normals(V, F)
    np.testing.assert_allclose(np.sum(n * V, 1) / np.linalg.norm(V, axis=1), 1.0, atol=1e-4)
    np.testing.assert_allclose(vertex_mean_curvature(V, F), 2.0, rtol=0.01)


def test_inverted_winding_still_outward(sphere):
    V, F = sphere
    gt = mesh_ground_truth(V, F[:, ::-1], n_samples=2000)
    assert np.all(np.sum(gt["normals"] * gt["points"], 1) > 0)
    np.testing.assert_allclose(gt["mean_curvature"], 2.0, rtol=0.03)


def test_samples_lie_on_mesh(sphere):
    V, F = sphere
    points, face_index, bary = sample_surface(V, F, 3000, seed=2)
    assert np.all(bary >= 0) and np.allclose(bary.sum(1), 1.0)
    tri = V[F[face_index]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    np.testing.assert_allclose(np.sum((points - tri[:, 0]) * normal, 1), 0.0, atol=1e-12)
    import igl

    sq_dist, _, _ = igl.point_mesh_squared_distance(points, V, F)
    assert np.sqrt(sq_dist.max()) < 1e-9


def test_sampling_is_area_weighted_and_reproducible():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0], [3, 0, 0], [0, 3, 0]], float)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    p1, f1, _ = sample_surface(V, F, 20000, seed=5)
    p2, f2, _ = sample_surface(V, F, 20000, seed=5)
    np.testing.assert_array_equal(p1, p2)
    assert abs(np.mean(f1 == 1) - 0.9) < 0.01  # areas 0.5 and 4.5
    p3, _, _ = sample_surface(V, F, 20000, seed=6)
    assert not np.array_equal(p1, p3)
    # uniform in the triangle: centroid of samples in the small face ~ (1/3, 1/3)
    np.testing.assert_allclose(p1[f1 == 0, :2].mean(0), [1 / 3, 1 / 3], atol=0.02)


def test_zero_area_faces_never_sampled():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], float)
    F = np.array([[0, 1, 3], [0, 1, 2], [0, 3, 1]])  # faces 0 and 2 are degenerate
    _, f, _ = sample_surface(V, F, 5000, seed=0)
    assert np.all(f == 1)


def test_torus_curvature_sign():
    R, r = 1.0, 0.6  # R < 2r, so the inner rim has negative mean curvature
    V, F = torus_mesh(R, r)
    mesh = trimesh.Trimesh(V, F, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    gt = mesh_ground_truth(V, F, n_samples=20000, seed=0)
    p, h = gt["points"], gt["mean_curvature"]
    rho = np.hypot(p[:, 0], p[:, 1])
    outer = rho > R + 0.9 * r
    inner = rho < R - 0.9 * r
    assert outer.sum() > 100 and inner.sum() > 100
    assert np.all(h[outer] > 0) and np.all(h[inner] < 0)
    expected = torus_mean_curvature(p, R, r)
    np.testing.assert_allclose(h[outer].mean(), expected[outer].mean(), rtol=0.02)
    np.testing.assert_allclose(h[inner].mean(), expected[inner].mean(), rtol=0.05)
    assert np.abs(h - expected).mean() < 0.02
    # normals outward: away from the tube's centre circle
    centre = np.stack([R * p[:, 0] / rho, R * p[:, 1] / rho, np.zeros_like(rho)], 1)
    radial = (p - centre) / np.linalg.norm(p - centre, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.sum(radial * gt["normals"], 1), -1, 1))).max() < 2.0


@pytest.mark.parametrize(
    ("V", "F", "match"),
    [
        (np.zeros((3, 2)), np.array([[0, 1, 2]]), "vertices have shape"),
        (np.zeros((3, 3)), np.array([[0, 1, 5]]), "index vertices"),
        (np.zeros((3, 3)), np.zeros((0, 3), int), "faces have shape"),
        (np.zeros((3, 3)), np.array([[0.0, 1.0, 2.0]]), "integer"),
        (np.zeros((3, 3)), np.array([[0, 1, 2]]), "zero surface area"),
        (np.full((3, 3), np.nan), np.array([[0, 1, 2]]), "NaN"),
    ],
)
def test_bad_meshes(V, F, match):
    with pytest.raises(HnfError, match=match):
        mesh_ground_truth(V, F, n_samples=10)


def test_bad_n_samples(sphere):
    V, F = sphere
    with pytest.raises(HnfUsageError, match="n_samples"):
        mesh_ground_truth(V, F, n_samples=0)


# ----------------------------------------------------------------------------- cache


@pytest.fixture()
def sphere_file(tmp_path, sphere):
    f = tmp_path / "sphere.obj"
    trimesh.Trimesh(*sphere, process=False).export(f)
    return f


def test_cache_hit_skips_computation(tmp_path, sphere_file, monkeypatch):
    calls = []
    real = gtmod.mesh_ground_truth

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(gtmod, "mesh_ground_truth", counting)
    cache = tmp_path / "cache"
    first = cached_mesh_ground_truth(sphere_file, n_samples=1000, seed=3, cache_dir=cache)
    second = cached_mesh_ground_truth(sphere_file, n_samples=1000, seed=3, cache_dir=cache)
    assert len(calls) == 1
    assert sorted(first) == sorted(second)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])
        assert first[key].dtype == second[key].dtype
    assert len(list(cache.glob("*.h5"))) == 1
    assert not list(cache.glob(".*tmp*"))
    cached_mesh_ground_truth(sphere_file, n_samples=1000, seed=4, cache_dir=cache)
    cached_mesh_ground_truth(sphere_file, n_samples=500, seed=3, cache_dir=cache)
    assert len(calls) == 3
    # editing the mesh changes its hash
    with open(sphere_file, "a") as f:
        f.write("\n# edited\n")
    cached_mesh_ground_truth(sphere_file, n_samples=1000, seed=3, cache_dir=cache)
    assert len(calls) == 4


def test_cache_matches_direct(tmp_path, sphere_file):
    got = cached_mesh_ground_truth(sphere_file, n_samples=500, seed=0, cache_dir=tmp_path / "c")
    V, F = load_mesh_arrays(sphere_file)
    direct = mesh_ground_truth(V, F, n_samples=500, seed=0)
    np.testing.assert_array_equal(got["points"], direct["points"])


def test_corrupt_cache_is_recomputed(tmp_path, sphere_file):
    cache = tmp_path / "c"
    cached_mesh_ground_truth(sphere_file, n_samples=200, cache_dir=cache)
    (cache_file,) = cache.glob("*.h5")
    cache_file.write_bytes(b"junk")
    again = cached_mesh_ground_truth(sphere_file, n_samples=200, cache_dir=cache)
    assert again["points"].shape == (200, 3)
    assert cache_file.read_bytes()[:4] != b"junk"


def test_cache_dir_env(monkeypatch, tmp_path, sphere_file):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "root"))
    assert default_cache_dir() == tmp_path / "root" / "ground_truth"
    cached_mesh_ground_truth(sphere_file, n_samples=100)
    assert len(list((tmp_path / "root" / "ground_truth").glob("*.h5"))) == 1
    monkeypatch.delenv("HNF_CACHE_DIR")
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert default_cache_dir() == Path.home() / ".cache" / "hnf" / "ground_truth"


def test_cache_missing_mesh(tmp_path):
    with pytest.raises(HnfUsageError, match="does not exist"):
        cached_mesh_ground_truth(tmp_path / "none.obj", cache_dir=tmp_path)


def test_load_mesh_merges_seams(tmp_path):
    # two triangles of a square whose shared edge is split by a texture seam
    text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 4 5 6\n"
    f = tmp_path / "seam.obj"
    f.write_text(text)
    V, F = load_mesh_arrays(f)
    assert V.shape == (4, 3) and F.shape == (2, 3)


# ----------------------------------------------------------------------------- shared meshes


def test_bunny_normals_outward():
    bunny = MESHES / "bunny.obj"
    if not bunny.is_file():
        pytest.skip(f"shared meshes not found at {MESHES} (bunny.obj needed)")
    V, F = load_mesh_arrays(bunny)
    gt = mesh_ground_truth(V, F, n_samples=4096, seed=0)
    assert np.isfinite(gt["mean_curvature"]).all()
    outward = np.sum((gt["points"] - V.mean(0)) * gt["normals"], 1)
    assert np.mean(outward > 0) > 0.8
    # a closed surface: mean curvature is positive on average (convex-ish blob)
    assert np.median(gt["mean_curvature"]) > 0
