"""torch.export, TorchScript and --field fields (an analytic torus: polyfit normals against the
exact ones), tiny-cuda-nn module states with a JSON config, and hnf-derivatives checkpoints
(written here as the authors' code saves them), against the float64 reference."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hnf_cli.errors import HnfError
from hnf_cli.geometry.shapes import Torus, sample_shape_surface
from hnf_cli.interop.sources import SourceOptions, detect_format, load_source
from hnf_cli.point_queries import OperatorOptions, compute_normals
from tests.tcnn_reference import reference_encoding, reference_mlp


class TorusSdf(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rho = torch.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2)
        return (torch.sqrt((rho - 0.55) ** 2 + x[:, 2] ** 2) - 0.25).unsqueeze(-1)  # (N, 1)


class TwoOutputs(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, :2]


def _save_export(module, path):
    x = torch.rand(8, 3)
    program = torch.export.export(module, (x,), dynamic_shapes={"x": {0: torch.export.Dim("n")}})
    torch.export.save(program, str(path))


def _max_angle_deg(field):
    torus = Torus()
    pts = sample_shape_surface(torus, 300, torch.Generator().manual_seed(0)).float()
    out = compute_normals(field, pts, OperatorOptions(method="polyfit", sigma=1e-3, k=256, sampler="sobol", seed=0))
    exact = torus.normals(pts.double())
    cos = (out["normals"].double() * exact).sum(-1).clamp(-1, 1)
    return float(torch.rad2deg(torch.arccos(cos)).max())


def test_torch_export_and_torchscript_torus_give_exact_polyfit_normals(tmp_path):
    export_path, script_path = tmp_path / "torus.pt2", tmp_path / "torus_script.pt"
    _save_export(TorusSdf(), export_path)
    torch.jit.save(torch.jit.script(TorusSdf()), str(script_path))
    assert detect_format(export_path) == "torch.export" and detect_format(script_path) == "torchscript"
    for path in (export_path, script_path):
        ckpt = load_source(path)
        assert ckpt.source["format"] in ("torch.export", "torchscript") and ckpt.sha256
        assert _max_angle_deg(ckpt.normalized_field()) < 0.1


def test_export_with_wrong_output_shape_is_refused(tmp_path):
    path = tmp_path / "two.pt2"
    _save_export(TwoOutputs(), path)
    with pytest.raises(HnfError, match="shape"):
        load_source(path)


def test_python_field_runs_the_named_function(tmp_path, monkeypatch):
    (tmp_path / "my_torus.py").write_text(
        "import torch\n"
        "def make():\n"
        "    return lambda x: torch.sqrt((torch.sqrt(x[:, 0]**2 + x[:, 1]**2) - 0.55)**2 + x[:, 2]**2) - 0.25\n")
    monkeypatch.chdir(tmp_path)
    ckpt = load_source(None, options=SourceOptions(field="my_torus:make"))
    assert ckpt.source["format"] == "python"
    assert _max_angle_deg(ckpt.normalized_field()) < 0.1


ENC = {"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2, "log2_hashmap_size": 10,
       "base_resolution": 4, "per_level_scale": 2.0}
NET = {"otype": "FullyFusedMLP", "activation": "ReLU", "output_activation": "None", "n_neurons": 16,
       "n_hidden_layers": 1}
N_ENC = (64 + 512 + 1024 + 1024) * 2


def _ref(x, enc, mats):
    feats, _ = reference_encoding(x, enc, dim=3, levels=4, features=2, base=4, scale_step=2.0, log2_t=10)
    return reference_mlp(feats, mats)[:, 0]


def test_tcnn_network_with_input_encoding_state_and_config(tmp_path):
    rng = np.random.default_rng(0)
    w0, w1 = rng.normal(0, 0.5, (16, 16)), rng.normal(0, 0.5, (16, 16))  # 8 inputs padded to 16; 1 output to 16
    enc = rng.uniform(-1, 1, N_ENC)
    flat = torch.tensor(np.concatenate([w0.ravel(), w1.ravel(), enc]), dtype=torch.float16)
    torch.save({"params": flat}, tmp_path / "model.pt")
    (tmp_path / "config.json").write_text(json.dumps({"encoding": ENC, "network": NET}))
    with pytest.raises(ValueError, match="--config"):
        load_source(tmp_path / "model.pt")
    ckpt = load_source(tmp_path / "model.pt", options=SourceOptions(config=tmp_path / "config.json"))
    f64 = flat.double().numpy()
    mats = [f64[:256].reshape(16, 16)[:, :8], f64[256:512].reshape(16, 16)[:1]]
    x = rng.uniform(0, 1, (1000, 3))
    got = ckpt.normalized_field()(torch.tensor(x, dtype=torch.float32)).detach().double().numpy()
    expect = _ref(x, f64[512:], mats)
    np.testing.assert_allclose(got, expect, rtol=1e-4, atol=1e-4 * np.abs(expect).max())


@pytest.mark.parametrize("backbone", ["torch", "fused"])
def test_authors_checkpoint_feeds_half_of_x_plus_one(tmp_path, backbone):
    rng = np.random.default_rng(1)
    enc = rng.uniform(-1, 1, N_ENC).astype(np.float32)
    w0, w1 = rng.normal(0, 0.5, (16, 8)).astype(np.float32), rng.normal(0, 0.5, (1, 16)).astype(np.float32)
    net = {"encoder.params": torch.tensor(enc)}
    if backbone == "torch":
        net.update({"backbone.0.weight": torch.tensor(w0), "backbone.2.weight": torch.tensor(w1)})
    else:  # tcnn.Network: fp16 params, input 8 padded to 16, output 1 padded to 16
        p0, p1 = np.zeros((16, 16), np.float32), np.zeros((16, 16), np.float32)
        p0[:, :8], p1[:1] = w0, w1
        net["backbone.params"] = torch.tensor(np.concatenate([p0.ravel(), p1.ravel()]), dtype=torch.float16)
        w0, w1 = p0[:, :8].astype(np.float16), p1[:1].astype(np.float16)
    torch.save({"net": net, "epoch": 10, "opt": {"lr": 1e-3}}, tmp_path / "epoch_10.pt")
    (tmp_path / "config.json").write_text(json.dumps({"encoding": ENC}))
    ckpt = load_source(tmp_path / "epoch_10.pt", options=SourceOptions(config=tmp_path / "config.json"))
    assert ckpt.source["format"] == "hnf-derivatives" and ckpt.config.input_map == "signed"
    x = rng.uniform(-1, 1, (1000, 3))
    got = ckpt.normalized_field()(torch.tensor(x, dtype=torch.float32)).detach().double().numpy()
    expect = _ref((x + 1) / 2, enc.astype(np.float64), [w0.astype(np.float64), w1.astype(np.float64)])
    np.testing.assert_allclose(got, expect, rtol=1e-4, atol=1e-4 * np.abs(expect).max())


def test_authors_defaults_are_checked_against_the_weights(tmp_path):
    torch.save({"net": {"encoder.params": torch.zeros(100), "backbone.0.weight": torch.zeros(64, 32),
                        "backbone.2.weight": torch.zeros(1, 64)}}, tmp_path / "ckpt.pt")
    with pytest.raises(HnfError, match="--config"):
        load_source(tmp_path / "ckpt.pt")
