"""Crafted and corrupt files must be refused before they allocate (issue: bound every size).

Each case edits a valid checkpoint (or writes a point file) so that one declared size is
absurd, then runs the real ``hnf`` command in a child process under an address-space
limit (``resource.setrlimit``): it must exit 1 with one ``error:`` line, no traceback,
and write nothing. Without the checks these files made the command allocate until the
kernel's OOM killer ended it.
"""

from __future__ import annotations

import io
import os
import subprocess
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from hnf_cli.errors import HnfError
from tests.forked_cli import run_hnf
from tests.reliability_support import listing, tiny_field

# Address-space limit of the child: torch's import maps about 1.5 GiB of virtual memory;
# a refused file must not need more than that plus a little.
CHILD_AS_LIMIT = 4 * 2**30
BUDGET_MB = "1024"  # HNF_MAX_MEMORY_MB in the child: every crafted field below needs more


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_field(tmp_path_factory)


def run_limited(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``hnf ARGS`` in a child process of its own under CHILD_AS_LIMIT, forked from a warm server
    (tests/forked_cli.py: a fresh interpreter would spend 3 s importing torch per case)."""
    env = {**os.environ, "HNF_MAX_MEMORY_MB": BUDGET_MB, "OMP_NUM_THREADS": "1"}
    return run_hnf(args, cwd, env, CHILD_AS_LIMIT, timeout=120)


def assert_refused(result: subprocess.CompletedProcess, *needles: str) -> None:
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert result.returncode == 1, (result.returncode, result.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def _edited(tiny, folder: Path, name: str, edit) -> Path:
    data = torch.load(tiny.checkpoint, weights_only=True)
    edit(data)
    path = folder / name
    torch.save(data, path)
    return path


def _config(**values):
    def edit(data):
        data["config"].update(values)
    return edit


def _state(key, change):
    def edit(data):
        data["state_dict"][key] = change(data["state_dict"][key])
    return edit


CONFIG_CASES = {
    "levels-100000": (_config(levels=100000), "levels must be in 1..64"),
    "features-huge": (_config(features=10**6), "features must be in"),
    "hidden-huge": (_config(hidden=10**6), "hidden must be in"),
    "layers-huge": (_config(layers=10**5), "layers must be in"),
    "resolution-huge": (_config(max_res=2**40), "max_res must be in"),
    "table-2^30": (_config(levels=16, min_res=16, max_res=2048, log2_table_size=30), "over the budget"),
    "dense-2^24": (_config(arch="dense", min_res=2**24, max_res=2**24), "over the budget"),
    "mlp-huge": (_config(hidden=16384, layers=64), "over the budget"),
    "table-2^60": (_config(log2_table_size=60), "log2_table_size must be in 4..30"),
    "levels-string": (_config(levels="16"), "must be an integer"),
    "levels-bool": (_config(levels=True), "must be an integer"),
    "dim-4": (_config(dim=4), "dimension must be 2 or 3"),
    "init-nan": (_config(init_scale=float("nan")), "init_scale"),
    "shape-mismatch": (_config(hidden=65), "mlp.0.weight has shape"),
    "weights-int": (_state("mlp.0.bias", lambda b: b.to(torch.int64)), "not floats"),
    "weights-list": (_state("mlp.0.bias", lambda b: b.tolist()), "not a tensor"),
    "weights-missing": (lambda data: data["state_dict"].pop("mlp.0.bias"), "missing"),
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_crafted_checkpoint_is_refused_before_allocating(tiny, tmp_path, case):
    edit, needle = CONFIG_CASES[case]
    ckpt = _edited(tiny, tmp_path, f"{case}.ckpt", edit)
    result = run_limited(["normals", str(ckpt), "--n", "64", "-o", str(tmp_path / "out.h5")], tmp_path)
    assert_refused(result, needle)
    assert not (tmp_path / "out.h5").exists()


def _rezip(src: Path, dst: Path, compress: int, extra: tuple[str, bytes] | None = None) -> None:
    """Rewrite a torch archive member by member, with another compression (and an extra member)."""
    with zipfile.ZipFile(src) as old, zipfile.ZipFile(dst, "w", compression=compress) as new:
        for info in old.infolist():
            data = old.read(info.filename)
            if extra is not None and info.filename.endswith("data.pkl"):
                new.writestr(info.filename.rsplit("/", 1)[0] + "/" + extra[0], extra[1])
            new.writestr(info.filename, data)


def test_zlib_bomb_checkpoint_is_refused(tiny, tmp_path):
    # 256 MiB of zeros deflate to about 250 kB: a compressed member is refused unread
    bomb = tmp_path / "bomb.ckpt"
    _rezip(tiny.checkpoint, bomb, zipfile.ZIP_DEFLATED, extra=("data/999", bytes(256 * 2**20)))
    assert bomb.stat().st_size < 2**20
    result = run_limited(["normals", str(bomb), "--n", "64", "-o", str(tmp_path / "out.h5")], tmp_path)
    assert_refused(result, "compressed member")
    assert listing(tmp_path).keys() == {"bomb.ckpt"}


def test_truncated_checkpoint_is_refused(tiny, tmp_path):
    data = tiny.checkpoint.read_bytes()
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(data[: len(data) // 2])
    result = run_limited(["normals", str(cut), "--n", "64", "-o", str(tmp_path / "out.h5")], tmp_path)
    assert_refused(result)


def test_a_valid_checkpoint_still_runs_under_the_same_limit(tiny, tmp_path):
    result = run_limited(["normals", str(tiny.checkpoint), "--n", "64", "-o", str(tmp_path / "out.h5"),
                          "--quiet"], tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    with h5py.File(tmp_path / "out.h5") as f:
        assert f["normals"].shape == (64, 3)


def test_npy_header_declaring_huge_array_is_refused(tiny, tmp_path):
    huge = tmp_path / "huge.npy"
    with open(huge, "wb") as handle:
        np.lib.format.write_array_header_1_0(handle, {"descr": "<f8", "fortran_order": False,
                                                      "shape": (10**10, 3)})
        handle.write(bytes(64))
    result = run_limited(["normals", str(tiny.checkpoint), "--points", str(huge), "-o", str(tmp_path / "o.h5")],
                         tmp_path)
    # the header is bounded by the file's size before the memory budget is asked (issue 40)
    assert_refused(result, "shape (10000000000, 3)", "truncated")
    # forced block by block (--shard 1/1, since issue 19): it declares more than the file holds
    result = run_limited(["normals", str(tiny.checkpoint), "--points", str(huge), "-o", str(tmp_path / "o.h5"),
                          "--shard", "1/1"], tmp_path)
    assert_refused(result, "shape (10000000000, 3)", "truncated")


def test_compressed_hdf5_points_declaring_huge_array_are_refused(tiny, tmp_path):
    # a gzip-compressed, never-written dataset: a few kB on disk, 24 GB once read
    bomb = tmp_path / "bomb.h5"
    with h5py.File(bomb, "w") as f:
        f.create_dataset("points", shape=(10**9, 3), dtype="f8", chunks=(2**16, 3), compression="gzip")
    assert bomb.stat().st_size < 2**20
    # read whole (into a .ply output): refused by the memory budget
    result = run_limited(["normals", str(tiny.checkpoint), "--points", str(bomb), "-o", str(tmp_path / "o.ply")],
                         tmp_path)
    assert_refused(result, "over the budget")
    # read block by block (since issue 19 memory does not limit it): refused when its output cannot fit on disk
    with h5py.File(tmp_path / "bomb12.h5", "w") as f:
        f.create_dataset("points", shape=(10**12, 3), dtype="f8", chunks=(2**16, 3), compression="gzip")
    result = run_limited(["normals", str(tiny.checkpoint), "--points", str(tmp_path / "bomb12.h5"), "-o",
                          str(tmp_path / "o.h5")], tmp_path)
    assert_refused(result, "disk space", "--shard")


def test_compressed_resume_state_is_refused(tmp_path):
    from hnf_cli.training.resume import load_resume_state, save_resume_state

    state = tmp_path / "x.resume"
    save_resume_state(state, "train", {}, {"step": 1})
    bomb = tmp_path / "bomb.resume"
    _rezip(state, bomb, zipfile.ZIP_DEFLATED, extra=("data/999", bytes(16 * 2**20)))
    with pytest.raises(HnfError, match="compressed member"):
        load_resume_state(bomb, "train", {})


def test_resume_state_with_foreign_weights_is_refused(tmp_path):
    from hnf_cli.training.resume import check_resumed_weights

    module = torch.nn.Linear(3, 4)
    check_resumed_weights(module.state_dict(), module, tmp_path / "x.resume")
    for bad in ({"weight": torch.zeros(4, 3)}, {"weight": torch.zeros(40, 3), "bias": torch.zeros(4)}, [1, 2]):
        with pytest.raises(HnfError, match="do not match"):
            check_resumed_weights(bad, module, tmp_path / "x.resume")


def test_ground_truth_cache_with_wrong_shapes_is_recomputed(tmp_path):
    from hnf_cli.evaluation.ground_truth import _KEYS, _read_cache

    settings = {"mesh_sha256": "0" * 64, "n_samples": 8, "seed": 0, "version": 1}
    cache = tmp_path / "gt.h5"
    with h5py.File(cache, "w") as f:
        for key, value in settings.items():
            f.attrs[key] = value
        for key in _KEYS:
            # declared far larger than n_samples, compressed and never written
            f.create_dataset(key, shape=(10**9, 3), dtype="f8", chunks=(2**16, 3), compression="gzip")
    assert _read_cache(cache, settings) is None


def test_budget_env_must_be_a_positive_number(monkeypatch):
    from hnf_cli.errors import HnfUsageError
    from hnf_cli.io.limits import memory_budget_bytes

    monkeypatch.setenv("HNF_MAX_MEMORY_MB", "lots")
    with pytest.raises(HnfUsageError, match="not a number"):
        memory_budget_bytes()
    monkeypatch.setenv("HNF_MAX_MEMORY_MB", "-1")
    with pytest.raises(HnfUsageError, match="positive"):
        memory_budget_bytes()
    monkeypatch.setenv("HNF_MAX_MEMORY_MB", "2")
    assert memory_budget_bytes() == 2 * 2**20
    assert memory_budget_bytes(3) == 3 * 2**20


def test_field_memory_matches_the_built_module():
    from hnf_cli.fields.config import FieldConfig
    from hnf_cli.fields.field import HybridField, field_memory_bytes, parameter_shapes

    for config in (FieldConfig(log2_table_size=12), FieldConfig.preset("dense", max_res=64),
                   FieldConfig.preset("triplane", max_res=64), FieldConfig.preset("triplane", dim=2, max_res=32),
                   FieldConfig(dim=2, levels=3, hidden=7, layers=3, out_dim=2, log2_table_size=8)):
        module = HybridField(config)
        state = module.state_dict()
        assert field_memory_bytes(config) == 4 * sum(v.numel() for v in state.values())
        assert parameter_shapes(config) == {k: v.shape for k, v in state.items()}


def test_torch_save_writes_stored_members():
    # the archive check relies on this: torch.save never compresses
    buffer = io.BytesIO()
    torch.save({"x": torch.zeros(1000)}, buffer)
    with zipfile.ZipFile(buffer) as archive:
        assert {m.compress_type for m in archive.infolist()} == {zipfile.ZIP_STORED}


def test_training_a_field_over_the_budget_is_refused(tmp_path, capsys):
    from tests.conftest import assert_one_line_error, run_cli

    code, _, err = run_cli(["train", "--shape", "sphere", "--log2-table-size", "30", "-o", str(tmp_path / "x.ckpt")],
                           capsys)
    assert_one_line_error(code, err, 2, "over the budget", "--log2-table-size")
    assert not (tmp_path / "x.ckpt").exists()


def test_max_memory_bounds_the_checkpoint_too(tiny, tmp_path):
    # the tiny field needs well under 1 MB; a 0.01 MB budget refuses it, a 64 MB one does not
    result = run_limited(["normals", str(tiny.checkpoint), "--n", "16", "--max-memory", "0.01", "-o",
                          str(tmp_path / "o.h5")], tmp_path)
    assert_refused(result, "over the budget")


@pytest.mark.parametrize("value, needle", [("lots", "not a number"), ("-5", "positive")])
def test_a_bad_budget_variable_is_a_usage_error(tiny, tmp_path, capsys, monkeypatch, value, needle):
    from tests.conftest import assert_one_line_error, run_cli

    monkeypatch.setenv("HNF_MAX_MEMORY_MB", value)
    code, _, err = run_cli(["normals", str(tiny.checkpoint), "--n", "16", "-o", str(tmp_path / "o.h5"), "--quiet"],
                           capsys)
    assert_one_line_error(code, err, 2, "HNF_MAX_MEMORY_MB", needle)
    assert not (tmp_path / "o.h5").exists()


def _shared_tuple_bomb(depth: int) -> bytes:
    """Pickle opcodes of the key ``(t_0, ..., t_depth)``, ``t_0 = ()``, ``t_k = (t_{k-1}, t_{k-1})``
    through the memo, and a None value: 2^depth parts to hash though the opcodes are 14 depth bytes."""
    import struct

    ops = b"(" + b")" + b"r" + struct.pack("<I", 10**5)  # MARK, EMPTY_TUPLE, LONG_BINPUT
    for k in range(1, depth + 1):
        get = b"j" + struct.pack("<I", 10**5 + k - 1)  # LONG_BINGET
        ops += get + get + b"\x86" + b"r" + struct.pack("<I", 10**5 + k)  # TUPLE2, LONG_BINPUT
    return ops + b"t" + b"N" + b"s"  # TUPLE (of the mark), NONE, SETITEM


def test_a_pickle_of_shared_tuples_is_refused_before_it_hangs(tiny, tmp_path):
    # weights_only allows tuples and the memo; hashing the 2^64-part key would never end
    bomb = tmp_path / "bomb.ckpt"
    with zipfile.ZipFile(tiny.checkpoint) as old, zipfile.ZipFile(bomb, "w", zipfile.ZIP_STORED) as new:
        for info in old.infolist():
            data = old.read(info)
            if info.filename.endswith("data.pkl"):
                assert data[:5] == b"\x80\x02}q\x00", data[:8]  # PROTO 2, EMPTY_DICT, BINPUT 0
                data = data[:5] + _shared_tuple_bomb(64) + data[5:]
            new.writestr(info.filename, data)
    result = run_limited(["normals", str(bomb), "--n", "16", "-o", str(tmp_path / "o.h5")], tmp_path)
    assert_refused(result, "data.pkl", "shared references")
    assert not (tmp_path / "o.h5").exists()


def test_pickle_expansion_counts_shared_references_and_passes_real_checkpoints(tiny):
    import pickle

    from hnf_cli.io.limits import MAX_PICKLE_EXPANSION, check_pickle_expansion

    # t_k counts 1 + 2 size(t_{k-1}) = 2^(k+1) - 1 parts, the key 1 + their sum; SETITEM adds key + value
    depth = 12
    parts = check_pickle_expansion(b"\x80\x02}" + _shared_tuple_bomb(depth) + b".", "x", "fix")
    assert parts == 1 + (1 + sum(2 ** (k + 1) - 1 for k in range(depth + 1))) + 1
    with pytest.raises(HnfError, match="shared references"):
        check_pickle_expansion(b"\x80\x02}" + _shared_tuple_bomb(24) + b".", "x", "fix")
    for obj in ({"a": [1, 2.0, "x", None, (True, b"y")], "b": {1, 2}}, [[i] for i in range(100)]):
        for protocol in range(pickle.HIGHEST_PROTOCOL + 1):  # each protocol's opcodes are read
            assert 0 < check_pickle_expansion(pickle.dumps(obj, protocol=protocol), "x", "fix") < 1000
    with pytest.raises(HnfError, match="damaged"):
        check_pickle_expansion(pickle.dumps([1, 2, 3])[:-3], "x", "fix")
    # a checkpoint with thousands of tensors and an Adam state (as nerfstudio's) stays far below
    model = torch.nn.ModuleList(torch.nn.Linear(4, 4) for _ in range(1500))
    optimizer = torch.optim.Adam(model.parameters())
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    optimizer.step()
    buffer = io.BytesIO()
    torch.save({"step": 3, "pipeline": model.state_dict(), "optimizers": {"fields": optimizer.state_dict()}}, buffer)
    with zipfile.ZipFile(buffer) as archive:
        pickled = archive.read(next(n for n in archive.namelist() if n.endswith("data.pkl")))
    assert check_pickle_expansion(pickled, "x", "fix") < MAX_PICKLE_EXPANSION // 20
    with zipfile.ZipFile(tiny.checkpoint) as archive:
        pickled = archive.read(next(n for n in archive.namelist() if n.endswith("data.pkl")))
    assert check_pickle_expansion(pickled, "x", "fix") < 10**4


def test_a_zip_listing_too_many_members_is_refused_before_zipfile_parses_it(tiny, tmp_path, monkeypatch):
    """A torch-style archive of 100,001 empty members (zip64): its end record is read and the file
    refused before zipfile builds a ZipInfo per member, by the CLI and by every torch reader."""
    from hnf_cli.io.limits import MAX_ZIP_ENTRIES, check_torch_archive

    crafted = tmp_path / "many.ckpt"
    with zipfile.ZipFile(crafted, "w") as archive:
        for i in range(MAX_ZIP_ENTRIES + 1):
            archive.writestr(f"archive/data/{i}", b"")
    result = run_limited(["normals", str(crafted), "--n", "8", "-o", str(tmp_path / "out.h5")], tmp_path)
    assert_refused(result, f"lists {MAX_ZIP_ENTRIES + 1:,} members")
    assert not (tmp_path / "out.h5").exists()

    def parsed(*args, **kwargs):
        raise AssertionError("zipfile.ZipFile was called")

    monkeypatch.setattr(zipfile, "ZipFile", parsed)
    with pytest.raises(HnfError, match=f"lists {MAX_ZIP_ENTRIES + 1:,} members"):
        check_torch_archive(crafted, 2**30, "checkpoint", "fix")
    monkeypatch.undo()
    check_torch_archive(tiny.checkpoint, 2**30, "checkpoint", "fix")  # a real one passes
