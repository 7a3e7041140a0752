"""`hnf normals` and `hnf curvature`: outputs, frames, reproducibility, bad input."""

from __future__ import annotations

import io
import json

import h5py
import numpy as np
import pytest
import torch
import trimesh

from hnf_cli.fields.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from hnf_cli.fields.field import HybridField
from hnf_cli.geometry.sdf_samples import shape_pool
from hnf_cli.geometry.shapes import Sphere
from hnf_cli.training.train import TrainConfig, train_sdf
from tests.conftest import assert_one_line_error, run_cli, small_config

CENTER = [1.0, -2.0, 0.5]
SCALE = 0.25  # the field's unit sphere of radius 0.5 is a sphere of radius 2 in the source frame


@pytest.fixture(scope="module")
def sphere_ckpt(tmp_path_factory):
    """A small NGP field trained on a sphere, stored with a non-trivial transform."""
    torch.manual_seed(0)
    field = HybridField(small_config("ngp"))
    pool = shape_pool(Sphere(0.5), 2**15, 1024, seed=0)
    train_sdf(field, pool, TrainConfig(steps=150, batch=4096, lr=1e-2))
    path = tmp_path_factory.mktemp("ckpt") / "sphere.ckpt"
    save_checkpoint(Checkpoint(field=field, center=CENTER, scale=SCALE,
                               source={"kind": "mesh", "path": "sphere.obj", "sha256": "0" * 64}), path)
    return path


def _sphere_points(n=300, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(CENTER) + 2.0 * d, d


def test_normals_h5_in_source_frame(tmp_path, capsys, sphere_ckpt):
    pts, exact = _sphere_points()
    np.save(tmp_path / "q.npy", pts)
    out = tmp_path / "n.h5"
    code, stdout, err = run_cli(["normals", sphere_ckpt, "--points", tmp_path / "q.npy", "-o", out,
                                 "--sigma", "0.02", "--k", "64", "--json", "--quiet"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    assert report["points"] == 300 and report["points_per_second"] > 0
    assert 0.5 < report["gradient_norm"]["mean"] < 1.5  # a small, briefly trained field
    with h5py.File(out) as f:
        assert set(f) >= {"points", "normals", "sdf"}
        np.testing.assert_allclose(f["points"][:], pts, atol=1e-5)
        for key in ("method", "sigma", "k", "sampler", "seed", "checkpoint_sha256", "hnf_version"):
            assert key in f.attrs, key
        assert f.attrs["method"] == "polyfit" and f.attrs["k"] == 64
        angle = np.degrees(np.arccos(np.clip((f["normals"][:] * exact).sum(1), -1, 1)))
        assert np.median(angle) < 5.0  # a small, briefly trained field
        # SDF in source units: a sphere of radius 2 -> |sdf| small on its surface
        assert np.abs(f["sdf"][:]).mean() < 0.05
    saved = json.loads((tmp_path / "n.report.json").read_text())
    assert saved["checkpoint_sha256"] == load_checkpoint(sphere_ckpt).sha256


def test_normals_ply_and_stdout_pipeline(tmp_path, capsys, monkeypatch, sphere_ckpt):
    pts, _ = _sphere_points(50)
    out = tmp_path / "n.ply"
    code, _, err = run_cli(["normals", sphere_ckpt, "--n", "64", "-o", out, "--k", "32", "--quiet"], capsys)
    assert code == 0, err
    cloud = trimesh.load(out)
    assert len(cloud.vertices) == 64
    props = cloud.metadata["_ply_raw"]["vertex"]["data"].dtype.names
    assert {"nx", "ny", "nz"} <= set(props)
    # text in on stdin, text out on stdout
    text = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in pts) + "\n"
    monkeypatch.setattr("sys.stdin", io.StringIO(text))
    code, stdout, err = run_cli(["normals", sphere_ckpt, "--points", "-", "-o", "-", "--k", "32", "--quiet"],
                                capsys)
    assert code == 0, err
    rows = [line for line in stdout.splitlines() if line and not line.startswith("#")]
    assert len(rows) == 50
    header = [line for line in stdout.splitlines() if line.startswith("#")][0]
    assert header.split()[1:] == ["x", "y", "z", "nx", "ny", "nz", "sdf"]


@pytest.mark.parametrize("method,extra", [("ad", []), ("fd", ["--h", "0.02"]), ("gad", ["--k", "32"]),
                                          ("sfd", ["--samples", "16"]), ("polyfit", ["--sampler", "shared"]),
                                          ("polyfit", ["--sampler", "sobol", "--degree", "2"])])
def test_every_method_runs(tmp_path, capsys, sphere_ckpt, method, extra):
    out = tmp_path / "n.npy"
    code, _, err = run_cli(["normals", sphere_ckpt, "--n", "32", "-o", out, "-m", method, *extra, "--quiet"],
                           capsys)
    assert code == 0, err
    normals = np.load(out)
    assert normals.shape == (32, 3) and np.allclose(np.linalg.norm(normals, axis=1), 1)


def test_seed_reproduces_and_chunking_agrees(tmp_path, capsys, sphere_ckpt):
    outs = []
    for name, extra in (("a", []), ("b", []), ("c", ["--chunk", "7"])):
        out = tmp_path / f"{name}.h5"
        code, _, err = run_cli(["normals", sphere_ckpt, "--n", "40", "-o", out, "--k", "32", "--seed", "3",
                                "--quiet", *extra], capsys)
        assert code == 0, err
        with h5py.File(out) as f:
            outs.append((f["points"][:], f["normals"][:]))
    assert np.array_equal(outs[0][0], outs[1][0]) and np.array_equal(outs[0][1], outs[1][1])
    np.testing.assert_allclose(outs[0][1], outs[2][1], atol=1e-6)


def test_curvature_in_source_units(tmp_path, capsys, sphere_ckpt):
    pts, _ = _sphere_points(200)
    np.save(tmp_path / "q.npy", pts)
    out = tmp_path / "c.ply"
    code, stdout, err = run_cli(["curvature", sphere_ckpt, "--points", tmp_path / "q.npy", "-o", out,
                                 "--sigma", "0.05", "--k", "256", "--json", "--quiet"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    # a sphere of radius 2 in the source frame: H = 0.5
    assert abs(report["value_stats"]["median"] - 0.5) < 0.1
    data = trimesh.load(out).metadata["_ply_raw"]["vertex"]["data"]
    assert "mean_curvature" in data.dtype.names and "red" in data.dtype.names
    for quantity, shape in (("gaussian", (200,)), ("principal", (200, 2)), ("hessian", (200, 9)),
                            ("laplacian", (200,))):
        out = tmp_path / f"{quantity}.h5"
        code, _, err = run_cli(["curvature", sphere_ckpt, "--points", tmp_path / "q.npy", "-o", out,
                                "--quantity", quantity, "--sigma", "0.05", "--quiet"], capsys)
        assert code == 0, err
        with h5py.File(out) as f:
            name = {"gaussian": "gaussian_curvature", "principal": "principal_curvatures"}.get(quantity, quantity)
            assert f[name].shape == shape
            if quantity == "gaussian":
                assert abs(np.median(f[name][:]) - 0.25) < 0.1


def test_analytic_checkpoint_reports_exact_accuracy(tmp_path, capsys):
    out = tmp_path / "s.ckpt"
    assert run_cli(["train", "--shape", "sphere", "-o", out, "--steps", "80", "--batch", "2048",
                    "--pool-size", "8192", "--log2-table-size", "14", "--quiet"], capsys)[0] == 0
    code, stdout, err = run_cli(["curvature", out, "--n", "64", "-o", tmp_path / "c.h5", "--sigma", "0.05",
                                 "--json", "--quiet"], capsys)
    assert code == 0, err
    accuracy = json.loads(stdout)["accuracy"]
    assert accuracy["reference"] == "exact sphere"
    assert {"ang_deg", "aa1", "aa2", "l2"} <= set(accuracy["normals"]) and "rre_mean" in accuracy["mean_curvature"]


def _write(path, content):
    path.write_text(content)
    return path


@pytest.mark.parametrize("args,code,needle", [
    (["--sigma", "0"], 2, "--sigma"),
    (["--sigma", "-1"], 2, "--sigma"),
    (["--sigma", "50"], 2, "--sigma"),
    (["--h", "0", "-m", "fd"], 2, "--h"),
    (["--k", "4"], 2, "k"),
    (["-m", "magic"], 2, "unknown method"),
    (["--sampler", "lhs"], 2, "sampler"),
    (["--degree", "3"], 2, "--degree"),
    (["--n", "0"], 2, "--n"),
    (["--device", "cuda"], 2, "cuda"),
])
def test_normals_bad_options(tmp_path, capsys, sphere_ckpt, args, code, needle):
    if "cuda" in args and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    out = tmp_path / "o.h5"
    got, _, err = run_cli(["normals", sphere_ckpt, "-o", out, "--quiet", *args], capsys)
    assert_one_line_error(got, err, code, needle)
    assert not out.exists() and not (tmp_path / "o.report.json").exists()


@pytest.mark.parametrize("content,needle", [
    ("", "empty"),
    ("1 2 3\nnan 0 0\n", "nan or infinite"),
    ("1 2 3\ninf 0 0\n", "nan or infinite"),
    ("1 2\n3 4\n", "column"),
    ("1 2 x\n", ""),
    ("100 100 100\n", "outside"),
])
def test_normals_bad_points(tmp_path, capsys, sphere_ckpt, content, needle):
    pts = _write(tmp_path / "p.xyz", content)
    out = tmp_path / "o.h5"
    code, _, err = run_cli(["normals", sphere_ckpt, "--points", pts, "-o", out, "--quiet"], capsys)
    assert code in (1, 2)
    assert_one_line_error(code, err, code, needle)
    assert not out.exists()


def test_bad_checkpoints_and_outputs(tmp_path, capsys, sphere_ckpt):
    out = tmp_path / "o.h5"
    for name, content in (("empty.ckpt", b""), ("junk.ckpt", b"\x00" * 100)):
        bad = tmp_path / name
        bad.write_bytes(content)
        code, _, err = run_cli(["normals", bad, "-o", out, "--quiet"], capsys)
        assert_one_line_error(code, err, 1, str(bad.name))
    code, _, err = run_cli(["normals", tmp_path / "none.ckpt", "-o", out, "--quiet"], capsys)
    assert_one_line_error(code, err, 1, "does not exist")
    out.write_bytes(b"keep")
    code, _, err = run_cli(["normals", sphere_ckpt, "-o", out, "--n", "8", "--quiet"], capsys)
    assert_one_line_error(code, err, 2, "--force")
    assert out.read_bytes() == b"keep"
    code, _, err = run_cli(["normals", sphere_ckpt, "-o", tmp_path / "o.vtk", "--n", "8", "--quiet"], capsys)
    assert_one_line_error(code, err, 2, "extension")
    code, _, err = run_cli(["curvature", sphere_ckpt, "-o", tmp_path / "c.h5", "--quantity", "torsion",
                            "--quiet"], capsys)
    assert_one_line_error(code, err, 2, "quantity")
    code, _, err = run_cli(["curvature", sphere_ckpt, "-o", tmp_path / "c.h5", "-m", "gad", "--quiet"], capsys)
    assert_one_line_error(code, err, 2, "method")


def test_field_without_surface_is_a_one_line_error(tmp_path, capsys):
    """`hnf normals` without --points on a field that is positive everywhere: the level-set
    search gives up with one line and exit 1, and writes nothing."""
    torch.manual_seed(0)
    field = HybridField(small_config("dense"))
    with torch.no_grad():
        field.mlp[-1].bias.fill_(5.0)  # the tiny random weights cannot bring it down to 0
    path = tmp_path / "no-surface.ckpt"
    save_checkpoint(Checkpoint(field=field, center=[0.0, 0.0, 0.0], scale=1.0,
                               source={"kind": "mesh", "path": "x.obj", "sha256": "0" * 64}), path)
    out = tmp_path / "n.h5"
    code, _, err = run_cli(["normals", path, "-o", out, "--quiet"], capsys)
    assert_one_line_error(code, err, 1, "zero level set")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["no-surface.ckpt"]
