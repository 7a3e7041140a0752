"""Tests of hnf_cli.io.points: every reader format and every error case."""

from __future__ import annotations

import io
import sys

import h5py
import numpy as np
import pytest
import trimesh

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.io.points import check_in_domain, parse_points_text, read_points


@pytest.fixture()
def pts() -> np.ndarray:
    rng = np.random.default_rng(3)
    return rng.uniform(-2.0, 2.0, size=(25, 3))


def test_npy_round_trip(tmp_path, pts):
    f = tmp_path / "p.npy"
    np.save(f, pts)
    out = read_points(f)
    assert out.dtype == np.float64 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, pts)


def test_npy_float32_and_int_are_converted(tmp_path):
    f = tmp_path / "p.npy"
    np.save(f, np.arange(12, dtype=np.int32).reshape(4, 3))
    assert read_points(f).dtype == np.float64


def test_npy_other_dim(tmp_path):
    f = tmp_path / "p2.npy"
    np.save(f, np.zeros((5, 2)))
    assert read_points(f, dim=2).shape == (5, 2)


def test_hdf5_points_dataset(tmp_path, pts):
    f = tmp_path / "p.h5"
    with h5py.File(f, "w") as h:
        h["points"] = pts
        h["other"] = np.zeros((3, 3))
    np.testing.assert_array_equal(read_points(f), pts)


def test_hdf5_only_2d_dataset(tmp_path, pts):
    f = tmp_path / "p.hdf5"
    with h5py.File(f, "w") as h:
        h["group/queries"] = pts
        h["scalar_thing"] = np.arange(4.0)
    np.testing.assert_array_equal(read_points(f), pts)


def test_hdf5_ambiguous(tmp_path, pts):
    f = tmp_path / "p.h5"
    with h5py.File(f, "w") as h:
        h["a"] = pts
        h["b"] = pts
    with pytest.raises(HnfError, match="points"):
        read_points(f)


def test_ply_point_cloud(tmp_path, pts):
    f = tmp_path / "cloud.ply"
    trimesh.PointCloud(pts).export(f)
    np.testing.assert_allclose(read_points(f), pts, rtol=0, atol=1e-6)


def test_mesh_formats_give_vertices(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    for ext in (".ply", ".obj", ".off"):
        f = tmp_path / f"m{ext}"
        mesh.export(f)
        out = read_points(f)
        np.testing.assert_allclose(out, mesh.vertices, atol=1e-6)


def test_stl_vertices_are_merged(tmp_path):
    mesh = trimesh.creation.box()
    f = tmp_path / "box.stl"
    mesh.export(f)
    out = read_points(f)
    assert out.shape == (8, 3)
    np.testing.assert_allclose(np.sort(np.abs(out), axis=0), 0.5)


def test_mesh_format_needs_dim_3(tmp_path):
    f = tmp_path / "m.obj"
    trimesh.creation.box().export(f)
    with pytest.raises(HnfUsageError, match="dim"):
        read_points(f, dim=2)


@pytest.mark.parametrize(
    ("name", "sep", "header"),
    [
        ("p.csv", ",", "x,y,z"),
        ("p.xyz", " ", None),
        ("p.txt", "\t", "# x y z"),
        ("p2.txt", ", ", "px py pz extra"),
    ],
)
def test_text_round_trip(tmp_path, pts, name, sep, header):
    lines = [] if header is None else [header]
    lines += [sep.join(f"{v:.17g}" for v in row) for row in pts]
    f = tmp_path / name
    f.write_text("\n".join(lines) + "\n")
    np.testing.assert_array_equal(read_points(f), pts)


def test_text_extra_columns_ignored(tmp_path):
    f = tmp_path / "p.xyz"
    f.write_text("1 2 3 10 11\n4 5 6 12 13\n")
    np.testing.assert_array_equal(read_points(f), [[1, 2, 3], [4, 5, 6]])


def test_stdin(monkeypatch, pts):
    text = "x y z\n" + "\n".join(" ".join(repr(float(v)) for v in row) for row in pts)
    monkeypatch.setattr(sys, "stdin", io.StringIO(text))
    np.testing.assert_array_equal(read_points("-"), pts)


def test_stdin_empty(monkeypatch):
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))
    with pytest.raises(HnfError, match="no points"):
        read_points("-")


def test_stdin_terminal(monkeypatch):
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.setattr(sys, "stdin", Tty("1 2 3"))
    with pytest.raises(HnfUsageError, match="terminal"):
        read_points("-")


# ----------------------------------------------------------------------------- errors


def test_missing_file(tmp_path):
    # a missing input file is a runtime failure (exit 1), like a missing checkpoint or mesh
    with pytest.raises(HnfError, match="does not exist") as info:
        read_points(tmp_path / "nope.npy")
    assert not isinstance(info.value, HnfUsageError)


def test_folder(tmp_path):
    with pytest.raises(HnfError, match="folder") as info:
        read_points(tmp_path)
    assert not isinstance(info.value, HnfUsageError)


def test_unknown_extension_lists_supported(tmp_path):
    f = tmp_path / "p.json"
    f.write_text("[]")
    with pytest.raises(HnfUsageError, match=r"unknown extension.*\.npy.*\.csv"):
        read_points(f)


@pytest.mark.parametrize("name", ["bad.npy", "bad.h5", "bad.ply"])
def test_unreadable(tmp_path, name):
    f = tmp_path / name
    f.write_bytes(b"\x00\x01garbage that is no real file\xff" * 3)
    with pytest.raises(HnfError, match="cannot read"):
        read_points(f)


def test_empty_text(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("x,y,z\n")
    with pytest.raises(HnfError, match="no points"):
        read_points(f)


def test_zero_rows_npy(tmp_path):
    f = tmp_path / "p.npy"
    np.save(f, np.zeros((0, 3)))
    with pytest.raises(HnfError, match="zero rows"):
        read_points(f)


@pytest.mark.parametrize("shape", [(10, 2), (10,), (2, 3, 3)])
def test_wrong_shape(tmp_path, shape):
    f = tmp_path / "p.npy"
    np.save(f, np.zeros(shape))
    with pytest.raises(HnfError, match=r"shape .* expected \(N, 3\)"):
        read_points(f)


def test_too_few_text_columns(tmp_path):
    f = tmp_path / "p.xyz"
    f.write_text("1 2 3\n4 5\n")
    with pytest.raises(HnfError, match="line 2.*column"):
        read_points(f)


def test_bad_number_in_text(tmp_path):
    f = tmp_path / "p.xyz"
    f.write_text("x y z\n1 2 3\n4 abc 6\n")
    with pytest.raises(HnfError, match="line 3.*'abc'"):
        read_points(f)


def test_nan_and_inf_rows_counted(tmp_path, pts):
    bad = pts.copy()
    bad[2, 0] = np.nan
    bad[7, 2] = np.inf
    bad[7, 1] = np.nan
    f = tmp_path / "p.npy"
    np.save(f, bad)
    with pytest.raises(HnfError, match="2 of 25 rows hold NaN or infinite"):
        read_points(f)


def test_nan_in_text(tmp_path):
    f = tmp_path / "p.txt"
    f.write_text("1 2 3\nnan 1 1\n")
    with pytest.raises(HnfError, match="1 of 2 rows"):
        read_points(f)


@pytest.mark.parametrize("dim", [0, -1, 1.5, True])
def test_bad_dim(tmp_path, dim):
    with pytest.raises(HnfUsageError, match="dim"):
        read_points(tmp_path / "p.npy", dim=dim)


def test_parse_points_text_comments_and_blank_lines():
    out = parse_points_text("# comment\n\n1,2,3\n# more\n4 5 6\n", dim=3)
    np.testing.assert_array_equal(out, [[1, 2, 3], [4, 5, 6]])


def test_check_in_domain():
    check_in_domain(np.array([[0.0, 1.0, -1.0], [0.5, 0.5, 0.5]]))
    with pytest.raises(HnfUsageError, match=r"2 of 3 points lie outside .*mesh's original frame"):
        check_in_domain(np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, -3.0, 0.0]]))
    with pytest.raises(HnfUsageError, match=r"\[-2, 2\]\^2"):
        check_in_domain(np.array([[3.0, 0.0]]), bound=2.0)
