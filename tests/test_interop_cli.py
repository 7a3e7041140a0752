"""`hnf import` / `hnf export` and imported fields in the commands: the round trip
train --layout tcnn -> export -> import, a snapshot hnf never wrote in `hnf normals`, and
each bad input of issue 15 (one error line, exit 1 or 2, nothing written)."""

from __future__ import annotations

import json
import zlib

import h5py
import msgpack
import numpy as np
import pytest
import torch

from hnf_cli.fields.checkpoint import load_checkpoint
from tests.conftest import assert_one_line_error, run_cli
from tests.test_interop_instant_ngp import _reference, synthetic_snapshot

FAST = ["--steps", "5", "--batch", "256", "--pool-size", "4096", "--log2-table-size", "12", "--quiet"]


@pytest.fixture(scope="module")
def tcnn_ckpt(tmp_path_factory):
    from hnf_cli.jobs.train import train_field

    path = tmp_path_factory.mktemp("tcnn") / "t.ckpt"
    train_field(None, path, shape="torus", layout="tcnn", steps=5, batch=256, pool_size=4096, log2_table_size=12)
    return path


def _values(ckpt_path, x):
    with torch.no_grad():
        return load_checkpoint(ckpt_path).normalized_field()(x)


def test_round_trip_train_export_import_gives_identical_values(tcnn_ckpt, tmp_path, capsys):
    assert load_checkpoint(tcnn_ckpt).config.layout == "tcnn"
    out = tmp_path / "exp"
    code, stdout, err = run_cli(["export", tcnn_ckpt, "--format", "tcnn", "-o", out, "--json"], capsys)
    assert code == 0, err
    config = json.loads((out / "config.json").read_text())
    assert config["encoding"]["otype"] == "Grid" and config["network"]["otype"] == "FullyFusedMLP"
    code, stdout, err = run_cli(["import", out / "model.pt", "--config", out / "config.json", "-o",
                                 tmp_path / "back.ckpt", "--json"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    assert report["format"] == "tcnn-state" and report["max_abs_difference"] == 0.0
    x = torch.rand(2000, 3) * 2 - 1
    assert torch.equal(_values(tcnn_ckpt, x), _values(tmp_path / "back.ckpt", x))
    back = load_checkpoint(tmp_path / "back.ckpt")
    assert back.parent["format"] == "tcnn-state" and len(back.parent["sha256"]) == 64
    # the instant-ngp snapshot: the same field on [0, 1]^3, its mesh frame recorded
    assert run_cli(["import", out / "field.msgpack", "-o", tmp_path / "ngp.ckpt"], capsys)[0] == 0
    assert torch.allclose(_values(tcnn_ckpt, x), _values(tmp_path / "ngp.ckpt", x), atol=1e-5)


def test_normals_of_a_snapshot_hnf_never_wrote(tmp_path, capsys):
    rng = np.random.default_rng(7)
    obj, enc, mats = synthetic_snapshot(rng)
    path = tmp_path / "snapshot.ingp"
    path.write_bytes(zlib.compress(msgpack.packb(obj, use_bin_type=True)))
    pts = rng.uniform(0.1, 0.9, (200, 3))
    np.save(tmp_path / "pts.npy", pts)
    code, _, err = run_cli(["normals", path, "--points", tmp_path / "pts.npy", "-o", tmp_path / "out.h5",
                            "--sigma", "5e-3", "--quiet"], capsys)
    assert code == 0, err
    with h5py.File(tmp_path / "out.h5") as f:
        sdf = f["sdf"][:]
        normals = f["normals"][:]
    expect = _reference(pts, enc, mats)
    np.testing.assert_allclose(sdf, expect, rtol=1e-4, atol=1e-4 * np.abs(expect).max())
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)


def _snapshot_file(tmp_path, name, obj=None, compress=False):
    obj = obj or synthetic_snapshot(np.random.default_rng(0))[0]
    data = msgpack.packb(obj, use_bin_type=True)
    path = tmp_path / name
    path.write_bytes(zlib.compress(data) if compress else data)
    return path


def _bad_cases(tmp_path):
    rng = np.random.default_rng(1)
    full = msgpack.packb(synthetic_snapshot(rng)[0], use_bin_type=True)
    (tmp_path / "cut.ingp").write_bytes(zlib.compress(full)[:-200])
    (tmp_path / "junk.msgpack").write_bytes(b"\x85" + b"\xff" * 40)
    nan_obj = synthetic_snapshot(rng, params_type="float")[0]
    flat = np.frombuffer(nan_obj["snapshot"]["params_binary"], np.float32).copy()
    flat[5] = np.nan
    nan_obj["snapshot"]["params_binary"] = flat.tobytes()
    from tests.test_interop_torch import TwoOutputs, _save_export

    _save_export(TwoOutputs(), tmp_path / "two.pt2")
    torch.save({"params": torch.zeros(10)}, tmp_path / "state.pt")
    return [
        ("cut.ingp", [], 1, "truncated"),
        ("junk.msgpack", [], 1, "corrupt"),
        (_snapshot_file(tmp_path, "nerf.msgpack", synthetic_snapshot(rng, mode="Nerf")[0]).name, [], 1, "Nerf"),
        (_snapshot_file(tmp_path, "otype.msgpack", synthetic_snapshot(
            rng, encoding={"otype": "SphericalHarmonics"})[0]).name, [], 1, "otype"),
        (_snapshot_file(tmp_path, "count.msgpack", synthetic_snapshot(rng, extra=16)[0]).name, [], 1, "parameters"),
        (_snapshot_file(tmp_path, "nan.msgpack", nan_obj).name, [], 1, "NaN"),
        ("two.pt2", [], 1, "shape"),
        ("state.pt", [], 2, "--config"),
        ("nerf.msgpack", ["--frame", "1,2"], 2, "--frame"),
    ]


def test_bad_inputs_fail_with_one_line_and_write_nothing(tmp_path, capsys):
    for name, extra, code_expected, needle in _bad_cases(tmp_path):
        out = tmp_path / f"{name}.ckpt"
        code, _, err = run_cli(["import", tmp_path / name, "-o", out, *extra], capsys)
        assert_one_line_error(code, err, code_expected, needle)
        assert not out.exists()
        h5 = tmp_path / f"{name}.h5"
        code, _, err = run_cli(["normals", tmp_path / name, "-o", h5, "--n", "8", *extra], capsys)
        assert_one_line_error(code, err, code_expected, needle)
        assert not h5.exists()


def test_export_refuses_native_fields_and_import_refuses_opaque_ones(tmp_path, capsys):
    from hnf_cli.fields.checkpoint import Checkpoint, save_checkpoint
    from hnf_cli.fields.field import HybridField
    from tests.conftest import small_config

    save_checkpoint(Checkpoint(field=HybridField(small_config("ngp")), center=[0.0] * 3, scale=1.0, source={}),
                    tmp_path / "native.ckpt")
    code, _, err = run_cli(["export", tmp_path / "native.ckpt", "-o", tmp_path / "exp"], capsys)
    assert_one_line_error(code, err, 2, "--layout tcnn")
    assert not (tmp_path / "exp").exists()
    from tests.test_interop_torch import TorusSdf, _save_export

    _save_export(TorusSdf(), tmp_path / "torus.pt2")
    code, _, err = run_cli(["import", tmp_path / "torus.pt2", "-o", tmp_path / "t.ckpt"], capsys)
    assert_one_line_error(code, err, 2, "directly")
    code, _, err = run_cli(["normals", tmp_path / "native.ckpt", "--frame", "1,0,0,0", "-o", tmp_path / "n.h5"],
                           capsys)
    assert_one_line_error(code, err, 2, "imported fields only")


def test_frame_from_mesh_answers_in_the_mesh_frame(tmp_path, capsys):
    import trimesh

    rng = np.random.default_rng(8)
    obj, enc, mats = synthetic_snapshot(rng)
    path = _snapshot_file(tmp_path, "s.msgpack", obj)
    mesh = trimesh.creation.box(extents=(4.0, 2.0, 1.0))
    mesh.apply_translation((10.0, 0.0, -3.0))
    mesh.export(tmp_path / "box.obj")
    # instant-ngp: box [8, 12] x [-1, 1] x [-3.5, -2.5] inflated by 0.5 % of its diagonal, longest side
    pad = 0.005 * np.linalg.norm([4.0, 2.0, 1.0])
    side = 4.0 + 2 * pad
    pts = rng.uniform(-0.9, 0.9, (100, 3)) * [2, 1, 0.5] + [10.0, 0.0, -3.0]
    np.save(tmp_path / "pts.npy", pts)
    code, _, err = run_cli(["normals", path, "--frame-from-mesh", tmp_path / "box.obj", "--points",
                            tmp_path / "pts.npy", "-o", tmp_path / "n.h5", "--quiet"], capsys)
    assert code == 0, err
    with h5py.File(tmp_path / "n.h5") as f:
        sdf = f["sdf"][:]
    u = (pts - [10.0, 0.0, -3.0]) / side + 0.5
    expect = _reference(u, enc, mats) * side  # distances in mesh units
    np.testing.assert_allclose(sdf, expect, rtol=1e-3, atol=1e-4 * np.abs(expect).max())
