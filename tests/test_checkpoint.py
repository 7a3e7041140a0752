"""Checkpoint format: round trip, safe loading, clear refusals."""

from __future__ import annotations

import os
import pickle

import pytest
import torch

from hnf_cli import load_field
from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.checkpoint import FORMAT_VERSION, Checkpoint, load_checkpoint, save_checkpoint
from hnf_cli.fields.field import HybridField
from tests.conftest import small_config


def make_checkpoint(arch: str = "ngp") -> Checkpoint:
    torch.manual_seed(1)
    field = HybridField(small_config(arch))
    for p in field.encoding.parameters():
        p.data.uniform_(-0.1, 0.1)
    return Checkpoint(field=field, center=[0.5, -1.0, 2.0], scale=0.25,
                      source={"kind": "analytic", "shape": "sphere", "params": {"radius": 0.5}},
                      training={"steps": 3})


@pytest.mark.parametrize("arch", ["ngp", "dense", "triplane"])
def test_round_trip_identical_outputs(tmp_path, arch):
    ckpt = make_checkpoint(arch)
    path = tmp_path / "f.ckpt"
    sha = save_checkpoint(ckpt, path)
    loaded = load_checkpoint(path)
    assert loaded.sha256 == sha and loaded.config == ckpt.config
    assert loaded.source == ckpt.source and loaded.training == {"steps": 3}
    x = torch.rand(64, 3) * 2 - 1
    with torch.no_grad():
        assert torch.equal(loaded.field(x), ckpt.field(x))


def test_load_field_maps_original_frame(tmp_path):
    ckpt = make_checkpoint()
    path = tmp_path / "f.ckpt"
    save_checkpoint(ckpt, path)
    field = load_field(path)
    x_orig = torch.tensor([[0.5, -1.0, 2.0], [1.5, 0.0, 2.5]])
    x_norm = (x_orig - torch.tensor(ckpt.center)) * ckpt.scale
    with torch.no_grad():
        torch.testing.assert_close(field(x_orig), ckpt.field(x_norm) / ckpt.scale)
    # the gradient in the original frame equals the normalised field's gradient
    xo = x_orig.clone().requires_grad_(True)
    (g_orig,) = torch.autograd.grad(field(xo).sum(), xo)
    xn = x_norm.clone().requires_grad_(True)
    (g_norm,) = torch.autograd.grad(ckpt.field(xn).sum(), xn)
    torch.testing.assert_close(g_orig, g_norm)


def test_existing_output_needs_force(tmp_path):
    path = tmp_path / "f.ckpt"
    path.write_bytes(b"old")
    with pytest.raises(HnfUsageError, match="--force"):
        save_checkpoint(make_checkpoint(), path)
    assert path.read_bytes() == b"old"
    save_checkpoint(make_checkpoint(), path, force=True)
    load_checkpoint(path)


def test_refuses_bad_files(tmp_path):
    good = tmp_path / "good.ckpt"
    save_checkpoint(make_checkpoint(), good)
    data = good.read_bytes()
    cases = {
        "missing.ckpt": None,
        "empty.ckpt": b"",
        "corrupt.ckpt": os.urandom(5000),
        "truncated.ckpt": data[: len(data) // 2],
    }
    for name, content in cases.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(HnfError):
            load_checkpoint(path)
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"model": torch.zeros(3)}, foreign)
    with pytest.raises(HnfError, match="not an hnf field checkpoint"):
        load_checkpoint(foreign)
    newer = tmp_path / "newer.ckpt"
    content = make_checkpoint().to_dict()
    content["version"] = FORMAT_VERSION + 1
    torch.save(content, newer)
    with pytest.raises(HnfError, match="newer"):
        load_checkpoint(newer)


class _Exploit:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_pickled_code_does_not_run(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    content = make_checkpoint().to_dict()
    content["training"] = {"payload": _Exploit(str(marker))}
    torch.save(content, path, pickle_protocol=pickle.DEFAULT_PROTOCOL)
    with pytest.raises(HnfError, match="safely"):
        load_checkpoint(path)
    assert not marker.exists()
