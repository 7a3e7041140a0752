"""HybridField.value_and_gradient: the spatial gradient in closed form (encodings' interpolation
weights differentiated, the MLP carried forward) equals autograd's to float32 rounding, on every
architecture, in 2D and 3D, at random points and exactly on cell boundaries; compiled, it serves
the autodiff operators with the same results."""

from __future__ import annotations

import pytest
import torch

from hnf_cli.fields.compiled import compile_field
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.field import HybridField, NormalizedField
from hnf_cli.operators import autodiff_gradient, gaussian_autodiff_gradient

CONFIGS = {
    "ngp-3d": FieldConfig(levels=6, log2_table_size=10, min_res=4, max_res=64),
    "ngp-2d": FieldConfig(dim=2, levels=5, log2_table_size=8, min_res=4, max_res=64),
    "dense-3d": FieldConfig(arch="dense", levels=3, min_res=4, max_res=16),
    "dense-2d": FieldConfig(arch="dense", dim=2, levels=3, min_res=4, max_res=16),
    "triplane-3d": FieldConfig(arch="triplane", features=8, max_res=17, hidden=32),
    "triplane-2d": FieldConfig(arch="triplane", dim=2, features=8, max_res=17, hidden=32),
    # the compiled tests' field (fewer levels: half the compilation, the same kinds of level)
    "ngp-compile": FieldConfig(levels=2, log2_table_size=10, min_res=4, max_res=64),
    "ngp-vector": FieldConfig(levels=4, log2_table_size=8, min_res=4, max_res=32, out_dim=3, layers=3, hidden=16),
}


def _field(config: FieldConfig) -> HybridField:
    torch.manual_seed(0)
    field = HybridField(config)
    with torch.no_grad():  # features large enough that every ReLU pattern and corner matters
        for p in field.encoding.parameters():
            p.uniform_(-1.0, 1.0)
    return field.eval().requires_grad_(False)


def _autograd(field, x: torch.Tensor) -> torch.Tensor:
    x = x.clone().requires_grad_(True)
    out = field(x)
    if out.dim() == 1:
        return torch.autograd.grad(out.sum(), x)[0]
    return torch.stack([torch.autograd.grad(out[:, i].sum(), x, retain_graph=True)[0]
                        for i in range(out.shape[1])], dim=1)


def _points(dim: int, resolution: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(1)
    random = torch.rand(512, dim, generator=generator) * 2 - 1
    # exactly on cell faces and vertices of the finest grid: (x + 1) * res / 2 an integer
    on_grid = (torch.randint(0, resolution + 1, (256, dim), generator=generator).float() / resolution) * 2 - 1
    mixed = random[:256].clone()
    mixed[:, 0] = on_grid[:, 0]
    return torch.cat([random, on_grid, mixed])


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_closed_form_gradient_equals_autograd(name):
    config = CONFIGS[name]
    field = _field(config)
    x = _points(config.dim, config.resolutions()[-1] if config.arch != "triplane" else config.max_res - 1)
    value, grad = field.value_and_gradient(x)
    torch.testing.assert_close(value, field(x), rtol=0, atol=1e-6)
    ad = _autograd(field, x)
    scale = ad.abs().max()
    torch.testing.assert_close(grad / scale, ad / scale, rtol=0, atol=2e-6)


def test_normalized_field_gradient_is_in_the_original_frame():
    field = _field(CONFIGS["ngp-3d"])
    wrapped = NormalizedField(field, torch.tensor([1.0, -2.0, 0.5]), 0.25)
    x = torch.tensor([[1.0, -2.0, 0.5]]) + torch.rand(64, 3) * 3 - 1.5
    value, grad = wrapped.value_and_gradient(x)
    torch.testing.assert_close(value, wrapped(x))
    torch.testing.assert_close(grad, _autograd(wrapped, x), rtol=1e-5, atol=1e-5)


def test_the_gradient_is_differentiable_in_the_weights():
    # a loss on the closed-form gradient needs only a first-order backward, and its weight
    # gradients equal those of the double-backward loss
    field = _field(CONFIGS["ngp-3d"]).requires_grad_(True)
    x = torch.rand(128, 3) * 2 - 1
    target = torch.nn.functional.normalize(x, dim=-1)
    params = list(field.parameters())
    _, grad = field.value_and_gradient(x)
    ours = torch.autograd.grad(((grad - target) ** 2).sum(), params, allow_unused=True)
    xr = x.clone().requires_grad_(True)
    (ad,) = torch.autograd.grad(field(xr).sum(), xr, create_graph=True)
    reference = torch.autograd.grad(((ad - target) ** 2).sum(), params, allow_unused=True)
    for a, b, p in zip(ours, reference, params):
        # a weight that does not move the gradient (the last bias): no gradient, or zeros
        a = torch.zeros_like(p) if a is None else a
        b = torch.zeros_like(p) if b is None else b
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5 * float(b.abs().max().clamp_min(1.0)))


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
def test_compiled_autodiff_operators_use_the_closed_form_with_the_same_results():
    field = _field(CONFIGS["ngp-compile"])
    compiled = compile_field(field)
    x = torch.rand(700, 3) * 1.8 - 0.9
    fast = compiled.no_grad_value_and_gradient(x)
    if compiled.fallback_reason is not None:
        pytest.skip(f"torch.compile unavailable here: {compiled.fallback_reason}")
    assert fast is not None
    torch.testing.assert_close(autodiff_gradient(compiled, x), autodiff_gradient(field, x), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(gaussian_autodiff_gradient(compiled, x, sigma=1e-2, k=8, seed=0),
                               gaussian_autodiff_gradient(field, x, sigma=1e-2, k=8, seed=0), rtol=1e-4, atol=1e-5)
    # a plain callable has no closed form: autograd, as before
    sphere = lambda p: p.norm(dim=-1) - 0.5  # noqa: E731
    torch.testing.assert_close(autodiff_gradient(sphere, x), torch.nn.functional.normalize(x, dim=-1))


def _double_backward_losses(field, x, values, targets):
    """The losses as the double-backward path computes them (autograd, create_graph)."""
    xr = x.clone().requires_grad_(True)
    out = field(xr)
    (ad,) = torch.autograd.grad(out.sum(), xr, create_graph=True)
    matching = torch.mean((out - values) ** 2) + 0.3 * torch.mean((ad - targets).pow(2).sum(-1))
    eikonal = torch.mean((ad.pow(2).sum(-1).clamp_min(1e-12).sqrt() - 1) ** 2)
    return matching, eikonal


def _assert_same_parameter_gradients(ours, reference, params):
    for a, b, p in zip(ours, reference, params):
        a = torch.zeros_like(p) if a is None else a
        b = torch.zeros_like(p) if b is None else b
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5 * float(b.abs().max().clamp_min(1.0)))


@pytest.mark.parametrize("name", ["ngp-3d", "ngp-2d", "dense-3d", "triplane-3d"])
def test_losses_on_the_gradient_equal_the_double_backward_path(name):
    # eikonal and gradient matching take the closed form: a first-order backward whose weight
    # gradients equal those of the double backward through autograd, at cell boundaries too
    from hnf_cli.training.losses import eikonal_loss, gradient_matching_loss

    config = CONFIGS[name]
    field = _field(config).requires_grad_(True)
    x = _points(config.dim, config.resolutions()[-1] if config.arch != "triplane" else config.max_res - 1)
    targets = torch.nn.functional.normalize(torch.randn(len(x), config.dim, generator=torch.Generator().manual_seed(3)),
                                            dim=-1)
    values = torch.zeros(len(x))
    params = list(field.parameters())
    matching, _, _ = gradient_matching_loss(field, x, values, targets, 0.3)
    eikonal = eikonal_loss(field, x)
    ref_matching, ref_eikonal = _double_backward_losses(field, x, values, targets)
    torch.testing.assert_close(matching, ref_matching, rtol=1e-5, atol=0)
    torch.testing.assert_close(eikonal, ref_eikonal, rtol=1e-5, atol=0)
    for ours, reference in ((matching, ref_matching), (eikonal, ref_eikonal)):
        _assert_same_parameter_gradients(torch.autograd.grad(ours, params, allow_unused=True),
                                         torch.autograd.grad(reference, params, allow_unused=True, retain_graph=True),
                                         params)


def test_closed_form_tables_backward_equals_the_composed_autograd_path():
    # GridValueAndSlopes (hand-written backward, one buffer for all tables) against autograd
    # through the composed interpolation (taken when the points require gradients)
    field = _field(CONFIGS["ngp-3d"]).requires_grad_(True)
    x = _points(3, 64)
    weights = torch.randn(len(x), 4, field.config.encoding_width, generator=torch.Generator().manual_seed(2))
    tables = list(field.encoding.parameters())
    fast = torch.autograd.grad((field.encoding.value_and_slopes(x) * weights).sum(), tables)
    composed = torch.autograd.grad((field.encoding.value_and_slopes(x.clone().requires_grad_(True)) * weights).sum(),
                                   tables)
    for a, b in zip(fast, composed):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
def test_compiled_training_losses_equal_eager():
    # hnf train/finetune --compile: the loss on the closed-form gradient, compiled, trains the
    # same weights (first-order backward through the compiled graph)
    from hnf_cli.training.losses import gradient_matching_loss

    field = _field(CONFIGS["ngp-compile"]).requires_grad_(True)
    compiled = compile_field(field, training=True)
    x = torch.rand(300, 3) * 2 - 1
    targets = torch.nn.functional.normalize(x, dim=-1)
    params = list(field.parameters())
    ours, _, _ = gradient_matching_loss(compiled, x, torch.zeros(300), targets, 0.3)
    if compiled.fallback_reason is not None:
        pytest.skip(f"torch.compile unavailable here: {compiled.fallback_reason}")
    eager, _, _ = gradient_matching_loss(field, x, torch.zeros(300), targets, 0.3)
    torch.testing.assert_close(ours, eager, rtol=1e-5, atol=0)
    _assert_same_parameter_gradients(torch.autograd.grad(ours, params), torch.autograd.grad(eager, params), params)


def test_eager_gad_uses_the_closed_form_with_the_same_results():
    field = _field(CONFIGS["ngp-3d"])
    x = torch.rand(200, 3) * 1.8 - 0.9
    ours = gaussian_autodiff_gradient(field, x, sigma=1e-2, k=16, seed=0)
    plain = gaussian_autodiff_gradient(lambda p: field(p), x, sigma=1e-2, k=16, seed=0)  # autograd
    torch.testing.assert_close(ours, plain, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(autodiff_gradient(field, x), autodiff_gradient(lambda p: field(p), x),
                               rtol=1e-4, atol=1e-5)
