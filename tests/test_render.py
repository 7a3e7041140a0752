"""`hnf render` and hnf_cli.rendering: camera, sphere tracing, shading, mesh reference, figure, CLI."""

from __future__ import annotations

import json

import matplotlib.image
import numpy as np
import pytest
import torch
import trimesh

from hnf_cli import rendering as R
from hnf_cli.errors import HnfUsageError
from hnf_cli.evaluation.metrics import angle_errors_deg
from hnf_cli.fields.checkpoint import Checkpoint, save_checkpoint
from hnf_cli.fields.field import HybridField
from hnf_cli.geometry.sdf_samples import shape_pool
from hnf_cli.geometry.shapes import Sphere
from hnf_cli.operators import gradient
from hnf_cli.rendering import mesh_rays
from hnf_cli.training.train import TrainConfig, train_sdf
from tests.conftest import assert_one_line_error, run_cli, small_config

CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 0.25  # the field's sphere of radius 0.5 is a sphere of radius 2 around CENTER in the mesh frame
SPHERE = Sphere(0.5)


def sphere_field(x: torch.Tensor) -> torch.Tensor:
    """The exact SDF of a sphere of radius 0.5 (normalised frame) as a torch callable."""
    return SPHERE.sdf(x)


def _camera(size: int = 48, azimuth: float = 30.0, elevation: float = 20.0) -> R.Camera:
    return R.orbit_camera(CENTER, 2.0 / 0.5 * 2.2, azimuth, elevation, fov_deg=40, width=size, height=size)


def _trace_sphere(camera: R.Camera, **kwargs) -> tuple[R.TraceResult, np.ndarray, np.ndarray]:
    origins, directions = camera.rays()
    o, d = R.to_field_frame(origins, directions, CENTER, SCALE)
    return R.sphere_trace(sphere_field, o, d, **kwargs), origins, directions


def _exact_sphere_hits(origins, directions, radius=2.0):
    """Analytic first hits (mask, t) of rays on the mesh-frame sphere of ``radius`` around CENTER."""
    oc = origins - CENTER
    b = np.einsum("ij,ij->i", oc, directions)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - radius**2)
    return disc > 0, -b - np.sqrt(np.clip(disc, 0, None))


# --------------------------------------------------------------------------- options and camera


def test_parse_resolution_and_other_options():
    assert R.parse_resolution("512") == (512, 512)
    assert R.parse_resolution("64x32") == (64, 32)
    for bad in ("7", "4097", "abc", "8x8x8", "0", "-16", "5000x10"):
        with pytest.raises(HnfUsageError):
            R.parse_resolution(bad)
    assert R.parse_background("transparent") is None
    assert R.parse_background("white") == (1.0, 1.0, 1.0)
    assert R.parse_background("0,0.5,1") == (0.0, 0.5, 1.0)
    for bad in ("nocolour", "2,0,0"):
        with pytest.raises(HnfUsageError):
            R.parse_background(bad)
    for bad in (0.0, 180.0, -5.0, float("nan")):
        with pytest.raises(HnfUsageError):
            R.check_fov(bad)
    with pytest.raises(HnfUsageError):
        R.check_shade("glossy")


def test_orbit_camera_geometry():
    target = np.array([1.0, 2.0, 3.0])
    cam = R.orbit_camera(target, 5.0, 0.0, 0.0, up="y", width=9, height=9)
    np.testing.assert_allclose(cam.eye, target + [0, 0, 5.0])
    np.testing.assert_allclose(R.orbit_camera(target, 5.0, 90.0, 0.0).eye, target + [5.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R.orbit_camera(target, 5.0, 0.0, 90.0).eye, target + [0, 5.0, 0], atol=1e-12)
    np.testing.assert_allclose(R.orbit_camera(target, 5.0, 0.0, 0.0, up="z").eye, target + [5.0, 0, 0])
    origins, dirs = cam.rays()
    assert origins.shape == dirs.shape == (81, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    np.testing.assert_allclose(dirs[40], [0, 0, -1.0], atol=1e-12)  # the centre pixel looks at the target
    assert dirs[0, 1] > 0 and dirs[0, 0] < 0  # top-left pixel: up and to the left (right = +x from +z)
    # straight down the up axis still gives a valid basis
    _, down = R.orbit_camera(target, 5.0, 10.0, 90.0, width=8, height=8).rays()
    assert np.isfinite(down).all()
    with pytest.raises(HnfUsageError):
        R.orbit_camera(target, -1.0, 0.0, 0.0)
    # a ball of radius r fits the view at the fitted distance
    wide, tall = R.fit_distance(1.0, 40.0, 64, 32), R.fit_distance(1.0, 40.0, 32, 64)
    assert 18 < np.degrees(np.arcsin(1.0 / wide)) <= 20.0  # the vertical half-angle limits a wide picture
    horizontal = np.degrees(np.arctan(np.tan(np.radians(20.0)) / 2))
    assert 0.9 * horizontal < np.degrees(np.arcsin(1.0 / tall)) <= horizontal


def test_fit_view_frames_the_surface():
    target, radius, samples = R.fit_view(sphere_field, CENTER, SCALE)
    cell = 2.0 / 48 / SCALE
    np.testing.assert_allclose(target, CENTER, atol=cell)
    assert 2.0 <= radius <= 2.0 + 2 * cell
    assert np.linalg.norm(samples - CENTER, axis=1).max() <= 2.0 + cell  # inside or near the surface
    for width, height in ((48, 48), (64, 32)):
        camera = R.orbit_camera(target, 1.0, 30, 20, width=width, height=height)
        distance = R.fit_distance_to_points(samples, camera)
        camera = R.orbit_camera(target, distance, 30, 20, width=width, height=height)
        trace, _, _ = _trace_sphere(camera)
        mask = trace.hit.numpy().reshape(height, width)
        assert not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())  # all in view
        rows, cols = np.nonzero(mask)
        # and it fills the picture's narrower side up to a few pixels
        assert min(rows.min(), height - 1 - rows.max()) <= 0.08 * height + 1
    # a field with no surface: the whole cube
    _, radius, _ = R.fit_view(lambda x: torch.ones(len(x)), [0, 0, 0], 1.0)
    assert radius == pytest.approx(np.sqrt(3))


# --------------------------------------------------------------------------- sphere tracing


def test_trace_analytic_sphere_hits_lie_on_the_level_set():
    trace, origins, directions = _trace_sphere(_camera(64))
    hit = trace.hit.numpy()
    exact_hit, exact_t = _exact_sphere_hits(origins, directions)
    assert hit.sum() > 500
    # every ray that meets the sphere hits it; the others pass it by more than the hit tolerance
    # (1e-3 in the field's frame, 4e-3 mesh units), except grazing near-misses within it
    assert (exact_hit & ~hit).sum() == 0
    near_miss = hit & ~exact_hit
    assert (near_miss & ~_exact_sphere_hits(origins, directions, radius=2.0 + 1e-3 / SCALE)[0]).sum() == 0
    assert not trace.converged.numpy()[near_miss].any()  # and they are flagged: no root to converge to
    both = hit & exact_hit
    # hit points on the zero level set within the tracing tolerance
    conv = trace.converged.numpy()
    assert conv[exact_hit].all()
    values = sphere_field(trace.points[torch.from_numpy(conv)]).abs()
    assert float(values.max()) <= trace.tolerance * 1.01 + 1e-6
    stats = trace.stats()
    assert stats["hits"] == int(hit.sum()) and stats["unconverged_hits"] == int(near_miss.sum())
    # the depth is the analytic one (mesh units = field units / scale)
    np.testing.assert_allclose(trace.t.numpy()[both] / SCALE, exact_t[both], atol=2e-3)
    assert np.isnan(trace.t.numpy()[~hit]).all()


def test_trace_is_chunk_independent_and_misses_outside_the_cube():
    camera = _camera(32)
    a, _, _ = _trace_sphere(camera)
    b, _, _ = _trace_sphere(camera, chunk=37)
    assert torch.equal(a.hit, b.hit)
    torch.testing.assert_close(a.t[a.hit], b.t[b.hit])
    # rays pointing away from the cube never evaluate the field
    calls = []

    def counting(x):
        calls.append(len(x))
        return sphere_field(x)

    o = torch.tensor([[3.0, 0.0, 0.0]]).repeat(4, 1)
    d = torch.tensor([[1.0, 0.0, 0.0]]).repeat(4, 1)
    away = R.sphere_trace(counting, o, d)
    assert not away.hit.any() and not calls


@pytest.fixture(scope="module")
def tiny_field():
    """A small NGP field briefly trained on the sphere of radius 0.5 (normalised frame)."""
    torch.manual_seed(0)
    field = HybridField(small_config("ngp"))
    pool = shape_pool(Sphere(0.5), 2**14, 1024, seed=0)
    train_sdf(field, pool, TrainConfig(steps=120, batch=4096, lr=1e-2))
    return field.eval()


def test_trace_neural_field_hits_within_tolerance(tiny_field):
    camera = _camera(48)
    origins, directions = camera.rays()
    o, d = R.to_field_frame(origins, directions, CENTER, SCALE)
    trace = R.sphere_trace(tiny_field, o, d, tolerance=1e-5, hit_tolerance=1e-3)
    hit = trace.hit.numpy()
    exact_hit, _ = _exact_sphere_hits(origins, directions)
    assert (hit != exact_hit).mean() < 0.05  # the field is a sphere up to its training error
    with torch.no_grad():
        values = tiny_field(trace.points[trace.hit]).abs()
    conv = trace.converged[trace.hit]
    assert conv.float().mean() > 0.97
    assert float(values[conv].max()) <= 1e-5 * 1.01 + 1e-6
    assert float(values.max()) < 1e-3  # even the grazing, unconverged hits stay within the hit tolerance


# --------------------------------------------------------------------------- normals and shading


def test_normal_map_of_polyfit_within_one_degree_of_exact_normals():
    trace, _, directions = _trace_sphere(_camera(48))
    points = trace.points[trace.hit]
    grad = gradient(sphere_field, points, "polyfit", sigma=1e-2, k=256, seed=0)
    normals = torch.nn.functional.normalize(grad, dim=-1).double().numpy()
    # the normal map as stored in the PNG: 8 bits per channel
    rgb = R.shade(normals, "normals", view=directions[trace.hit.numpy()], camera=_camera(48))
    image = R.to_image(rgb, trace.hit.numpy(), 48, 48)
    pixels = np.rint(image.reshape(-1, 4)[trace.hit.numpy(), :3] * 255).astype(np.uint8)
    decoded = R.decode_normal_map(pixels)
    exact = SPHERE.normals(points.double()).numpy()  # the same in the mesh frame (isotropic map)
    assert angle_errors_deg(decoded, exact).max() < 1.0
    assert angle_errors_deg(normals, exact).max() < 1.0
    # the map itself (AD of the exact SDF is exact): only 8-bit quantisation, below 0.5 degrees
    ad = torch.nn.functional.normalize(gradient(sphere_field, points, "ad"), dim=-1).double().numpy()
    ad_pixels = np.rint(R.shade(ad, "normals", view=None, camera=_camera(48)) * 255).astype(np.uint8)
    assert angle_errors_deg(R.decode_normal_map(ad_pixels), exact).max() < 0.5


def test_shading_modes():
    camera = _camera(16)
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[0] = np.nan
    view = np.tile(camera.basis()[0], (50, 1))
    for mode in R.SHADES:
        rgb = R.shade(n, mode, view=view, camera=camera)
        assert rgb.shape == (50, 3) and np.isfinite(rgb).all() and rgb.min() >= 0 and rgb.max() <= 1
    # Lambert: a normal facing the light is brightest, one facing away gets the ambient term only
    light = R.headlight(camera)
    lit = R.shade_diffuse(np.stack([light, -light]), light)
    assert lit[0].sum() > 3 * lit[1].sum()
    # the sky is blue above the horizon and the ground brown below it
    env = R.environment(np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]), "y")
    assert env[0, 2] > env[0, 0] and env[1, 0] > env[1, 2]
    # a mirror facing the camera reflects the view ray back
    facing = -view[:1]
    np.testing.assert_allclose(R.shade_specular(facing, view[:1], light, mirror=1.0),
                               R.environment(facing, "y"), atol=1e-12)


# --------------------------------------------------------------------------- mesh reference


def _mesh_sphere(subdivisions: int = 4) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=2.0)
    mesh.apply_translation(CENTER)
    return mesh


@pytest.mark.parametrize("backend", ["pcu", "trimesh"])
def test_mesh_reference_of_a_sphere_matches_the_analytic_one(backend):
    if backend == "trimesh" and not (mesh_rays._have_rtree() or mesh_rays._have_embree_for_trimesh()):
        pytest.skip("trimesh's ray casting needs rtree or embreex, neither is installed")
    camera = _camera(48)
    mesh = _mesh_sphere()
    origins, directions = camera.rays()
    hits = R.cast_mesh_rays(mesh.vertices, mesh.faces, origins, directions, backend=backend)
    assert hits.backend == backend
    trace, _, _ = _trace_sphere(camera)
    field_hit = trace.hit.numpy()
    assert (hits.hit != field_hit).sum() <= 0.03 * field_hit.sum()  # silhouette pixels of the faceted sphere
    compared = R.compared_pixels(field_hit, trace.t.numpy() / SCALE, hits, 0.02 / SCALE)
    assert compared.sum() >= 0.97 * field_hit.sum()
    exact = np.full((len(field_hit), 3), np.nan)
    exact[field_hit] = SPHERE.normals(trace.points[trace.hit].double()).numpy()
    errors = R.pixel_angle_errors(exact, hits.normals, compared)
    assert np.nanmax(errors) < 1.0 and np.nanmean(errors) < 0.3
    # the reference picture itself matches the analytic one pixel for pixel
    view = directions
    ref = R.to_image(R.shade(hits.normals[hits.hit], "normals", view=view[hits.hit], camera=camera), hits.hit,
                     48, 48)
    ana = R.to_image(R.shade(exact[field_hit], "normals", view=view[field_hit], camera=camera), field_hit, 48, 48)
    same = compared.reshape(48, 48)
    assert np.abs(ref[same] - ana[same]).max() < 0.01
    # barycentric interpolation puts the hit on its triangle: hit points lie on the sphere
    points = origins[hits.hit] + hits.t[hits.hit, None] * directions[hits.hit]
    assert np.abs(np.linalg.norm(points - CENTER, axis=1) - 2.0).max() < 0.01


def test_pixel_errors_count_only_compared_pixels():
    n = np.array([[0, 0, 1.0], [0, 1.0, 0], [1.0, 0, 0], [0, 0, 1.0]])
    ref = np.array([[0, 0, 1.0], [0, 0, 1.0], [np.nan] * 3, [0, 0, -1.0]])
    valid = np.array([True, True, False, True])
    errors = R.pixel_angle_errors(n, ref, valid)
    np.testing.assert_allclose(errors[[0, 1, 3]], [0, 90, 180], atol=1e-9)
    assert np.isnan(errors[2])
    stats = R.error_stats(errors)
    assert stats["pixels_compared"] == 3 and stats["mean_error_deg"] == pytest.approx(90)
    assert R.error_stats(np.full(3, np.nan))["pixels_compared"] == 0


def test_compose_figure_sizes_and_transparency(tmp_path):
    img = np.ones((20, 30, 4))
    img[..., 3] = 0.0  # nothing hit
    errors = np.full((20, 30), np.nan)
    errors[5:15, 5:25] = 3.0
    rows = [[R.Panel(title="a", image=img), R.Panel(title="b", image=img)],
            [R.Panel(text="info"), R.Panel(title="err", errors=errors, mask=~np.isnan(errors))]]
    path = tmp_path / "fig.png"
    R.compose_figure(rows, path, background=None)
    picture = matplotlib.image.imread(path)
    assert picture.shape[1] == 2 * 30 + 3 * 8 and picture.shape[2] == 4
    assert picture[0, 0, 3] == 0  # transparent corner
    R.compose_figure(rows[:1], path, background=(0.0, 0.0, 0.0))
    assert matplotlib.image.imread(path)[0, 0, :3].max() == 0


# --------------------------------------------------------------------------- CLI


@pytest.fixture(scope="module")
def sphere_ckpt(tmp_path_factory, tiny_field):
    """The tiny sphere field stored with a non-trivial transform (mesh-frame sphere of radius 2)."""
    path = tmp_path_factory.mktemp("render") / "sphere.ckpt"
    save_checkpoint(Checkpoint(field=tiny_field, center=CENTER.tolist(), scale=SCALE,
                               source={"kind": "mesh", "path": "sphere.obj", "sha256": "0" * 64}), path)
    return path


@pytest.fixture(scope="module")
def sphere_mesh(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "sphere.obj"
    _mesh_sphere().export(path)
    return path


def test_cli_render_with_reference(tmp_path, capsys, sphere_ckpt, sphere_mesh):
    out = tmp_path / "r.png"
    code, stdout, err = run_cli(["render", sphere_ckpt, "-o", out, "--resolution", "40x32", "--methods",
                                 "ad,fd,polyfit", "--k", "32", "--reference", sphere_mesh, "--json", "--quiet",
                                 "--shade", "diffuse"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    assert report["resolution"] == "40x32" and report["pixels_hit"] > 100
    assert report["camera"]["distance_from"] == "fit to the surface"
    assert report["trace"]["max_abs_sdf_at_hits"] < 1e-3
    assert set(report["methods"]) == {"ad", "fd", "polyfit"}
    for row in report["methods"].values():
        assert row["seconds"] >= 0 and 0 <= row["mean_error_deg"] < 45 and row["pixels_compared"] > 100
    assert report["methods"]["polyfit"]["mean_error_deg"] < report["methods"]["ad"]["mean_error_deg"]
    assert report["reference"]["pixels_hit"] > 100
    picture = matplotlib.image.imread(out)
    assert picture.shape[1] == 4 * 40 + 5 * 8  # reference + three methods side by side
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left


def test_cli_render_without_reference_and_transparent(tmp_path, capsys, sphere_ckpt):
    out = tmp_path / "r.png"
    code, stdout, err = run_cli(["render", sphere_ckpt, "-o", out, "-r", "24", "--methods", "ad", "--shade",
                                 "normals", "--background", "transparent", "--azimuth", "-60", "--elevation",
                                 "90", "--distance", "12", "--quiet"], capsys)
    assert code == 0, err
    assert "pixels_hit" in stdout
    picture = matplotlib.image.imread(out)
    assert picture.shape[1:] == (24 + 2 * 8, 4) and picture.shape[0] > 24
    assert picture[0, 0, 3] == 0
    # an existing output is refused without --force
    code, _, err = run_cli(["render", sphere_ckpt, "-o", out, "-r", "24", "--methods", "ad", "--quiet"], capsys)
    assert_one_line_error(code, err, 2, "exists")


def _empty_ckpt(tmp_path, value: float):
    field = HybridField(small_config("dense"))
    with torch.no_grad():
        last = field.mlp[-1]
        last.weight.zero_()
        last.bias.fill_(value)
    path = tmp_path / f"const{value:+g}.ckpt"
    save_checkpoint(Checkpoint(field=field, center=[0.0, 0.0, 0.0], scale=1.0, source={"kind": "analytic"}), path)
    return path


def test_cli_render_sees_no_surface(tmp_path, capsys):
    out = tmp_path / "r.png"
    code, _, err = run_cli(["render", _empty_ckpt(tmp_path, 1.0), "-o", out, "-r", "16", "--methods", "ad",
                            "--quiet"], capsys)
    assert_one_line_error(code, err, 1, "sees no surface")
    assert not list(tmp_path.glob("*.png")) and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    code, _, err = run_cli(["render", _empty_ckpt(tmp_path, -1.0), "-o", out, "-r", "16", "--methods", "ad",
                            "--distance", "0.5", "--quiet"], capsys)
    assert_one_line_error(code, err, 1, "inside the surface")
    assert not out.exists()


@pytest.mark.parametrize("args,needle", [
    (["--resolution", "4"], "resolution"),
    (["--resolution", "5000"], "resolution"),
    (["--resolution", "big"], "resolution"),
    (["--fov", "180"], "fov"),
    (["--fov", "0"], "fov"),
    (["--shade", "glossy"], "shade"),
    (["--methods", "ad,magic"], "magic"),
    (["--up", "w"], "up"),
    (["--sigma", "-1"], "sigma"),
    (["--elevation", "120"], "elevation"),
    (["--background", "nocolour"], "background"),
    (["--sampler", "halton"], "sampler"),
    (["--k", "3"], "k"),
    (["-o", "picture.jpg"], "png"),
])
def test_cli_render_refuses_bad_arguments(tmp_path, capsys, sphere_ckpt, args, needle):
    base = ["render", sphere_ckpt, "-o", tmp_path / "r.png", "--quiet"]
    code, _, err = run_cli(base + args, capsys)
    assert_one_line_error(code, err, 2, needle)
    assert not list(tmp_path.iterdir())


def test_cli_render_bad_reference_mesh(tmp_path, capsys, sphere_ckpt):
    out = tmp_path / "r.png"
    code, _, err = run_cli(["render", sphere_ckpt, "-o", out, "--reference", tmp_path / "missing.obj", "--quiet"],
                           capsys)
    assert_one_line_error(code, err, 1, "does not exist")
    garbage = tmp_path / "garbage.obj"
    garbage.write_text("this is not a mesh\n")
    code, _, err = run_cli(["render", sphere_ckpt, "-o", out, "-r", "16", "--methods", "ad", "--reference",
                            garbage, "--quiet"], capsys)
    assert_one_line_error(code, err, 1, "mesh")
    assert not out.exists()


def test_mesh_reference_of_the_shared_bunny_faces_the_camera(shared_meshes):
    """On a real mesh the interpolated vertex normals point outward, towards the camera."""
    from hnf_cli.evaluation.ground_truth import load_mesh_arrays

    vertices, faces = load_mesh_arrays(shared_meshes / "bunny.obj")
    lo, hi = vertices.min(0), vertices.max(0)
    radius = float(np.linalg.norm(hi - lo) / 2)
    camera = R.orbit_camera((lo + hi) / 2, R.fit_distance(radius, 40, 48, 48), 30, 20, width=48, height=48)
    origins, directions = camera.rays()
    hits = R.cast_mesh_rays(vertices, faces, origins, directions)
    assert hits.hit.sum() > 200
    facing = np.einsum("ij,ij->i", hits.normals[hits.hit], directions[hits.hit]) < 0
    assert facing.mean() > 0.95
