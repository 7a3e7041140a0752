"""Streamed query points and outputs, --shard and hnf merge (issue 19), on the tiny field.

Formats are checked against independent readers (h5py, zarr, numpy); a streamed run against
the in-memory run of the same points; shards and merges against the unsharded run, bit for bit.
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from tests.conftest import assert_one_line_error, run_cli
from tests.reliability_support import CENTER, RADIUS, temp_files, tiny_field

N = 500
OPTS = ["--k", "32", "--chunk", "100", "--quiet"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tf = tiny_field(tmp_path_factory)
    folder = tmp_path_factory.mktemp("stream")
    rng = np.random.default_rng(3)
    d = rng.normal(size=(N, 3))
    pts = CENTER + RADIUS * (1 + 0.05 * rng.uniform(-1, 1, size=(N, 1))) * d / np.linalg.norm(d, axis=1,
                                                                                                 keepdims=True)
    np.save(folder / "pts.npy", pts)
    with h5py.File(folder / "pts.h5", "w") as f:
        f["points"] = pts
    import zarr

    zarr.create_array(store=str(folder / "pts.zarr"), data=pts, chunks=(64, 3))
    np.savetxt(folder / "pts.xyz", pts, fmt="%.17g")  # exact float64 round trip, read whole
    return tf, folder, pts


def _h5(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in f}, {k: f.attrs[k] for k in f.attrs}


def _normals(setup, capsys, points, out, *extra):
    tf, folder, _ = setup
    code, _, err = run_cli(["normals", tf.checkpoint, "-p", folder / points, "-o", folder / out, *OPTS, *extra],
                           capsys)
    assert code == 0, err
    return folder / out


def test_streamed_inputs_and_outputs_match_the_in_memory_run(setup, capsys):
    tf, folder, pts = setup
    whole = _normals(setup, capsys, "pts.xyz", "whole.h5")  # text input: the in-memory path
    ref, ref_attrs = _h5(whole)
    report = json.loads((folder / "whole.report.json").read_text())
    assert "streamed" not in report
    for source in ("pts.npy", "pts.h5", "pts.zarr"):
        out = _normals(setup, capsys, source, f"from-{source}.h5")
        got, attrs = _h5(out)
        assert list(got) == list(ref)
        np.testing.assert_array_equal(got["normals"], ref["normals"])
        np.testing.assert_array_equal(got["points"], ref["points"])
        np.testing.assert_allclose(got["sdf"], ref["sdf"], rtol=0, atol=1e-6)  # field values in other batches
        assert {k: v for k, v in attrs.items() if k != "points_from"} == {
            k: v for k, v in ref_attrs.items() if k != "points_from"}
        rep = json.loads(out.with_suffix(".report.json").read_text())
        assert rep["streamed"]["input_streamed"] and rep["streamed"]["blocks"] == 5
        assert rep["gradient_norm"]["mean"] == pytest.approx(report["gradient_norm"]["mean"], rel=1e-12)
    assert np.abs(ref["points"] - pts).max() < 1e-5  # float32 queries, written back in float64


def test_zarr_and_npy_outputs(setup, capsys):
    import zarr

    tf, folder, _ = setup
    ref, _ = _h5(_normals(setup, capsys, "pts.npy", "ref.h5"))
    store = _normals(setup, capsys, "pts.h5", "out.zarr")
    group = zarr.open_group(store=str(store), mode="r")
    assert sorted(name for name, _ in group.arrays()) == sorted(ref)
    for name in ref:
        np.testing.assert_array_equal(group[name][:], ref[name])
    assert group.attrs["command"] == "normals" and group.attrs["k"] == 32
    npy = _normals(setup, capsys, "pts.zarr", "primary.npy")
    np.testing.assert_array_equal(np.load(npy), ref["normals"])  # the primary value, as write_output does
    # an existing store is kept without --force, replaced with it
    code, _, err = run_cli(["normals", tf.checkpoint, "-p", folder / "pts.h5", "-o", store, *OPTS], capsys)
    assert_one_line_error(code, err, 2, "exists", "--force")
    _normals(setup, capsys, "pts.h5", "out.zarr", "--force", "--seed", "1")
    assert zarr.open_group(store=str(store), mode="r").attrs["seed"] == 1
    assert temp_files(folder) == []


@pytest.mark.parametrize("method", ["polyfit", "fd"])
def test_shards_union_is_the_unsharded_output_and_merge_joins_them(setup, capsys, method):
    tf, folder, _ = setup
    whole, whole_attrs = _h5(_normals(setup, capsys, "pts.npy", f"all-{method}.h5", "-m", method))
    parts = []
    for i in (1, 2, 3):
        parts.append(_normals(setup, capsys, "pts.npy", f"part{i}-{method}.h5", "-m", method, "--shard", f"{i}/3"))
    data = [_h5(p) for p in parts]
    assert [int(a["first_index"]) for _, a in data] == [0, 100, 300]  # whole blocks of 100: 1 + 2 + 2
    assert all(a["total_points"] == N and a["shard"] == f"{i}/3" for i, (_, a) in enumerate(data, start=1))
    for name in whole:
        np.testing.assert_array_equal(np.concatenate([d[name] for d, _ in data]), whole[name])
    code, out, err = run_cli(["merge", parts[2], parts[0], parts[1], "-o", folder / f"merged-{method}.h5", "--json"],
                             capsys)
    assert code == 0, err
    assert json.loads(out)["points"] == N
    merged, merged_attrs = _h5(folder / f"merged-{method}.h5")
    assert merged_attrs == whole_attrs
    for name in whole:
        np.testing.assert_array_equal(merged[name], whole[name])


def test_chunk_size_does_not_change_polyfit_outputs(setup, capsys):
    tf, folder, _ = setup
    outs = []
    for chunk in ("64", "250"):
        out = folder / f"chunk{chunk}.h5"
        code, _, err = run_cli(["normals", tf.checkpoint, "-p", folder / "pts.h5", "-o", out, "--k", "32",
                                "--chunk", chunk, "-q"], capsys)
        assert code == 0, err
        outs.append(_h5(out)[0])
    np.testing.assert_array_equal(outs[0]["normals"], outs[1]["normals"])


def test_streamed_curvature_shards(setup, capsys):
    tf, folder, _ = setup
    args = ["curvature", tf.checkpoint, "-p", folder / "pts.npy", "--k", "32", "--chunk", "100", "-q"]
    assert run_cli([*args, "-o", folder / "curv.h5"], capsys)[0] == 0
    for i in (1, 2):
        assert run_cli([*args, "-o", folder / f"curv{i}.zarr", "--shard", f"{i}/2"], capsys)[0] == 0
    assert run_cli(["merge", folder / "curv1.zarr", folder / "curv2.zarr", "-o", folder / "curv-m.h5"], capsys)[0] == 0
    whole, merged = _h5(folder / "curv.h5")[0], _h5(folder / "curv-m.h5")[0]
    assert list(whole) == list(merged) and "mean_curvature" in whole
    for name in whole:
        np.testing.assert_array_equal(merged[name], whole[name])
    report = json.loads((folder / "curv.report.json").read_text())
    assert np.isfinite(report["value_stats"]["mean"])


@pytest.mark.parametrize("extra,code,needles", [
    (["--shard", "0/2"], 2, ["--shard", "1 <= I <= N"]),
    (["--shard", "two"], 2, ["--shard", "I/N"]),
    (["--shard", "1/6"], 2, ["holds no queries", "5 blocks"]),
    (["--workers", "0"], 2, ["--workers", "positive"]),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], 2, ["either"]),
    (["--scheduler", "localhost"], 2, ["tcp://"]),
    (["--shard", "1/2", "-o", "OUT.ply"], 2, ["block by block", ".h5"]),
    (["--shard", "1/2", "--mesh", "MESH"], 2, ["--mesh"]),
])
def test_bad_scale_out_options(setup, capsys, extra, code, needles):
    tf, folder, _ = setup
    extra = [str(folder / "bad.ply") if a == "OUT.ply" else (str(tf.mesh) if a == "MESH" else a) for a in extra]
    args = ["normals", tf.checkpoint, "-p", folder / "pts.npy", *OPTS, *extra]
    if "-o" not in extra:
        args += ["-o", folder / "bad.h5"]
    got, _, err = run_cli(args, capsys)
    assert_one_line_error(got, err, code, *needles)
    assert not (folder / "bad.h5").exists() and not (folder / "bad.ply").exists()


def test_bad_streamed_inputs_leave_nothing_behind(setup, capsys):
    tf, folder, pts = setup
    bad = pts.copy()
    bad[333] = np.nan
    with h5py.File(folder / "nan.h5", "w") as f:
        f["points"] = bad
    code, _, err = run_cli(["normals", tf.checkpoint, "-p", folder / "nan.h5", "-o", folder / "nan-out.h5", *OPTS],
                           capsys)
    assert_one_line_error(code, err, 1, "row 333", "NaN")
    assert not (folder / "nan-out.h5").exists() and temp_files(folder) == []
    np.save(folder / "short.npy", pts)
    raw = (folder / "short.npy").read_bytes()
    (folder / "short.npy").write_bytes(raw[:-100])
    code, _, err = run_cli(["normals", tf.checkpoint, "-p", folder / "short.npy", "-o", folder / "s.h5", *OPTS,
                            "--shard", "1/1"], capsys)  # a file that cannot be streamed is read whole otherwise
    assert_one_line_error(code, err, 1, "truncated")
    import zarr

    zarr.open_group(store=str(folder / "empty.zarr"), mode="w").create_array("other", shape=(4, 3), dtype="f8")
    code, _, err = run_cli(["normals", tf.checkpoint, "-p", folder / "empty.zarr", "-o", folder / "e.h5", *OPTS],
                           capsys)
    assert_one_line_error(code, err, 1, "points")
    np.save(folder / "flat.npy", pts[:, :2])
    code, _, err = run_cli(["normals", tf.checkpoint, "-p", folder / "flat.npy", "-o", folder / "f.h5", *OPTS], capsys)
    assert_one_line_error(code, err, 1, "shape", "(N, 3)")
    assert temp_files(folder) == []


def test_merge_refuses_incomplete_or_foreign_shards(setup, capsys):
    tf, folder, _ = setup
    parts = [_normals(setup, capsys, "pts.npy", f"m{i}.h5", "--shard", f"{i}/3") for i in (1, 2, 3)]
    code, _, err = run_cli(["merge", parts[0], parts[2], "-o", folder / "gap.h5"], capsys)
    assert_one_line_error(code, err, 1, "leaves rows")
    code, _, err = run_cli(["merge", parts[0], parts[0], parts[1], parts[2], "-o", folder / "dup.h5"], capsys)
    assert_one_line_error(code, err, 1, "overlaps")
    other = _normals(setup, capsys, "pts.npy", "other2.h5", "--shard", "2/3", "--seed", "7")
    code, _, err = run_cli(["merge", parts[0], other, parts[2], "-o", folder / "mix.h5"], capsys)
    assert_one_line_error(code, err, 1, "another run")
    whole = _normals(setup, capsys, "pts.npy", "notshard.h5")
    code, _, err = run_cli(["merge", whole, "-o", folder / "ns.h5"], capsys)
    assert_one_line_error(code, err, 1, "not a shard output")
    code, _, err = run_cli(["merge", parts[0], parts[1], parts[2], "-o", parts[0]], capsys)
    assert_one_line_error(code, err, 2, "exists")
    assert not any((folder / n).exists() for n in ("gap.h5", "dup.h5", "mix.h5", "ns.h5"))
    assert temp_files(folder) == []


def test_block_runs_pin_the_mmap_threshold_on_glibc():
    import platform

    from hnf_cli.io.limits import pin_mmap_threshold

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's; elsewhere pin_mmap_threshold changes nothing")
    assert pin_mmap_threshold() is True
