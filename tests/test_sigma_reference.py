"""sigma chosen against the data a field was fitted to (``--sigma auto --reference``, issue 34)."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from hnf_cli.geometry.shapes import Torus, sample_shape_surface
from hnf_cli.operators import polyfit_gradient
from hnf_cli.operators.reference_sigma import ReferenceSearch, pca_normals, select_sigma_from_reference
from tests.conftest import assert_one_line_error, run_cli
from tests.reliability_support import tiny_field
from tests.test_sigma_selection import grid_noise

TORUS = Torus()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_field(tmp_path_factory)


def _noisy_torus():
    noises = [grid_noise(res, 3e-4 * 64 / res, seed=i) for i, res in enumerate((64, 128, 256))]
    return lambda x: (TORUS.sdf(x.double()) + sum(n(x) for n in noises)).float()


def _error(field, points, sigma):
    g = polyfit_gradient(field, points, sigma=sigma, seed=0)
    exact = TORUS.normals(points.double())
    cos = (torch.nn.functional.normalize(g.double(), dim=-1) * exact).sum(-1).clamp(-1, 1)
    return float(torch.rad2deg(torch.arccos(cos)).mean())


def test_an_exact_reference_finds_the_oracles_sigma():
    field = _noisy_torus()
    reference = sample_shape_surface(TORUS, 4000, torch.Generator().manual_seed(1)).float()
    choice = select_sigma_from_reference(field, reference, TORUS.normals(reference.double()).numpy(),
                                         search=ReferenceSearch(points=1024))
    test = sample_shape_surface(TORUS, 1024, torch.Generator().manual_seed(2)).float()  # other points
    ladder = np.geomspace(2e-3, 4e-2, 25)
    errors = [_error(field, test, float(s)) for s in ladder]
    assert _error(field, test, choice.sigma) <= 1.05 * min(errors), (choice.sigma, ladder[int(np.argmin(errors))])
    assert choice.rule == "reference" and not choice.at_ladder_end and choice.points_used > 900
    report = choice.report()
    assert len(report["curve"]) == 13 and report["reference"] == {"trim": 0.5}  # no kind given: a cloud's trim


def test_pca_normals_of_a_plane_and_an_edge():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-1, 1, (4000, 2)), rng.normal(scale=1e-3, size=4000)]
    normals = pca_normals(plane, plane[:50], 16)
    assert np.abs(normals[:, 2]).min() > 0.99
    # points beside a right-angled edge take their own face's plane, not the average of both (45 degrees)
    rng = np.random.default_rng(1)
    face_a = np.c_[rng.uniform(-1, 0, 3000), rng.uniform(-1, 1, 3000), np.zeros(3000)]
    face_b = np.c_[np.zeros(3000), rng.uniform(-1, 1, 3000), rng.uniform(-1, 0, 3000)]
    cloud = np.concatenate([face_a, face_b])
    near_edge = np.c_[np.linspace(-0.1, -0.04, 7), np.linspace(-0.5, 0.5, 7), np.zeros(7)]
    assert np.abs(pca_normals(cloud, near_edge, 32)[:, 2]).min() > 0.95


def test_reference_source_uses_the_training_mesh_and_is_cached(tiny, tmp_path, capsys):
    out = tmp_path / "n.h5"
    code, stdout, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sigma", "auto",
                                 "--reference", "source", "-o", out, "--json", "-q"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    selection = report["sigma_selection"]
    assert selection["rule"] == "reference" and selection["reference"]["kind"] == "training mesh"
    assert selection["points_used"] > 100 and len(selection["curve"]) == 13
    assert report["settings"]["sigma"] == selection["sigma"]
    with h5py.File(out) as f:
        assert json.loads(f.attrs["sigma_selection"])["reference"]["path"] == str(tiny.mesh)
    code, _, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sigma", "auto", "--reference",
                            "source", "-o", tmp_path / "again.h5"], capsys)
    assert code == 0 and "from the cache" in err
    code, stdout, err = run_cli(["curvature", tiny.checkpoint, "--points", tiny.points, "--sigma", "auto",
                                 "--reference", "source", "-o", tmp_path / "c.h5", "--json", "-q"], capsys)
    assert code == 0, err
    assert json.loads(stdout)["sigma_selection"]["criterion_name"].startswith("trimmed mean relative error")


def test_reference_source_missing_warns_and_keeps_the_default(tiny, tmp_path, capsys):
    from hnf_cli.fields.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(tiny.checkpoint)
    moved = tmp_path / "ball.obj"
    shutil.copy(tiny.mesh, moved)
    with open(moved, "a") as handle:
        handle.write("# edited\n")  # another sha256
    ckpt.source = {**ckpt.source, "path": str(moved)}
    save_checkpoint(ckpt, tmp_path / "edited.ckpt")
    code, stdout, err = run_cli(["normals", tmp_path / "edited.ckpt", "--points", tiny.points, "--sigma", "auto",
                                 "--reference", "source", "-o", tmp_path / "n.h5", "--json", "-q"], capsys)
    assert code == 0, err
    assert "missing or has changed" in err
    assert json.loads(stdout)["settings"]["sigma"] == 0.01 and "sigma_selection" not in json.loads(stdout)


def test_point_cloud_references_with_and_without_normals(tiny, tmp_path, capsys):
    import trimesh

    from tests.reliability_support import CENTER, RADIUS

    rng = np.random.default_rng(3)
    directions = rng.normal(size=(3000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = CENTER + RADIUS * directions + rng.normal(scale=2e-3, size=(3000, 3))
    np.save(tmp_path / "cloud.npy", np.c_[points, directions])  # (N, 6): points and normals
    trimesh.PointCloud(points).export(tmp_path / "cloud.ply")  # no normals
    code, stdout, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sigma", "auto",
                                 "--reference", tmp_path / "cloud.npy", "-o", tmp_path / "a.h5", "--json", "-q"],
                                capsys)
    assert code == 0, err
    reference = json.loads(stdout)["sigma_selection"]["reference"]
    assert reference["kind"] == "point cloud" and reference["normals"] == "file"
    # without normals the choice is unreliable (measured): a warning, and the fixed default
    code, stdout, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sigma", "auto",
                                 "--reference", tmp_path / "cloud.ply", "-o", tmp_path / "b.h5", "--json", "-q"],
                                capsys)
    assert code == 0, err
    assert "without normals" in err and json.loads(stdout)["settings"]["sigma"] == 0.01


def test_reference_needs_sigma_auto_and_an_existing_file(tiny, tmp_path, capsys):
    code, _, err = run_cli(["normals", tiny.checkpoint, "--n", "8", "--reference", "source", "-o",
                            tmp_path / "n.h5"], capsys)
    assert_one_line_error(code, err, 2, "--sigma auto")
    code, _, err = run_cli(["normals", tiny.checkpoint, "--n", "8", "--sigma", "auto", "--reference",
                            tmp_path / "absent.ply", "-o", tmp_path / "n.h5"], capsys)
    assert_one_line_error(code, err, 1, "does not exist")
    assert not (tmp_path / "n.h5").exists()


def test_mesh_and_sweep_sigma_take_the_reference(tiny, tmp_path, capsys):
    code, stdout, err = run_cli(["mesh", tiny.checkpoint, "-o", tmp_path / "m.ply", "--resolution", "32", "--sigma",
                                 "auto", "--reference", "source", "--curvature", "mean", "--json", "-q",
                                 "--no-compile"], capsys)
    assert code == 0, err
    selection = json.loads(stdout)["sigma_selection"]
    assert set(selection) == {"normals", "curvature"}
    code, stdout, err = run_cli(["sweep-sigma", tiny.checkpoint, "--reference", "source", "-o", tmp_path / "s.json",
                                 "--json"], capsys)
    assert code == 0, err
    assert json.loads(stdout)["sigma_criterion"]["rule"] == "reference"


def test_a_reference_whose_normals_do_not_match_its_points_is_refused(tiny, tmp_path, capsys):
    import h5py

    with h5py.File(tmp_path / "bad.h5", "w") as f:
        f["points"] = np.random.default_rng(0).random((100, 3))
        f["normals"] = np.zeros((5, 3))
    code, _, err = run_cli(["normals", tiny.checkpoint, "--n", "8", "--sigma", "auto", "--reference",
                            tmp_path / "bad.h5", "-o", tmp_path / "n.h5"], capsys)
    assert_one_line_error(code, err, 1, "normals are not 100 finite 3-vectors")
    assert not (tmp_path / "n.h5").exists()
