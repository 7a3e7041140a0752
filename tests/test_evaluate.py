"""`hnf evaluate`, `hnf sweep-sigma`, the telescopic search and metric edge cases."""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest
import torch
import trimesh

from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth
from hnf_cli.evaluation.metrics import angular_accuracy, curvature_rre, mean_angle_deg
from hnf_cli.evaluation.sweep import SIGMA_GRID, telescopic_search
from hnf_cli.fields.checkpoint import Checkpoint, file_sha256, save_checkpoint
from hnf_cli.fields.field import HybridField
from hnf_cli.geometry.mesh import load_mesh, normalization_transform
from hnf_cli.geometry.sdf_samples import mesh_pool
from hnf_cli.training.train import TrainConfig, train_sdf
from tests.conftest import assert_one_line_error, run_cli, small_config


@pytest.fixture(scope="module")
def sphere_mesh_field(tmp_path_factory):
    """An icosphere mesh (radius 2, off-centre) and a small field trained on it."""
    root = tmp_path_factory.mktemp("eval")
    mesh_path = root / "ball.obj"
    ball = trimesh.creation.icosphere(subdivisions=4, radius=2.0)
    ball.apply_translation([1.0, 0.0, -1.0])
    ball.export(mesh_path)
    mesh = load_mesh(mesh_path)
    center, scale = normalization_transform(mesh.vertices)
    pool = mesh_pool(mesh, center, scale, 2**15, 1024, seed=0)
    torch.manual_seed(0)
    field = HybridField(small_config("ngp"))
    train_sdf(field, pool, TrainConfig(steps=150, batch=4096))
    ckpt = root / "ball.ckpt"
    save_checkpoint(Checkpoint(field=field, center=list(center), scale=scale,
                               source={"kind": "mesh", "path": str(mesh_path), "sha256": file_sha256(mesh_path)}),
                    ckpt)
    return mesh_path, ckpt


def test_aa_threshold_and_sign():
    gt = np.tile([[0.0, 0.0, 1.0]], (2, 1))
    a = math.radians(1.5)
    pred = np.array([[math.sin(a), 0.0, math.cos(a)], [0.0, 0.0, 1.0]])
    assert angular_accuracy(pred[:1], gt[:1], 1.0) == 0.0
    assert angular_accuracy(pred[:1], gt[:1], 2.0) == 100.0
    assert abs(mean_angle_deg(-gt, gt) - 180.0) < 1e-9
    np.testing.assert_allclose(curvature_rre(np.array([3.0, 0.5, -2.0]), np.array([2.0, 0.25, 4.0])),
                               [0.5, 0.25, 1.5])


def test_telescopic_search_finds_known_minimum():
    target = 3e-3
    calls = []

    def objective(sigma):
        calls.append(sigma)
        return 1.0 + (math.log10(sigma) - math.log10(target)) ** 2

    result = telescopic_search(objective, SIGMA_GRID, fine=20)
    assert len(calls) == 7 + 20 - 1 or len(calls) == 7 + 20  # the bracket ends may repeat coarse values
    assert result.bracket == (1e-3, 1e-2)
    # the fine grid in [1e-3, 1e-2] has spacing 4.7e-4: the best point is the nearest to 3e-3
    assert abs(result.best - target) < 4.8e-4
    assert result.best_score == min(s for _, s in result.curve)
    nan_result = telescopic_search(lambda s: float("nan") if s > 1e-3 else s, SIGMA_GRID, fine=0)
    assert nan_result.best == 1e-5


def test_ground_truth_cache_invalidated_when_mesh_changes(tmp_path, monkeypatch):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "cache"))
    path = tmp_path / "m.obj"
    trimesh.creation.icosphere(subdivisions=3, radius=1.0).export(path)
    first = cached_mesh_ground_truth(path, n_samples=500, seed=0)
    again = cached_mesh_ground_truth(path, n_samples=500, seed=0)
    assert np.array_equal(first["points"], again["points"])
    assert len(list((tmp_path / "cache").rglob("*.h5"))) == 1
    trimesh.creation.icosphere(subdivisions=3, radius=2.0).export(path)
    changed = cached_mesh_ground_truth(path, n_samples=500, seed=0)
    assert abs(np.linalg.norm(changed["points"], axis=1).mean() - 2.0) < 0.05
    assert len(list((tmp_path / "cache").rglob("*.h5"))) == 2


def test_evaluate_report(tmp_path, capsys, monkeypatch, sphere_mesh_field):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "cache"))
    mesh_path, ckpt = sphere_mesh_field
    out = tmp_path / "eval.json"
    code, stdout, err = run_cli(["evaluate", ckpt, "--mesh", mesh_path, "--eval-points", "512", "--k", "32",
                                 "--mc-resolution", "48", "-o", out, "--json", "--quiet"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    assert report == json.loads(out.read_text())
    methods = [(r["target"], r["method"]) for r in report["rows"]]
    assert methods == [("normals", m) for m in ("ad", "fd", "gad", "sfd", "sfd256", "polyfit")] + \
        [("curvature", "fd"), ("curvature", "polyfit")]
    for row in report["rows"]:
        keys = {"l2", "ang_deg", "aa1", "aa2"} if row["target"] == "normals" else {"rre_mean", "rre_rms"}
        assert keys <= set(row) and row["seconds"] >= 0
    rows = {r["method"]: r for r in report["rows"] if r["target"] == "normals"}
    assert rows["polyfit"]["ang_deg"] < rows["sfd"]["ang_deg"]
    assert {"chamfer", "fscore", "tau", "resolution"} <= set(report["surface"])
    assert report["surface"]["chamfer"] < 0.05 and report["surface"]["fscore"] > 0.3
    assert "| normals | polyfit |" in (tmp_path / "eval.md").read_text()


def test_sweep_sigma_quiet_prints_number(tmp_path, capsys, monkeypatch, sphere_mesh_field):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "cache"))
    mesh_path, ckpt = sphere_mesh_field
    out = tmp_path / "sweep.json"
    code, stdout, err = run_cli(["sweep-sigma", ckpt, "--mesh", mesh_path, "--eval-points", "256", "--k", "16",
                                 "--fine", "3", "-o", out, "--quiet"], capsys)
    assert code == 0, err
    best = float(stdout.strip())
    curve = json.loads(out.read_text())
    assert curve["best"] == pytest.approx(best, rel=1e-5) and len(curve["curve"]) >= 7
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, stdout, err = run_cli(["sweep-sigma", ckpt, "--mesh", mesh_path, "--eval-points", "256", "-m", "fd",
                                 "--target", "curvature", "--fine", "0", "-o", tmp_path / "h.json", "--quiet"],
                                capsys)
    assert code == 0, err
    assert float(stdout) in [2 / 2**i for i in range(5, 10)]


def test_normals_with_mesh_reports_accuracy(tmp_path, capsys, monkeypatch, sphere_mesh_field):
    mesh_path, ckpt = sphere_mesh_field
    code, stdout, err = run_cli(["normals", ckpt, "--mesh", mesh_path, "--n", "128", "--k", "64",
                                 "-o", tmp_path / "n.h5", "--json", "--quiet"], capsys)
    assert code == 0, err
    accuracy = json.loads(stdout)["accuracy"]
    assert accuracy["normals"]["ang_deg"] < 5 and accuracy["distance_to_mesh_mean"] < 0.05
    with h5py.File(tmp_path / "n.h5") as f:
        assert f["normals"].shape == (128, 3)


def test_other_mesh_warns(tmp_path, capsys, sphere_mesh_field):
    _, ckpt = sphere_mesh_field
    other = tmp_path / "other.obj"
    trimesh.creation.icosphere(subdivisions=3, radius=2.0).export(other)
    code, _, err = run_cli(["normals", ckpt, "--mesh", other, "--n", "16", "--k", "16", "-o", tmp_path / "n.h5",
                            "--quiet"], capsys)
    assert code == 0 and "warning" in err and "not the mesh" in err


@pytest.mark.parametrize("args,needle", [
    (["--methods", "ad,magic"], "magic"),
    (["--curvature-methods", "gad"], "gad"),
    (["--sigma", "0"], "--sigma"),
    (["--k", "5"], "--k"),
    (["--mc-resolution", "2"], "--mc-resolution"),
])
def test_evaluate_bad_options(tmp_path, capsys, sphere_mesh_field, args, needle):
    mesh_path, ckpt = sphere_mesh_field
    out = tmp_path / "e.json"
    code, _, err = run_cli(["evaluate", ckpt, "--mesh", mesh_path, "-o", out, "--quiet", *args], capsys)
    assert_one_line_error(code, err, 2, needle)
    assert not out.exists()


def test_sweep_bad_options(tmp_path, capsys, sphere_mesh_field):
    mesh_path, ckpt = sphere_mesh_field
    for args, needle, code_expected in ((["--target", "volume"], "--target", 2), (["-m", "ad"], "--method", 2),
                                        (["--fine", "-1"], "--fine", 2)):
        code, _, err = run_cli(["sweep-sigma", ckpt, "--mesh", mesh_path, "-o", tmp_path / "s.json", *args],
                               capsys)
        assert_one_line_error(code, err, code_expected, needle)
    code, _, err = run_cli(["sweep-sigma", ckpt, "--mesh", tmp_path / "none.obj", "-o", tmp_path / "s.json"],
                           capsys)
    assert_one_line_error(code, err, 1, "does not exist")
