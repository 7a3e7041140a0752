"""hnf mesh: block-wise marching cubes, snapping, vertex normals, the mesh writers and the command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from hnf_cli.evaluation.ground_truth import vertex_normals
from hnf_cli.geometry.extraction import extract_surface, snap_to_surface
from hnf_cli.io.mesh_files import write_mesh
from tests.conftest import assert_one_line_error, run_cli
from tests.reliability_support import CENTER, RADIUS, listing, tiny_field


def torus_sdf(x: torch.Tensor) -> torch.Tensor:
    q = torch.stack([torch.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2) - 0.5, x[:, 2]], dim=-1)
    return q.norm(dim=-1) - 0.2


def sphere_sdf(x: torch.Tensor) -> torch.Tensor:
    return x.norm(dim=-1) - 0.6


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_field(tmp_path_factory)


@pytest.mark.parametrize("sdf, euler", [(sphere_sdf, 2), (torus_sdf, 0)])
def test_blocks_join_into_the_single_block_mesh(sdf, euler):
    whole, whole_faces, stats_whole = extract_surface(sdf, 48, block=47)
    assert stats_whole.blocks == 1
    for block in (5, 8, 16):
        v, f, stats = extract_surface(sdf, 48, block=block)
        assert stats.blocks_skipped > 0 or block == 16  # 3^3 blocks of 16 cells: all near the surface
        mesh = trimesh.Trimesh(v, f, process=False)
        assert mesh.is_watertight and mesh.euler_number == euler
        assert len(v) == len(whole) and len(f) == len(whole_faces)
        # the same vertices up to float32 rounding (a sample evaluated in another batch rounds differently)
        np.testing.assert_allclose(np.sort(v, axis=0), np.sort(whole, axis=0), atol=1e-6)


def test_vertices_lie_on_the_level_set_and_normals_point_outward():
    v, f, _ = extract_surface(torus_sdf, 40, block=8)
    values = torus_sdf(torch.from_numpy(v)).numpy()
    cell = 2 / 39
    assert np.abs(values).max() < 0.1 * cell  # linear interpolation of a smooth SDF: well under a cell
    x = torch.from_numpy(v).requires_grad_(True)
    (g,) = torch.autograd.grad(torus_sdf(x).sum(), x)
    cosines = (vertex_normals(v, f) * g.numpy()).sum(axis=1)
    assert cosines.min() > 0.95


def test_snapping_moves_vertices_onto_the_zero_level_set():
    v, _, _ = extract_surface(sphere_sdf, 24, block=8)
    snapped, residual = snap_to_surface(sphere_sdf, v, steps=3, max_step=2 / 23)
    assert residual["mean_abs_value_after"] < 1e-3 * residual["mean_abs_value_before"]
    np.testing.assert_allclose(np.linalg.norm(snapped, axis=1), 0.6, atol=1e-6)


def test_a_field_without_surface_is_refused():
    from hnf_cli.errors import HnfError

    with pytest.raises(HnfError, match="no zero crossing"):
        extract_surface(lambda x: x.norm(dim=-1) + 1.0, 24)


def _read_ply(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """An independent reader of binary little-endian PLY, written from the format's definition."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    types = {"float": "<f4", "double": "<f8", "uchar": "u1", "int": "<i4"}
    elements: list[tuple[str, int, list]] = []
    for line in header[2:]:
        words = line.split()
        if words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            elements[-1][2].append(words[1:])
    (vname, nv, vprops), (fname, nf, fprops) = elements
    assert vname == "vertex" and fname == "face"
    vdtype = np.dtype([(p[1], types[p[0]]) for p in vprops])
    vertices = np.frombuffer(data, dtype=vdtype, count=nv, offset=end)
    assert fprops == [["list", "uchar", "int", "vertex_indices"]]
    fdtype = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    faces = np.frombuffer(data, dtype=fdtype, count=nf, offset=end + nv * vdtype.itemsize)
    assert (faces["n"] == 3).all() and end + nv * vdtype.itemsize + nf * fdtype.itemsize == len(data)
    return {name: vertices[name] for name in vdtype.names}, faces["i"]


def test_mesh_files_against_independent_readers(tmp_path):
    box = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    n = vertex_normals(v, f)
    quality = v[:, 2].copy()
    colors = (np.arange(len(v) * 3).reshape(-1, 3) % 256).astype(np.uint8)
    write_mesh(tmp_path / "m.ply", v, f, normals=n, scalars={"mean_curvature": quality, "quality": quality},
               colors=colors)
    props, faces = _read_ply(tmp_path / "m.ply")
    assert list(props) == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "mean_curvature", "quality"]
    np.testing.assert_allclose(np.column_stack([props["x"], props["y"], props["z"]]), v, atol=1e-6)
    np.testing.assert_allclose(np.column_stack([props["nx"], props["ny"], props["nz"]]), n, atol=1e-6)
    np.testing.assert_array_equal(np.column_stack([props["red"], props["green"], props["blue"]]), colors)
    np.testing.assert_allclose(props["quality"], quality, atol=1e-6)
    np.testing.assert_array_equal(faces, f)

    write_mesh(tmp_path / "m.obj", v, f, normals=n)
    lines = (tmp_path / "m.obj").read_text().splitlines()
    vs = np.array([[float(t) for t in line.split()[1:]] for line in lines if line.startswith("v ")])
    vns = np.array([[float(t) for t in line.split()[1:]] for line in lines if line.startswith("vn ")])
    fs = np.array([[int(t.split("//")[0]) - 1 for t in line.split()[1:]] for line in lines if line.startswith("f ")])
    np.testing.assert_allclose(vs, v, atol=1e-8)
    np.testing.assert_allclose(vns, n, atol=1e-6)
    np.testing.assert_array_equal(fs, f)

    write_mesh(tmp_path / "m.off", v, f, colors=colors)
    words = (tmp_path / "m.off").read_text().split()
    assert words[0] == "COFF" and (int(words[1]), int(words[2])) == (len(v), len(f))
    table = np.array(words[4:4 + 7 * len(v)], dtype=float).reshape(len(v), 7)
    np.testing.assert_allclose(table[:, :3], v, atol=1e-8)
    np.testing.assert_array_equal(table[:, 3:6], colors)

    write_mesh(tmp_path / "m.glb", v, f, normals=n, colors=colors)
    glb = trimesh.load(tmp_path / "m.glb", force="mesh", process=False)
    assert len(glb.faces) == len(f)


def test_hnf_mesh_end_to_end(tiny, tmp_path, capsys):
    out = tmp_path / "ball.ply"
    code, stdout, err = run_cli(["mesh", str(tiny.checkpoint), "-o", str(out), "--resolution", "40",
                                 "--curvature", "mean", "--mesh", str(tiny.mesh), "--json", "--quiet",
                                 "--k", "64"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    assert report["watertight"]
    assert report["snap"]["mean_abs_value_after"] < report["snap"]["mean_abs_value_before"]
    props, faces = _read_ply(out)
    vertices = np.column_stack([props["x"], props["y"], props["z"]])
    assert len(vertices) == report["vertices"] and len(faces) == report["faces"]
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    assert report["euler_characteristic"] == len(vertices) - len(edges) + len(faces)
    assert 2 * len(edges) == 3 * len(faces)  # closed: every edge shared by two faces
    # mesh frame: the vertices are on the off-centre sphere the field was fitted to
    radius = np.linalg.norm(vertices - CENTER, axis=1)
    assert abs(np.median(radius) - RADIUS) < 0.05 * RADIUS
    # outward normals and the sphere's mean curvature 1 / R (same sign convention as hnf curvature)
    normals = np.column_stack([props["nx"], props["ny"], props["nz"]])
    # outward (the tiny field is a crude fit: its normals are about 10 degrees off the sphere's)
    assert np.median(((vertices - CENTER) / radius[:, None] * normals).sum(axis=1)) > 0.95
    assert abs(np.median(props["quality"]) - 1 / RADIUS) < 0.3 / RADIUS
    np.testing.assert_array_equal(props["quality"], props["mean_curvature"])
    ref = report["reference"]
    assert {"chamfer", "fscore", "normal_error", "mesh_normal_error"} <= set(ref)
    assert json.loads(out.with_suffix(".report.json").read_text())["vertices"] == report["vertices"]


@pytest.mark.parametrize("args, code, needle", [
    (["--resolution", "8"], 2, "--resolution must be"),
    (["--normals", "magic"], 2, "unknown normals method"),
    (["--curvature", "median"], 2, "unknown curvature"),
    (["-o", "{tmp}/x.xyz"], 2, "must end in one of"),
    (["--sigma", "0"], 2, "--sigma"),
    (["--resolution", "1000000"], 2, "memory budget"),
])
def test_hnf_mesh_bad_input(tiny, tmp_path, capsys, args, code, needle):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    if "-o" not in args:
        args += ["-o", str(tmp_path / "out.ply")]
    before = listing(tmp_path)
    got, _, err = run_cli(["mesh", str(tiny.checkpoint), *args, "--quiet"], capsys)
    assert_one_line_error(got, err, code, needle)
    assert listing(tmp_path) == before


def test_hnf_mesh_refuses_to_overwrite_and_a_field_without_surface(tiny, tmp_path, capsys):
    out = tmp_path / "m.ply"
    out.write_bytes(b"keep")
    got, _, err = run_cli(["mesh", str(tiny.checkpoint), "-o", str(out), "--resolution", "16"], capsys)
    assert got != 0 and "--force" in err and out.read_bytes() == b"keep"

    data = torch.load(tiny.checkpoint, weights_only=True)
    bias = [k for k in data["state_dict"] if k.startswith("mlp.") and k.endswith("bias")][-1]
    data["state_dict"][bias] = data["state_dict"][bias] + 100.0  # positive everywhere: no surface
    empty = tmp_path / "empty.ckpt"
    torch.save(data, empty)
    got, _, err = run_cli(["mesh", str(empty), "-o", str(tmp_path / "e.ply"), "--resolution", "16", "--quiet"],
                          capsys)
    assert_one_line_error(got, err, 1, "no zero crossing")
    assert not (tmp_path / "e.ply").exists()
