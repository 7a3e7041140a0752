"""Determinism: the same command with the same --seed on the same device gives byte-identical
HDF5 datasets and identical reports, apart from wall times; another seed changes what is
random (samples, query points, ground-truth points)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from hnf_cli.fields.checkpoint import load_checkpoint
from tests.conftest import run_cli
from tests.reliability_support import tiny_field

TIMING_KEYS = ("seconds", "per_second")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_field(tmp_path_factory)


def untimed(value):
    """A report without its wall times (keys naming seconds, per second) and output paths."""
    if isinstance(value, dict):
        return {k: untimed(v) for k, v in value.items()
                if not any(t in k for t in TIMING_KEYS) and k not in ("output", "report", "plot")}
    if isinstance(value, list):
        return [untimed(v) for v in value]
    return value


def h5_content(path):
    with h5py.File(path) as f:
        datasets = {k: (f[k].dtype, f[k][()]) for k in f}
        attrs = {k: f.attrs[k] for k in f.attrs}
    return datasets, attrs


def assert_same_h5(a, b):
    (da, aa), (db, ab) = h5_content(a), h5_content(b)
    assert set(da) == set(db) and set(aa) == set(ab)
    for key, (dtype, values) in da.items():
        assert db[key][0] == dtype, key
        assert db[key][1].tobytes() == values.tobytes(), f"dataset {key} differs"
    for key, value in aa.items():
        assert np.array_equal(ab[key], value), f"attribute {key} differs"


def run_twice(tmp_path, capsys, argv, name, seed=(7, 7)):
    """Run ``argv + [-o DIR/name]`` into two folders with the given seeds; return the two outputs."""
    outs = []
    for i, s in enumerate(seed):
        folder = tmp_path / f"run{i}"
        folder.mkdir(exist_ok=True)
        out = folder / name
        code, stdout, err = run_cli([*argv, "--seed", s, "-o", out, "--quiet"], capsys)
        assert code == 0, err
        outs.append(out)
    return outs


@pytest.mark.parametrize("extra", [
    pytest.param(["--points", "{points}", "-m", "polyfit", "--sampler", "iid"], id="polyfit-iid"),
    pytest.param(["--points", "{points}", "-m", "polyfit", "--sampler", "sobol", "--degree", "2"], id="polyfit-sobol"),
    pytest.param(["--points", "{points}", "-m", "gad"], id="gad"),
    pytest.param(["--points", "{points}", "-m", "sfd", "--samples", "8"], id="sfd"),
    pytest.param(["--n", "48", "-m", "polyfit", "--sampler", "shared", "--chunk", "5"], id="level-set-points"),
])
def test_normals_same_seed_same_bytes(tmp_path, capsys, tiny, extra):
    argv = ["normals", tiny.checkpoint, "--k", "32", *[str(a).format(points=tiny.points) for a in extra]]
    a, b = run_twice(tmp_path, capsys, argv, "n.h5")
    assert_same_h5(a, b)
    assert a.read_bytes() == b.read_bytes()  # nothing time-dependent in the file either
    ra = json.loads(a.with_suffix(".report.json").read_text())
    rb = json.loads(b.with_suffix(".report.json").read_text())
    assert untimed(ra) == untimed(rb)
    # another seed: other samples (and other points on the level set)
    other = tmp_path / "other.h5"
    code, _, err = run_cli([*argv, "--seed", "8", "-o", other, "--quiet"], capsys)
    assert code == 0, err
    key = "points" if "--n" in extra else "normals"
    assert not np.array_equal(h5_content(a)[0][key][1], h5_content(other)[0][key][1])


@pytest.mark.parametrize("quantity", ["mean", "principal"])
def test_curvature_same_seed_same_bytes(tmp_path, capsys, tiny, quantity):
    argv = ["curvature", tiny.checkpoint, "--points", tiny.points, "--k", "32", "--quantity", quantity]
    a, b = run_twice(tmp_path, capsys, argv, "c.h5")
    assert_same_h5(a, b)
    assert a.read_bytes() == b.read_bytes()
    assert untimed(json.loads(a.with_suffix(".report.json").read_text())) == \
        untimed(json.loads(b.with_suffix(".report.json").read_text()))


def test_evaluate_same_seed_same_report(tmp_path, capsys, monkeypatch, tiny):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "cache"))
    argv = ["evaluate", tiny.checkpoint, "--mesh", tiny.mesh, "--eval-points", "128", "--k", "16",
            "--methods", "ad,gad,sfd,polyfit", "--curvature-methods", "polyfit", "--mc-resolution", "24"]
    a, b = run_twice(tmp_path, capsys, argv, "e.json")
    ra, rb = json.loads(a.read_text()), json.loads(b.read_text())
    assert untimed(ra) == untimed(rb)
    assert untimed(ra)["surface"] == untimed(rb)["surface"]  # marching cubes + seeded Chamfer samples
    md = [p.with_suffix(".md").read_text().splitlines() for p in (a, b)]
    assert [line.rsplit("|", 2)[0] for line in md[0]] == [line.rsplit("|", 2)[0] for line in md[1]]  # but seconds
    other = tmp_path / "other.json"
    code, _, err = run_cli([*argv, "--seed", "8", "-o", other, "--quiet"], capsys)
    assert code == 0, err
    assert untimed(json.loads(other.read_text()))["rows"] != untimed(ra)["rows"]  # other ground-truth points


def test_sweep_same_seed_same_curve(tmp_path, capsys, monkeypatch, tiny):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "cache"))
    argv = ["sweep-sigma", tiny.checkpoint, "--mesh", tiny.mesh, "--eval-points", "64", "--k", "16", "--fine", "1"]
    a, b = run_twice(tmp_path, capsys, argv, "s.json")
    assert untimed(json.loads(a.read_text())) == untimed(json.loads(b.read_text()))


def test_train_same_seed_same_report(tmp_path, capsys):
    argv = ["train", "--shape", "torus", "--steps", "6", "--batch", "256", "--pool-size", "4096",
            "--log2-table-size", "10"]
    reports = []
    for i in range(2):
        out = tmp_path / f"t{i}.ckpt"
        code, stdout, err = run_cli([*argv, "--seed", "3", "-o", out, "--quiet", "--json"], capsys)
        assert code == 0, err
        reports.append(untimed({k: v for k, v in json.loads(stdout).items() if k != "sha256"}))
    assert reports[0] == reports[1]
    a, b = (load_checkpoint(tmp_path / f"t{i}.ckpt") for i in range(2))
    for (name, va), vb in zip(a.field.state_dict().items(), b.field.state_dict().values()):
        assert torch.equal(va, vb), name


def test_finetune_same_seed_same_result(tmp_path, capsys, monkeypatch, tiny):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "cache"))
    argv = ["finetune", tiny.checkpoint, "--steps", "6", "--pool-size", "512", "--batch", "128", "--k", "16",
            "--sigmas", "0.01,0.02", "--mesh", tiny.mesh, "--eval-points", "128"]
    reports = []
    for i in range(2):
        code, stdout, err = run_cli([*argv, "--seed", "4", "-o", tmp_path / f"f{i}.ckpt", "--quiet", "--json"],
                                    capsys)
        assert code == 0, err
        report = json.loads(stdout)
        for member in report["members"]:  # curve rows are (wall time, step, error): drop the time
            member["curve"] = [row[1:] for row in member["curve"]]
        reports.append(untimed({k: v for k, v in report.items() if k != "sha256"}))
    assert reports[0] == reports[1]
    a, b = (load_checkpoint(tmp_path / f"f{i}.ckpt") for i in range(2))
    for (name, va), vb in zip(a.field.state_dict().items(), b.field.state_dict().values()):
        assert torch.equal(va, vb), name
