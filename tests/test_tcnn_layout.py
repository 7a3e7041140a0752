"""The tcnn layout against an independent float64 reference written from tiny-cuda-nn's
definitions (issue 15): hash, dense, tiled and mixed level sets, Linear / Smoothstep /
Nearest, 2D and 3D, fp16 parameters, double backward, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hnf_cli.fields.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.field import HybridField
from tests.tcnn_reference import reference_encoding, reference_mlp


def _field(rng, dtype=np.float32, **kw):
    cfg = FieldConfig(layout="tcnn", **kw).validated()
    field = HybridField(cfg)
    n = field.encoding.params.numel()
    params = rng.uniform(-1, 1, n).astype(dtype).astype(np.float64)
    field.encoding.params.data = torch.tensor(params, dtype=torch.float32).reshape(-1, cfg.features)
    mats = []
    for layer in field.mlp:
        if isinstance(layer, torch.nn.Linear):
            w = rng.normal(0, 0.5, tuple(layer.weight.shape)).astype(dtype).astype(np.float64)
            layer.weight.data = torch.tensor(w, dtype=torch.float32)
            mats.append(w)
    return cfg, field, params, mats


CASES = [
    # mixed: levels 0, 1 dense (4^3, 8^3 <= 2^10 rows), levels 2, 3 hashed
    dict(dim=3, levels=4, features=2, base_resolution=4, per_level_scale=2.0, log2_table_size=10),
    dict(dim=3, levels=3, features=2, base_resolution=5, per_level_scale=1.5, log2_table_size=19,
         grid_type="Dense", interpolation="Smoothstep"),
    dict(dim=3, levels=5, features=4, base_resolution=3, per_level_scale=1.7, log2_table_size=8,
         interpolation="Smoothstep", hash="Prime"),
    dict(dim=2, levels=6, features=2, base_resolution=4, per_level_scale=2.0, log2_table_size=7),
    dict(dim=2, levels=4, features=1, base_resolution=6, per_level_scale=1.6, log2_table_size=6,
         interpolation="Smoothstep"),
    dict(dim=3, levels=3, features=2, base_resolution=4, per_level_scale=2.0, log2_table_size=19, grid_type="Tiled"),
    dict(dim=3, levels=4, features=2, base_resolution=4, per_level_scale=2.0, log2_table_size=9,
         interpolation="Nearest"),
]


IDS = [f"{k['dim']}d-{k.get('grid_type', 'Hash')}-{k.get('interpolation', 'Linear')}" for k in CASES]


@pytest.mark.parametrize("kw", CASES, ids=IDS)
def test_encoding_and_mlp_match_the_float64_reference(kw):
    rng = np.random.default_rng(0)
    cfg, field, params, mats = _field(rng, hidden=16, layers=2, **kw)
    x = rng.uniform(0, 1, (2000, cfg.dim))
    enc, count = reference_encoding(x, params, dim=cfg.dim, levels=cfg.levels, features=cfg.features,
                                    base=cfg.base_resolution, scale_step=cfg.per_level_scale,
                                    log2_t=cfg.log2_table_size, grid=cfg.grid_type,
                                    interpolation=cfg.interpolation, hash_type=cfg.hash)
    assert count == len(params)  # the parameter layout: P_l per level, offsets the running sum
    with torch.no_grad():
        got = field.encoding(torch.tensor(x, dtype=torch.float32)).double().numpy()
        value = field(torch.tensor(x, dtype=torch.float32)).double().numpy()
    if cfg.interpolation == "Nearest":  # a point within float32 rounding of a cell centre may pick either
        assert np.mean(np.all(np.abs(got - enc) < 1e-6, axis=1)) > 0.999
    else:
        np.testing.assert_allclose(got, enc, atol=2e-5 * cfg.base_resolution * cfg.per_level_scale**cfg.levels)
        expect = reference_mlp(enc, mats)[:, 0]
        np.testing.assert_allclose(value, expect, rtol=1e-4, atol=1e-4 * np.abs(expect).max())


def test_fp16_parameters_are_read_exactly_and_evaluated_in_float32():
    rng = np.random.default_rng(1)
    cfg, field, params, mats = _field(rng, dtype=np.float16, dim=3, levels=4, features=2, base_resolution=4,
                                      per_level_scale=2.0, log2_table_size=10, hidden=16, layers=1)
    assert np.array_equal(field.encoding.params.detach().double().numpy().ravel(), params)
    x = rng.uniform(0, 1, (500, 3))
    enc, _ = reference_encoding(x, params, dim=3, levels=4, features=2, base=4, scale_step=2.0, log2_t=10)
    value = field(torch.tensor(x, dtype=torch.float32)).detach().double().numpy()
    np.testing.assert_allclose(value, reference_mlp(enc, mats)[:, 0], rtol=1e-4, atol=1e-5)


def test_signed_input_map_feeds_half_of_x_plus_one():
    rng = np.random.default_rng(2)
    _, unit, _, _ = _field(rng, dim=3, levels=3, base_resolution=4, log2_table_size=8, hidden=8, layers=1)
    signed = HybridField(FieldConfig(**{**unit.config.to_dict(), "input_map": "signed"}))
    signed.load_state_dict(unit.state_dict())
    x = torch.rand(100, 3) * 2 - 1
    assert torch.allclose(signed(x), unit((x + 1) / 2), atol=1e-6)


def test_double_backward_works_for_training_losses():
    rng = np.random.default_rng(3)
    _, field, _, _ = _field(rng, dim=3, levels=3, base_resolution=4, log2_table_size=8, hidden=8, layers=2,
                            activation="Softplus", interpolation="Smoothstep")
    x = torch.tensor(rng.uniform(0, 1, (64, 3)), dtype=torch.float32, requires_grad=True)
    (grad,) = torch.autograd.grad(field(x).sum(), x, create_graph=True)
    eikonal = ((grad.norm(dim=-1) - 1) ** 2).mean()
    eikonal.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
               for p in field.parameters())
    value, closed = field.value_and_gradient(x.detach())
    # gradients of size ~7 summed in a different order: float32 rounding is relative
    assert torch.allclose(closed, grad.detach(), rtol=1e-5, atol=1e-5) and value.shape == (64,)


def test_spatial_gradient_matches_finite_differences_of_the_reference():
    rng = np.random.default_rng(4)
    cfg, field, params, mats = _field(rng, dim=3, levels=3, base_resolution=4, per_level_scale=2.0,
                                      log2_table_size=19, interpolation="Smoothstep", hidden=8, layers=1)
    x = rng.uniform(0.05, 0.95, (50, 3))
    grad = field.value_and_gradient(torch.tensor(x, dtype=torch.float32))[1].detach().double().numpy()

    def ref(p):
        return reference_mlp(reference_encoding(p, params, dim=3, levels=3, features=2, base=4, scale_step=2.0,
                                                log2_t=19, interpolation="Smoothstep")[0], mats)[:, 0]

    h = 1e-6
    fd = np.stack([(ref(x + h * e) - ref(x - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(grad, fd, rtol=2e-3, atol=2e-3 * np.abs(fd).max())


def test_tcnn_checkpoint_round_trip_and_native_configs_unchanged(tmp_path):
    rng = np.random.default_rng(5)
    _, field, _, _ = _field(rng, dim=3, levels=3, base_resolution=4, log2_table_size=8, hidden=8, layers=1)
    path = tmp_path / "t.ckpt"
    save_checkpoint(Checkpoint(field=field, center=[0.0] * 3, scale=1.0, source={"kind": "test"}), path)
    data = torch.load(path, weights_only=True)
    assert data["version"] == 2 and data["config"]["layout"] == "tcnn"
    back = load_checkpoint(path)
    x = torch.rand(200, 3)
    assert torch.equal(back.field(x), field(x))
    native = FieldConfig.preset("ngp").to_dict()
    assert "layout" not in native  # native checkpoints keep the keys older hnf versions know
    assert FieldConfig.from_dict(native).layout == "native"


@pytest.mark.parametrize("bad, match", [(dict(grid_type="Sparse"), "grid_type"), (dict(features=3), "features"),
                                        (dict(levels=40), "32 levels"), (dict(per_level_scale=0.5), "per_level")])
def test_invalid_tcnn_settings_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        FieldConfig(layout="tcnn", **bad).validated()


@pytest.mark.parametrize("activation", ["ReLU", "LeakyReLU", "Sine", "Sigmoid", "Squareplus", "Softplus", "Tanh",
                                        "Exponential", "None"])
@pytest.mark.parametrize("interpolation, dim", [("Linear", 3), ("Smoothstep", 2), ("Nearest", 3)])
def test_closed_form_gradient_equals_autograd(activation, interpolation, dim):
    rng = np.random.default_rng(6)
    _, field, _, _ = _field(rng, dim=dim, levels=3, base_resolution=4, log2_table_size=8, hidden=8, layers=2,
                            activation=activation, interpolation=interpolation, input_map="signed")
    for layer in field.mlp:  # keep Exponential's outputs small
        if isinstance(layer, torch.nn.Linear):
            layer.weight.data *= 0.3
    x = torch.rand(128, dim) * 2 - 1
    value, grad = field.value_and_gradient(x)
    xr = x.clone().requires_grad_()
    expect = torch.autograd.grad(field(xr).sum(), xr, allow_unused=True)[0]
    expect = torch.zeros_like(x) if expect is None else expect  # Nearest: piecewise constant
    assert torch.equal(value, field(x))
    assert torch.allclose(grad, expect, rtol=1e-4, atol=1e-5 * float(expect.abs().max()) + 1e-7)
