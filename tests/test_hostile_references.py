"""Hostile ``--reference`` files, recorded sources and non-regular files (issue 40).

Each crafted input runs the real ``hnf`` command in a child process under an address-space
limit (:func:`tests.test_crafted_files.run_limited`, whose timeout fails a hang): it must exit 1
with one ``error:`` line naming the problem, no traceback, and write nothing. The PLY files
are written here byte by byte from the PLY format's definition (Turk's header: ``format``,
``element NAME COUNT``, ``property TYPE NAME``, ``property list COUNT_TYPE ITEM_TYPE NAME``,
``end_header``), as Open3D (binary little-endian, doubles) and MeshLab (ASCII with comments and
an empty face element) write them, and by trimesh's own exporter; the valid ones must give
their normals to ``--sigma auto --reference``, with the sigma the same cloud gives as NPY.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from tests.conftest import run_cli
from tests.reliability_support import CENTER, RADIUS, tiny_field
from tests.test_crafted_files import assert_refused, run_limited


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_field(tmp_path_factory)


def _names(folder: Path) -> set[str]:
    """Every entry under ``folder``, by name only (a FIFO or device there is not opened)."""
    return {str(Path(root, name).relative_to(folder)) for root, dirs, files in os.walk(folder)
            for name in dirs + files}


def _refused_run(tiny, folder: Path, args: list[str], *needles: str) -> None:
    """Run ``hnf normals`` with ``args`` in ``folder``: refused, and nothing written."""
    before = _names(folder)
    out = folder / "out.h5"
    result = run_limited(["normals", *args, "-o", str(out)], folder)
    assert_refused(result, *needles)
    assert not out.exists() and _names(folder) == before


def _reference_args(tiny, reference: Path | str) -> list[str]:
    return [str(tiny.checkpoint), "--n", "64", "--sigma", "auto", "--reference", str(reference)]


def _ply(path: Path, fmt: str, elements: list[tuple[str, int, list[str]]], data: bytes) -> Path:
    """A PLY file with the given header (element name, count, property lines) and data bytes."""
    lines = ["ply", f"format {fmt} 1.0", "comment written by hnf's tests"]
    for name, count, properties in elements:
        lines += [f"element {name} {count}", *properties]
    path.write_bytes(("\n".join([*lines, "end_header"]) + "\n").encode("ascii") + data)
    return path


XYZ = ["property float x", "property float y", "property float z"]
NORMALS = ["property float nx", "property float ny", "property float nz"]
FACE_LIST = ["property list uchar int vertex_indices"]


def _sphere_cloud(n: int = 1200) -> tuple[np.ndarray, np.ndarray]:
    """(points, unit normals) on the tiny field's sphere with a little noise, float32-exact."""
    rng = np.random.default_rng(3)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = CENTER + RADIUS * normals + rng.normal(scale=2e-3, size=(n, 3))
    return points.astype(np.float32).astype(np.float64), normals.astype(np.float32).astype(np.float64)


# ---------------------------------------------------------------------------------------- hostile files


def _vertex_bomb_binary(folder: Path) -> Path:
    return _ply(folder / "bomb.ply", "binary_little_endian", [("vertex", 10**12, XYZ)], bytes(1000))


def _vertex_bomb_ascii(folder: Path) -> Path:
    return _ply(folder / "bomb.ply", "ascii", [("vertex", 10**12, XYZ)], b"0 0 0\n" * 100)


def _face_bomb(folder: Path) -> Path:
    vertices = np.zeros((4, 3), "<f4").tobytes()
    return _ply(folder / "faces.ply", "binary_little_endian", [("vertex", 4, XYZ), ("face", 10**12, FACE_LIST)],
                vertices + bytes([3, 0, 0, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0]))


def _bad_count(folder: Path) -> Path:
    return _ply(folder / "count.ply", "ascii", [("vertex", -5, XYZ)], b"0 0 0\n")


def _no_end_header(folder: Path) -> Path:
    path = folder / "open.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n" + b"comment x\n" * 8000)
    return path


def _face_out_of_range(folder: Path) -> Path:
    text = "0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 7\n"
    return _ply(folder / "range.ply", "ascii", [("vertex", 4, XYZ), ("face", 2, FACE_LIST)], text.encode())


def _hdf5_without_points(folder: Path) -> Path:
    with h5py.File(folder / "normals-only.h5", "w") as f:
        f["normals"] = np.tile([0.0, 0.0, 1.0], (100, 1))
    return folder / "normals-only.h5"


def _dev_zero(folder: Path) -> Path:
    os.symlink("/dev/zero", folder / "zero.ply")
    return folder / "zero.ply"


def _fifo(folder: Path) -> Path:
    os.mkfifo(folder / "pipe.ply")  # no writer: opening it for reading would block
    return folder / "pipe.ply"


REFERENCE_CASES = {
    "ply-vertex-bomb-binary": (_vertex_bomb_binary, "1,000,000,000,000 vertex"),
    "ply-vertex-bomb-ascii": (_vertex_bomb_ascii, "1,000,000,000,000 vertex"),
    "ply-face-bomb": (_face_bomb, "1,000,000,000,000 face"),
    "ply-negative-count": (_bad_count, "non-negative integer count"),
    "ply-no-end-header": (_no_end_header, "no PLY end_header"),
    "ply-face-out-of-range": (_face_out_of_range, "refers to vertex 7 but the file has 4 vertices"),
    "hdf5-without-points": (_hdf5_without_points, "no dataset 'points' (it holds normals)"),
    "dev-zero-symlink": (_dev_zero, "is a character device, not a regular file"),
    "fifo-without-writer": (_fifo, "is a FIFO (named pipe), not a regular file"),
}


@pytest.mark.parametrize("case", sorted(REFERENCE_CASES))
def test_hostile_reference_is_refused(tiny, tmp_path, case):
    make, needle = REFERENCE_CASES[case]
    _refused_run(tiny, tmp_path, _reference_args(tiny, make(tmp_path)), needle)


def test_a_socket_reference_is_refused(tiny, tmp_path):
    path = tmp_path / "ref.ply"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        server.bind(str(path))
    except OSError as exc:  # e.g. a path longer than AF_UNIX allows
        server.close()
        pytest.skip(f"cannot create a unix socket at {path}: {exc}")
    try:
        _refused_run(tiny, tmp_path, _reference_args(tiny, path), "is a socket, not a regular file")
    finally:
        server.close()


@pytest.mark.parametrize("kind", ["dev-zero", "fifo", "fifo-in-a-run"])
def test_a_non_regular_checkpoint_is_refused(tiny, tmp_path, kind):
    path = tmp_path / "field.ckpt"
    if kind == "dev-zero":
        os.symlink("/dev/zero", path)
    elif kind == "fifo":
        os.mkfifo(path)
    else:  # a nerfstudio run whose step checkpoint is a FIFO: found by its layout, refused unopened
        (tmp_path / "run" / "nerfstudio_models").mkdir(parents=True)
        (tmp_path / "run" / "config.yml").write_text("method_name: neus-facto\n")
        path = tmp_path / "run" / "nerfstudio_models" / "step-000000100.ckpt"
        os.mkfifo(path)
    what = "character device" if kind == "dev-zero" else "FIFO (named pipe)"
    _refused_run(tiny, tmp_path, [str(path), "--n", "64"], f"{path} is a {what}, not a regular file")


def test_load_checkpoint_refuses_a_fifo_unopened(tmp_path):
    from hnf_cli.errors import HnfError
    from hnf_cli.fields.checkpoint import load_checkpoint

    os.mkfifo(tmp_path / "pipe.ckpt")
    with pytest.raises(HnfError, match=r"checkpoint .*pipe\.ckpt is a FIFO \(named pipe\), not a regular file"):
        load_checkpoint(tmp_path / "pipe.ckpt")


@pytest.mark.parametrize("suffix", [".h5", ".xyz"])
def test_a_fifo_as_points_is_refused(tiny, tmp_path, suffix):
    path = tmp_path / f"points{suffix}"
    os.mkfifo(path)
    _refused_run(tiny, tmp_path, [str(tiny.checkpoint), "--points", str(path)], "is a FIFO (named pipe)")


# ---------------------------------------------------------------------------------------- recorded sources


def _with_source(tiny, folder: Path, source) -> Path:
    data = torch.load(tiny.checkpoint, weights_only=True)
    data["source"] = source
    path = folder / "edited.ckpt"
    torch.save(data, path)
    return path


def _analytic(**params):
    return {"kind": "analytic", "shape": "sphere", "params": params}


SOURCE_CASES = {
    "path-number": ({"kind": "mesh", "path": 12345, "sha256": "0" * 64}, "source path is an int (12345)"),
    "kind-list": ({"kind": ["mesh"], "path": "ball.obj"}, "source kind is a list"),
    "source-string": ("ball.obj", "its source record is a str"),
    "params-string": ({"kind": "analytic", "shape": "sphere", "params": "radius=1"}, "params are a str"),
    "radius-1e308": (_analytic(radius=1e308), "radius = 1e+308 is outside 0.1..1"),
    "radius-nan": (_analytic(radius=float("nan")), "parameter 'radius' is a float (nan), not a finite number"),
    "unknown-param": (_analytic(side=0.5), "shape sphere has no parameter 'side'"),
    "torus-inverted": ({"kind": "analytic", "shape": "torus", "params": {"major": 0.2, "minor": 0.3}},
                       "minor < major"),
}


@pytest.mark.parametrize("case", sorted(SOURCE_CASES))
def test_a_malformed_recorded_source_is_refused(tiny, tmp_path, case):
    source, needle = SOURCE_CASES[case]
    ckpt = _with_source(tiny, tmp_path, source)
    _refused_run(tiny, tmp_path, [str(ckpt), "--n", "64", "--sigma", "auto", "--reference", "source"], needle)


@pytest.mark.parametrize(("source", "needle"), [
    ({"kind": "mesh", "path": "ball.obj", "sha256": 7}, "source sha256 is an int"),
    (_analytic(radius="0.5"), "parameter 'radius' is a str"),
    (_analytic(radius=True), "parameter 'radius' is a bool"),
    (_analytic(radius=-0.5), "radius = -0.5 is outside"),
    ({"kind": "analytic", "shape": "klein bottle", "params": {}}, "unknown shape 'klein bottle'"),
    ({"kind": "analytic", "params": {}}, "names no shape"),
])
def test_more_malformed_sources_in_the_library(source, needle):
    """The same checks in-process (each class above also runs as a child process)."""
    from types import SimpleNamespace

    from hnf_cli.errors import HnfError
    from hnf_cli.evaluation.reference import read_reference

    ckpt = SimpleNamespace(center=[0.0, 0.0, 0.0], scale=1.0, source=source)
    with pytest.raises(HnfError) as caught:
        read_reference("source", ckpt)
    assert type(caught.value) is HnfError and needle in str(caught.value) and "\n" not in str(caught.value)


def test_a_valid_analytic_source_still_gives_exact_samples():
    from types import SimpleNamespace

    from hnf_cli.evaluation.reference import read_reference

    ckpt = SimpleNamespace(center=[0.0, 0.0, 0.0], scale=1.0, source=_analytic(radius=0.5))
    reference = read_reference("source", ckpt)
    assert reference.description["kind"] == "analytic shape"
    np.testing.assert_allclose(np.linalg.norm(reference.points, axis=1), 0.5, atol=1e-12)


def test_shape_bounds_in_the_library():
    from hnf_cli.errors import HnfUsageError
    from hnf_cli.geometry.shapes import SHAPE_BOUNDS, make_shape

    assert make_shape("sphere", radius=1).radius == 1.0 and make_shape("torus").params() == {"major": 0.55,
                                                                                             "minor": 0.25}
    for name, bounds in SHAPE_BOUNDS.items():
        for key, (low, high) in bounds.items():
            with pytest.raises(HnfUsageError, match=key):
                make_shape(name, **{key: low / 2})
            with pytest.raises(HnfUsageError, match=key):
                make_shape(name, **{key: high * 2})
    with pytest.raises(HnfUsageError, match="finite number"):
        make_shape("sphere", radius=True)


# ---------------------------------------------------------------------------------------- valid PLY clouds


def _open3d_binary(folder: Path, points: np.ndarray, normals: np.ndarray) -> Path:
    """Open3D's write_point_cloud layout: binary little-endian, double x y z and nx ny nz."""
    properties = [f"property double {name}" for name in ("x", "y", "z", "nx", "ny", "nz")]
    rows = np.empty(len(points), dtype=[(n, "<f8") for n in ("x", "y", "z", "nx", "ny", "nz")])
    for i, name in enumerate("xyz"):
        rows[name], rows["n" + name] = points[:, i], normals[:, i]
    return _ply(folder / "open3d.ply", "binary_little_endian", [("vertex", len(points), properties)],
                rows.tobytes())


def _meshlab_ascii(folder: Path, points: np.ndarray, normals: np.ndarray) -> Path:
    """MeshLab's (VCG) ASCII layout: comments, float x y z nx ny nz, an empty face element."""
    path = folder / "meshlab.ply"
    header = ["ply", "format ascii 1.0", "comment VCGLIB generated", f"element vertex {len(points)}", *XYZ,
              *NORMALS, "element face 0", *FACE_LIST, "end_header"]
    body = "".join(" ".join(f"{v:.9g}" for v in row) + " \n" for row in np.c_[points, normals])
    path.write_text("\n".join(header) + "\n" + body, encoding="ascii")
    return path


def _trimesh_export(folder: Path, points: np.ndarray, normals: np.ndarray) -> Path:
    """trimesh's own PLY exporter (a face-less Trimesh with vertex normals)."""
    import trimesh

    path = folder / "trimesh.ply"
    mesh = trimesh.Trimesh(points, np.zeros((0, 3), dtype=np.int64), vertex_normals=normals, process=False)
    path.write_bytes(mesh.export(file_type="ply", vertex_normal=True))
    return path


def _chosen(tiny, tmp_path, reference: Path, capsys) -> dict:
    out = tmp_path / f"{reference.stem}.h5"
    code, stdout, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sigma", "auto",
                                 "--reference", reference, "-o", out, "--json", "-q"], capsys)
    assert code == 0, err
    assert "without normals" not in err
    return json.loads(stdout)


def test_ply_clouds_give_their_normals_and_the_npy_sigma(tiny, tmp_path, capsys):
    points, normals = _sphere_cloud()
    np.save(tmp_path / "cloud.npy", np.c_[points, normals])
    expected = _chosen(tiny, tmp_path, tmp_path / "cloud.npy", capsys)
    assert expected["sigma_selection"]["reference"]["normals"] == "file"
    for write in (_open3d_binary, _meshlab_ascii, _trimesh_export):
        report = _chosen(tiny, tmp_path, write(tmp_path, points, normals), capsys)
        reference = report["sigma_selection"]["reference"]
        assert reference["kind"] == "point cloud" and reference["normals"] == "file", (write.__name__, reference)
        assert reference["count"] == len(points)
        assert report["settings"]["sigma"] == expected["settings"]["sigma"], write.__name__


def test_ply_normals_in_every_trimesh_layout(tmp_path):
    """The same normals come back from the binary (structured array) and ASCII (dict of columns)
    layouts trimesh gives, and from PCL's normal_x names."""
    import trimesh

    from hnf_cli.evaluation.reference import ply_vertex_normals

    points, normals = _sphere_cloud(50)
    pcl = _ply(tmp_path / "pcl.ply", "ascii", [("vertex", 50, XYZ + [f"property float normal_{a}" for a in "xyz"])],
               "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in np.c_[points, normals]).encode())
    for path in (_open3d_binary(tmp_path, points, normals), _meshlab_ascii(tmp_path, points, normals),
                 _trimesh_export(tmp_path, points, normals), pcl):
        loaded = trimesh.load(str(path), process=False)
        read = ply_vertex_normals(loaded, 50)
        assert read is not None, path.name
        np.testing.assert_allclose(read, normals, atol=1e-6, err_msg=path.name)
    bare = _ply(tmp_path / "bare.ply", "ascii", [("vertex", 2, XYZ)], b"0 0 0\n1 1 1\n")
    assert ply_vertex_normals(trimesh.load(str(bare), process=False), 2) is None


# ------------------------------------------------- side files, HDF5 links, NPY dtypes, PLY list counts


def _obj_mtllib_fifo(folder: Path) -> Path:
    os.mkfifo(folder / "m.mtl")  # no writer: trimesh's resolver would block on it (and swallow SIGTERM)
    (folder / "tri.obj").write_text("mtllib m.mtl\nusemtl a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return folder / "tri.obj"


def _hdf5_external_fifo(folder: Path) -> Path:
    os.mkfifo(folder / "raw.bin")
    with h5py.File(folder / "ext.h5", "w") as f:
        f.create_dataset("points", shape=(100, 3), dtype="f8", external=[(str(folder / "raw.bin"), 0, 2400)])
    return folder / "ext.h5"


@pytest.mark.parametrize("make, needle", [
    (_obj_mtllib_fifo, None),  # read without its materials: a triangle is a valid reference
    (_hdf5_external_fifo, "keeps its data in other files (external storage)"),
], ids=["obj-mtllib-fifo", "hdf5-external-fifo"])
def test_side_files_naming_a_fifo_do_not_hang(tiny, tmp_path, make, needle):
    """Run as the real command: before the fix each blocked forever on the FIFO."""
    result = run_limited(["normals", str(tiny.checkpoint), "--n", "64", "--sigma", "auto", "--reference",
                          str(make(tmp_path)), "-o", str(tmp_path / "out.h5")], tmp_path)
    if needle is None:
        assert result.returncode == 0, result.stderr[-2000:]
    else:
        assert_refused(result, needle)


def test_mesh_loading_opens_no_material_or_buffer_file(tmp_path):
    """An OBJ's mtllib is not read (plain trimesh reads it), a glTF's buffer uri is refused."""
    import trimesh

    from hnf_cli.errors import HnfError
    from hnf_cli.geometry.mesh import load_mesh, load_trimesh

    (tmp_path / "m.mtl").write_text("newmtl a\nKd 1 0 0\n")
    obj = tmp_path / "tri.obj"
    obj.write_text("mtllib m.mtl\nusemtl a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert getattr(trimesh.load(str(obj), process=False).visual, "material", None) is not None  # the premise
    loaded = load_trimesh(obj, process=False)
    assert getattr(loaded.visual, "material", None) is None and len(loaded.faces) == 1
    for name, data in trimesh.exchange.gltf.export_gltf(trimesh.creation.box()).items():
        (tmp_path / name).write_bytes(data)
    with pytest.raises(HnfError, match="does not read files a mesh refers to") as info:
        load_mesh(tmp_path / "model.gltf")
    assert "\n" not in str(info.value)


def _h5(folder: Path, name: str, write) -> Path:
    with h5py.File(folder / name, "w") as f:
        write(f)
    return folder / name


def _virtual(f) -> None:
    with h5py.File(Path(f.filename).with_name("other.h5"), "w") as other:
        other["p"] = np.ones((5, 3))
    layout = h5py.VirtualLayout(shape=(5, 3), dtype="f8")
    layout[:] = h5py.VirtualSource(str(Path(f.filename).with_name("other.h5")), "p", shape=(5, 3))
    f.create_virtual_dataset("points", layout)


HDF5_CASES = {
    "external-link": (lambda f: f.__setitem__("points", h5py.ExternalLink("/dev/zero", "p")), "ExternalLink"),
    "soft-link": (lambda f: (f.__setitem__("data", np.ones((5, 3))), f.__setitem__("points", h5py.SoftLink("/data"))),
                  "SoftLink"),
    "external-storage": (lambda f: f.create_dataset("points", shape=(100, 3), dtype="f8",
                                                    external=[("/dev/zero", 0, h5py.h5f.UNLIMITED)]),
                         "external storage"),
    "virtual": (_virtual, "(virtual)"),
    "string-normals": (lambda f: (f.__setitem__("points", np.ones((5, 3))),
                                  f.create_dataset("normals", shape=(5, 3), dtype="S100000000")),
                       "dataset 'normals': its dtype is |S100000000"),
    "string-points": (lambda f: f.create_dataset("points", shape=(3, 3), dtype="S100000000"),
                      "not a numeric (float or integer)"),
}


@pytest.mark.parametrize("case", sorted(HDF5_CASES))
def test_hdf5_links_and_foreign_storage_are_refused(tmp_path, case):
    from types import SimpleNamespace

    from hnf_cli.errors import HnfError
    from hnf_cli.evaluation.reference import read_reference
    from hnf_cli.io.point_stream import open_points

    write, needle = HDF5_CASES[case]
    path = _h5(tmp_path, "ref.h5", write)
    with pytest.raises(HnfError, match=None) as info:
        read_reference(path, SimpleNamespace(center=[0, 0, 0], scale=1.0, source=None))
    assert needle in str(info.value) and "\n" not in str(info.value)
    if case != "string-normals":  # the streamed reader (hnf normals --points) checks the same
        with pytest.raises(HnfError, match=None) as info:
            open_points(path)
        assert needle in str(info.value)


def _npy(path: Path, descr: str, shape: tuple, data: bytes) -> Path:
    """A .npy file written from the format's definition (magic, version 1.0, padded header dict)."""
    header = f"{{'descr': {descr!r}, 'fortran_order': False, 'shape': {shape!r}, }}"
    header += " " * (63 - (10 + len(header)) % 64) + "\n"
    path.write_bytes(b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + data)
    return path


@pytest.mark.parametrize("descr, shape, needle", [
    ("|V1000000000", (4, 3), "its dtype is |V1000000000"),
    ("|O", (3, 3), "its dtype is object"),
    ("<f8", (200000000, 3), "declares shape (200000000, 3) of float64 (4,800,000,000 bytes) but the file holds 64"),
])
def test_npy_dtype_and_size_are_checked_from_the_header(tmp_path, descr, shape, needle):
    from hnf_cli.errors import HnfError
    from hnf_cli.io.point_stream import open_points
    from hnf_cli.io.points import read_points

    path = _npy(tmp_path / "p.npy", descr, shape, bytes(64))
    for read in (read_points, open_points):
        with pytest.raises(HnfError, match=None) as info:
            read(path)
        assert needle in str(info.value) and "\n" not in str(info.value), read.__name__
    good = _npy(tmp_path / "good.npy", "<f4", (2, 3), np.arange(6, dtype="<f4").tobytes())
    np.testing.assert_array_equal(read_points(good), np.load(good).astype(np.float64))


@pytest.mark.parametrize("fmt, elements, data, needle", [
    ("binary_little_endian", [("vertex", 3, XYZ), ("face", 2, ["property list uint int vertex_indices"])],
     np.eye(3, dtype="<f4").tobytes() + np.array([3, 0, 1, 2, 2**28, 0, 0, 0], "<u4").tobytes(),
     "face row 1 declares 268,435,456 vertex_indices but the rows hold 3"),
    ("ascii", [("vertex", 3, XYZ), ("face", 1, FACE_LIST)], b"0 0 0\n1 0 0\n0 1 0\n4000000000 0 1 2\n",
     "face row 0 declares 4000000000 list items but holds 3"),
], ids=["binary", "ascii"])
def test_ply_face_rows_must_hold_their_declared_counts(tmp_path, fmt, elements, data, needle):
    from types import SimpleNamespace

    from hnf_cli.errors import HnfError
    from hnf_cli.evaluation.reference import read_reference

    path = _ply(tmp_path / "faces.ply", fmt, elements, data)
    with pytest.raises(HnfError, match=None) as info:
        read_reference(path, SimpleNamespace(center=[0, 0, 0], scale=1.0, source=None))
    assert needle in str(info.value) and "\n" not in str(info.value)
    mixed = _ply(tmp_path / "mixed.ply", "ascii", [("vertex", 4, XYZ), ("face", 2, FACE_LIST)],
                 b"0 0 0\n1 0 0\n0 1 0\n1 1 0\n3 0 1 2\n4 0 1 3 2\n")  # triangles and quads are fine
    assert read_reference(mixed, SimpleNamespace(center=[0, 0, 0], scale=1.0, source=None)).description["kind"] \
        == "mesh"
