"""SDF training: the library loop and the `hnf train` command, including bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from hnf_cli.fields.checkpoint import load_checkpoint
from hnf_cli.fields.field import HybridField
from hnf_cli.geometry.sdf_samples import mesh_pool, shape_pool
from hnf_cli.geometry.shapes import Sphere, Torus
from hnf_cli.training.train import TrainConfig, train_sdf
from tests.conftest import assert_one_line_error, run_cli, small_config

FAST = ["--steps", "4", "--batch", "256", "--pool-size", "4096", "--quiet"]


def test_loss_falls_on_a_sphere():
    torch.manual_seed(0)
    field = HybridField(small_config("ngp"))
    pool = shape_pool(Sphere(0.5), 2**14, 1024, seed=0)
    losses = []
    train_sdf(field, pool, TrainConfig(steps=60, batch=1024, lr=1e-2), progress=lambda s, loss: losses.append(loss))
    assert np.mean(losses[-5:]) < 0.1 * np.mean(losses[:5])


def test_shape_pools_have_exact_sdf():
    torus = Torus()
    pool = shape_pool(torus, 4096, 512, seed=3)
    torch.testing.assert_close(pool.sdf, torus.sdf(pool.points.double()).float(), atol=1e-6, rtol=0)
    assert (pool.sdf[: 4096 // 2] == 0).all()
    assert pool.points.abs().max() <= 1.0 + 1e-6


def test_mesh_pool_signed_distance_sign():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    from hnf_cli.geometry.mesh import Mesh

    mesh = Mesh(np.asarray(box.vertices), np.asarray(box.faces))
    pool = mesh_pool(mesh, np.zeros(3), 1.0, 4096, 256, seed=0)
    inside = (pool.points.abs() < 0.45).all(dim=1)
    outside = (pool.points.abs() > 0.55).any(dim=1)
    assert (pool.sdf[inside] < 0).all() and (pool.sdf[outside] > 0).all()
    # exact SDF of a box; point-cloud-utils works in float32 (measured: |error| <= 1.5e-4
    # within 0.03 of the bunny's surface, up to 2.3e-3 at distance ~1)
    q = pool.points.double().abs() - 0.5
    exact = q.clamp(min=0).norm(dim=1) + q.max(dim=1).values.clamp(max=0)
    near = exact.abs() < 0.05
    torch.testing.assert_close(pool.sdf.double()[near], exact[near], atol=2e-4, rtol=0)
    torch.testing.assert_close(pool.sdf.double(), exact, atol=5e-4, rtol=5e-3)


@pytest.mark.parametrize("arch", ["ngp", "dense", "triplane"])
def test_train_command_writes_loadable_checkpoint(tmp_path, capsys, arch):
    out = tmp_path / f"{arch}.ckpt"
    code, stdout, err = run_cli(["train", "--shape", "sphere", "-o", out, "--arch", arch, *FAST, "--json"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    for key in ("seconds", "steps_per_second", "final_loss", "sdf_mae_holdout", "ad_normal_angle_deg"):
        assert key in report
    ckpt = load_checkpoint(out)
    assert ckpt.config.arch == arch and ckpt.source["shape"] == "sphere"
    assert ckpt.training["config"]["steps"] == 4


def test_train_2d_and_mesh(tmp_path, capsys):
    code, _, err = run_cli(["train", "--shape", "sphere", "--dim", "2", "-o", tmp_path / "c.ckpt", *FAST], capsys)
    assert code == 0, err
    assert load_checkpoint(tmp_path / "c.ckpt").config.dim == 2
    mesh = tmp_path / "ico.obj"
    trimesh.creation.icosphere(subdivisions=2, radius=2.0).export(mesh)
    code, _, err = run_cli(["train", mesh, "-o", tmp_path / "m.ckpt", *FAST], capsys)
    assert code == 0, err
    ckpt = load_checkpoint(tmp_path / "m.ckpt")
    assert ckpt.source["kind"] == "mesh" and len(ckpt.source["sha256"]) == 64
    assert abs(ckpt.scale - 0.9 / 2.0) < 1e-6


def test_train_same_seed_same_weights(tmp_path, capsys):
    for name in ("a", "b"):
        assert run_cli(["train", "--shape", "torus", "-o", tmp_path / f"{name}.ckpt", *FAST, "--seed", "7"],
                       capsys)[0] == 0
    a, b = load_checkpoint(tmp_path / "a.ckpt"), load_checkpoint(tmp_path / "b.ckpt")
    for (ka, va), (_, vb) in zip(a.field.state_dict().items(), b.field.state_dict().items()):
        assert torch.equal(va, vb), ka


def _open_box(path):
    box = trimesh.creation.box()
    box.faces = box.faces[:-2]
    box.export(path)


@pytest.mark.parametrize("case,expected_code,needle", [
    ("missing", 1, "does not exist"),
    ("unsupported", 2, "unsupported format"),
    ("empty", 1, "empty"),
    ("no_faces", 1, "no triangles"),
    ("not_watertight", 1, "not watertight"),
    ("garbage", 1, "mesh"),
    ("folder", 1, "folder"),
])
def test_train_bad_mesh(tmp_path, capsys, case, expected_code, needle):
    path = {"unsupported": tmp_path / "m.txt", "folder": tmp_path}.get(case, tmp_path / "m.obj")
    if case == "unsupported":
        path.write_text("1 2 3\n")
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "no_faces":
        path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n")
    elif case == "not_watertight":
        _open_box(path)
    elif case == "garbage":
        path.write_bytes(b"\x00\xff" * 100)
    out = tmp_path / "out.ckpt"
    code, _, err = run_cli(["train", path, "-o", out, *FAST], capsys)
    assert_one_line_error(code, err, expected_code, needle)
    assert not out.exists()


@pytest.mark.parametrize("args,needle", [
    (["--steps", "0"], "--steps"),
    (["--batch", "-5"], "--batch"),
    (["--lr", "0"], "--lr"),
    (["--lr", "nan"], "--lr"),
    (["--arch", "siren"], "--arch"),
    (["--shape", "cube"], "--shape"),
    (["--device", "tpu"], "device"),
    (["--device", "cuda"], "cuda"),
])
def test_train_bad_options(tmp_path, capsys, args, needle):
    if args == ["--device", "cuda"] and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    out = tmp_path / "out.ckpt"
    base = ["train", "-o", out, *FAST]
    if "--shape" not in args:
        base += ["--shape", "sphere"]
    code, _, err = run_cli(base + args, capsys)
    assert_one_line_error(code, err, 2, needle)
    assert not out.exists()


def test_train_refuses_existing_output_and_both_sources(tmp_path, capsys):
    out = tmp_path / "out.ckpt"
    out.write_bytes(b"precious")
    code, _, err = run_cli(["train", "--shape", "sphere", "-o", out, *FAST], capsys)
    assert_one_line_error(code, err, 2, "exists", "--force")
    assert out.read_bytes() == b"precious"
    code, _, err = run_cli(["train", "--shape", "sphere", "-o", out, *FAST, "--force"], capsys)
    assert code == 0
    code, _, err = run_cli(["train", "-o", tmp_path / "x.ckpt", *FAST], capsys)
    assert_one_line_error(code, err, 2, "exactly one")
    code, _, err = run_cli(["train", "-o", tmp_path / "nofolder" / "x.ckpt", "--shape", "sphere", *FAST], capsys)
    assert_one_line_error(code, err, 1, "does not exist")


def test_bad_checkpoint_files_give_one_line(tmp_path, capsys):
    """Commands that read checkpoints report corrupt files in one line (via the loader)."""
    from hnf_cli.errors import HnfError
    from hnf_cli.fields.checkpoint import load_checkpoint as load

    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(HnfError) as info:
        load(bad)
    assert "\n" not in str(info.value)


def test_no_traceback_from_the_real_console_script(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "hnf_cli.cli", "train", tmp_path / "nothing.obj", "-o",
                           tmp_path / "o.ckpt"], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and "does not exist" in proc.stderr
