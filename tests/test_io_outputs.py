"""Tests of hnf_cli.io.atomic and hnf_cli.io.outputs: atomicity, each writer, and dispatch by extension."""

from __future__ import annotations

import io
import json
import os

import h5py
import numpy as np
import pytest
import trimesh

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.io import atomic
from hnf_cli.io.atomic import atomic_output, check_output_path
from hnf_cli.io.encode import colormap
from hnf_cli.io.outputs import (
    write_hdf5,
    write_json_report,
    write_npy,
    write_output,
    write_ply_points,
    write_text_table,
)
from hnf_cli.io.points import read_points


@pytest.fixture()
def cloud():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(40, 3))
    n = rng.normal(size=(40, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return p, n, rng.normal(size=40)


def _leftovers(folder):
    return [f.name for f in folder.iterdir() if ".tmp-" in f.name]


# ----------------------------------------------------------------------------- atomicity


def test_atomic_output_replaces_on_success(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with atomic_output(target, force=True) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".txt"
        assert tmp.name.startswith(".out.txt.tmp-")
        assert not target.read_text() == "new"
        tmp.write_text("new")
        assert target.read_text() == "old"
    assert target.read_text() == "new"
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_atomic_output_keeps_old_file_on_error(tmp_path, exc):
    target = tmp_path / "out.h5"
    target.write_text("old")
    with pytest.raises(type(exc)):
        with atomic_output(target, force=True) as tmp:
            tmp.write_text("partial")
            raise exc
    assert target.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_atomic_output_error_without_old_file(tmp_path):
    target = tmp_path / "out.npy"
    with pytest.raises(ValueError):
        with atomic_output(target, force=False) as tmp:
            tmp.write_bytes(b"x")
            raise ValueError
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_output_refuses_existing(tmp_path):
    target = tmp_path / "out.ply"
    target.write_text("old")
    with pytest.raises(HnfUsageError, match="exists; pass --force to overwrite"):
        with atomic_output(target, force=False):
            pytest.fail("the block must not run")
    assert target.read_text() == "old"


def test_atomic_output_nothing_written(tmp_path):
    with pytest.raises(HnfError, match="nothing was written"):
        with atomic_output(tmp_path / "x.npy", force=False):
            pass


def test_check_output_path_missing_parent(tmp_path):
    with pytest.raises(HnfError, match="does not exist") as info:
        check_output_path(tmp_path / "no" / "such" / "out.h5", force=False)
    assert not isinstance(info.value, HnfUsageError)
    assert str(tmp_path / "no" / "such") in str(info.value)


def test_check_output_path_not_writable(tmp_path, monkeypatch):
    monkeypatch.setattr(atomic.os, "access", lambda *a, **k: False)
    with pytest.raises(HnfError, match="not writable"):
        check_output_path(tmp_path / "out.h5", force=False)


def test_check_output_path_folder(tmp_path):
    with pytest.raises(HnfUsageError, match="folder"):
        check_output_path(tmp_path, force=True)


def test_check_output_path_ok(tmp_path):
    assert str(check_output_path("-", force=False)) == "-"
    assert check_output_path(str(tmp_path / "a.h5"), force=False) == tmp_path / "a.h5"
    (tmp_path / "a.h5").write_text("")
    check_output_path(tmp_path / "a.h5", force=True)
    with pytest.raises(HnfUsageError, match="--force"):
        check_output_path(tmp_path / "a.h5", force=False)


# ----------------------------------------------------------------------------- HDF5


def test_hdf5_round_trip(tmp_path, cloud):
    p, n, s = cloud
    attrs = {
        "operator": "polyfit",
        "k": np.int64(256),
        "sigma": 1e-2,
        "sobol": True,
        "seed": None,
        "metrics": {"ang_deg": np.float32(0.5), "aa": [1, 2]},
    }
    f = write_hdf5(tmp_path / "o.h5", {"points": p, "normals": n, "sdf": s, "group/x": np.arange(3)}, attrs)
    with h5py.File(f, "r") as h:
        np.testing.assert_array_equal(h["points"][()], p)
        np.testing.assert_array_equal(h["normals"][()], n)
        np.testing.assert_array_equal(h["group/x"][()], np.arange(3))
        assert h["points"].compression == "gzip"
        assert h.attrs["operator"] == "polyfit"
        assert h.attrs["k"] == 256
        assert h.attrs["sigma"] == 1e-2
        assert bool(h.attrs["sobol"]) is True
        assert h.attrs["seed"] == "none"
        assert json.loads(h.attrs["metrics"]) == {"ang_deg": 0.5, "aa": [1, 2]}


def test_hdf5_bad_attribute(tmp_path):
    with pytest.raises(HnfError, match="attribute 'x'"):
        write_hdf5(tmp_path / "o.h5", {"a": np.zeros(2)}, {"x": object()})
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- PLY


def test_ply_round_trip_via_trimesh(tmp_path, cloud):
    p, n, s = cloud
    colors = colormap(s)
    f = write_ply_points(tmp_path / "o.ply", p, n, {"mean_curvature": s, "sdf": -s}, colors, comments={"sigma": 0.01})
    header = f.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header
    assert "property float mean_curvature" in header
    assert "comment sigma=0.01" in header
    loaded = trimesh.load(f)
    assert isinstance(loaded, trimesh.PointCloud)
    np.testing.assert_allclose(loaded.vertices, p, rtol=1e-6, atol=1e-6)
    raw = loaded.metadata["_ply_raw"]["vertex"]["data"]
    got_n = np.stack([raw["nx"], raw["ny"], raw["nz"]], axis=1)
    np.testing.assert_allclose(got_n, n, atol=1e-6)
    np.testing.assert_allclose(raw["mean_curvature"], s, rtol=1e-6)
    np.testing.assert_allclose(raw["sdf"], -s, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(loaded.colors)[:, :3], colors)


def test_ply_double_and_read_points(tmp_path, cloud):
    p, _, _ = cloud
    f = write_ply_points(tmp_path / "o.ply", p, double=True)
    np.testing.assert_array_equal(read_points(f), p)


def test_ply_bad_scalar(tmp_path, cloud):
    p, n, s = cloud
    with pytest.raises(HnfUsageError, match="clashes"):
        write_ply_points(tmp_path / "o.ply", p, scalars={"x": s})
    with pytest.raises(HnfUsageError, match="not a valid PLY property name"):
        write_ply_points(tmp_path / "o.ply", p, scalars={"mean curvature": s})
    with pytest.raises(HnfUsageError, match="shape"):
        write_ply_points(tmp_path / "o.ply", p, scalars={"k": s[:3]})
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- others


def test_npy(tmp_path, cloud):
    p, _, _ = cloud
    f = write_npy(tmp_path / "a.npy", p)
    np.testing.assert_array_equal(np.load(f), p)
    with pytest.raises(HnfUsageError, match="--force"):
        write_npy(tmp_path / "a.npy", p)
    write_npy(tmp_path / "a.npy", p[:2], force=True)
    assert np.load(f).shape == (2, 3)


def test_text_table(cloud):
    p, _, s = cloud
    buf = io.StringIO()
    write_text_table(buf, {"x": p[:, 0], "idx": np.arange(40), "v": s})
    lines = buf.getvalue().splitlines()
    assert lines[0] == "# x idx v"
    assert len(lines) == 41
    assert lines[2].split()[1] == "1"
    data = np.loadtxt(io.StringIO(buf.getvalue()))
    np.testing.assert_allclose(data[:, 2], s, rtol=1e-8)


def test_json_report(tmp_path):
    report = {"ang": np.float64(0.25), "n": np.int32(3), "bad": float("nan"), "arr": np.arange(2), "p": tmp_path}
    f = write_json_report(tmp_path / "r.json", report)
    assert json.loads(f.read_text()) == {"ang": 0.25, "n": 3, "bad": None, "arr": [0, 1], "p": str(tmp_path)}
    with pytest.raises(HnfUsageError, match="exists"):
        write_json_report(tmp_path / "r.json", report)


def test_json_report_stdout(capsys):
    write_json_report("-", {"a": 1})
    assert json.loads(capsys.readouterr().out) == {"a": 1}


def test_colormap():
    v = np.array([-1.0, 0.0, 1.0, np.nan, 50.0])
    c = colormap(v, vmin=-1, vmax=1)
    assert c.dtype == np.uint8 and c.shape == (5, 3)
    assert c[0, 2] > c[0, 0]  # coolwarm: negative is blue
    assert c[2, 0] > c[2, 2]  # positive is red
    np.testing.assert_array_equal(c[3], 128)
    np.testing.assert_array_equal(c[4], c[2])  # clipped
    auto = colormap(np.linspace(-3, 1, 101))
    assert auto[0, 2] > auto[0, 0] and auto[-1, 0] > auto[-1, 2]
    assert colormap(np.zeros(4)).shape == (4, 3)
    with pytest.raises(HnfUsageError, match="colormap"):
        colormap(v, name="no-such-map")


# ----------------------------------------------------------------------------- dispatch


def test_write_output_every_format(tmp_path, cloud):
    p, n, s = cloud
    values = {"normals": n, "sdf": s}
    for ext in (".h5", ".hdf5", ".ply", ".npy", ".csv", ".xyz", ".txt"):
        f = write_output(tmp_path / f"o{ext}", points=p, values=values, attrs={"op": "fd"})
        assert f.exists()
        np.testing.assert_allclose(read_points(f) if ext != ".npy" else p, p, rtol=1e-6, atol=1e-6)
    with h5py.File(tmp_path / "o.h5") as h:
        np.testing.assert_array_equal(h["sdf"][()], s)
        assert h.attrs["op"] == "fd"
    np.testing.assert_array_equal(np.load(tmp_path / "o.npy"), n)
    csv = (tmp_path / "o.csv").read_text().splitlines()
    assert csv[0] == "x,y,z,nx,ny,nz,sdf"
    assert (tmp_path / "o.xyz").read_text().startswith("# x y z nx ny nz sdf\n")
    table = np.loadtxt(tmp_path / "o.txt")
    np.testing.assert_allclose(table[:, 3:6], n, rtol=1e-7, atol=1e-8)
    raw = trimesh.load(tmp_path / "o.ply").metadata["_ply_raw"]["vertex"]["data"]
    assert {"nx", "red", "sdf"} <= set(raw.dtype.names)
    assert _leftovers(tmp_path) == []


def test_write_output_stdout(capsys, cloud):
    p, _, s = cloud
    assert write_output("-", points=p, values={"mean_curvature": s}) is None
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "# x y z mean_curvature"
    assert len(out) == 41


def test_write_output_errors(tmp_path, cloud):
    p, n, s = cloud
    with pytest.raises(HnfUsageError, match=r"unknown extension '\.vtk'.*\.h5.*\.ply"):
        write_output(tmp_path / "o.vtk", points=p, values={"sdf": s})
    with pytest.raises(HnfUsageError, match="shape"):
        write_output(tmp_path / "o.h5", points=p, values={"sdf": s[:5]})
    with pytest.raises(HnfUsageError, match="cannot colour"):
        write_output(tmp_path / "o.ply", points=p, values={"sdf": s}, color_by="k")
    (tmp_path / "o.h5").write_text("old")
    with pytest.raises(HnfUsageError, match="--force"):
        write_output(tmp_path / "o.h5", points=p, values={"sdf": s})
    assert (tmp_path / "o.h5").read_text() == "old"
    write_output(tmp_path / "o.h5", points=p, values={"sdf": s}, force=True)
    assert h5py.is_hdf5(tmp_path / "o.h5")
    assert sorted(os.listdir(tmp_path)) == ["o.h5"]
