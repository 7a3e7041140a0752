"""Fine-tuning (paper section 3.3), its losses, and the regularised / eikonal training options."""

from __future__ import annotations

import copy
import json
import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.field import HybridField
from hnf_cli.geometry.sdf_samples import shape_pool
from hnf_cli.geometry.shapes import Sphere, sample_shape_surface
from hnf_cli.training import finetune as ft
from hnf_cli.training.data import analytic_normal_error
from hnf_cli.training.finetune import FinetuneConfig, compute_targets, finetune, finetune_pool, jittered_batch
from hnf_cli.training.losses import eikonal_loss, fd_eikonal_loss, gradient_matching_loss, sdf_mse
from hnf_cli.training.train import TrainConfig, train_sdf

SPHERE = Sphere(0.5)
# a small pool and short runs keep the whole file well under a minute on one core
FAST = dict(pool_size=2**13, holdout=512, batch=1024, warmup=0, weight_average=0.0)
"""Small, short runs: without the default ramp and weight average, which need more steps
(test_default_schedule_improves covers them)."""


def _tiny_field(max_res: int = 128) -> HybridField:
    return HybridField(FieldConfig.preset("ngp", levels=6, log2_table_size=12, min_res=4, max_res=max_res, hidden=32))


@pytest.fixture(scope="module")
def sphere_m() -> HybridField:
    """A tiny NGP field fitted to a sphere; its finest levels leave AD normals ~12 deg off."""
    torch.manual_seed(0)
    field = _tiny_field()
    pool = shape_pool(SPHERE, 2**14, 512, seed=0)
    train_sdf(field, pool, TrainConfig(steps=300, batch=1024, lr=1e-2, lr_final=1e-3))
    return field.eval()


@pytest.fixture(scope="module")
def exact_reference() -> SimpleNamespace:
    """Exact sphere normals on exact surface points (a GroundTruthInField look-alike)."""
    points = sample_shape_surface(SPHERE, 1024, torch.Generator().manual_seed(5)).float()
    return SimpleNamespace(points=points, normals=SPHERE.normals(points.double()).numpy())


def _state(field: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in field.state_dict().items()}


def _assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


# ----------------------------------------------------------------------------- losses


def test_sdf_mse():
    pred = torch.tensor([[1.0], [2.0], [4.0]])
    assert float(sdf_mse(pred, torch.tensor([1.0, 0.0, 0.0]))) == pytest.approx((0 + 4 + 16) / 3)


def test_eikonal_zero_for_exact_sdf_and_positive_otherwise():
    points = torch.rand(512, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    exact = eikonal_loss(lambda x: x.norm(dim=-1) - 0.5, points).detach()
    doubled = eikonal_loss(lambda x: 2 * x.norm(dim=-1), points).detach()
    assert float(exact) < 1e-10
    assert float(doubled) == pytest.approx(1.0, abs=1e-5)  # |grad| = 2 everywhere
    assert float(fd_eikonal_loss(lambda x: x.norm(dim=-1) - 0.5, points, 1e-3).detach()) < 1e-4


def test_fd_eikonal_matches_eikonal_on_a_smooth_field_and_trains():
    torch.manual_seed(0)
    smooth = nn.Sequential(nn.Linear(3, 32), nn.Tanh(), nn.Linear(32, 1))
    points = torch.rand(256, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    ad = eikonal_loss(smooth, points).detach()
    fd = fd_eikonal_loss(smooth, points, 1e-3)
    assert float(ad) > 1e-2
    assert float(fd.detach()) == pytest.approx(float(ad), rel=1e-3)
    fd.backward()  # differentiable through the 6 shifted evaluations
    grads = [p.grad for p in smooth.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().max()) > 0 for g in grads)
    with pytest.raises(HnfUsageError):
        fd_eikonal_loss(smooth, points, 0.0)


def _linear_case() -> tuple[nn.Linear, torch.Tensor, torch.Tensor]:
    """F(x) = a . x + b (value a . x + b, gradient a = (1, 2, 3) everywhere), two points and
    target values with value errors 0 and 1."""
    linear = nn.Linear(3, 1)
    with torch.no_grad():
        linear.weight.copy_(torch.tensor([[1.0, 2.0, 3.0]]))
        linear.bias.fill_(0.5)
    return linear, torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), torch.tensor([0.5, 0.5])


def test_gradient_matching_terms_on_known_inputs():
    linear, points, values = _linear_case()
    grads = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 5.0]])  # squared errors 0 and 4
    total, value_term, gradient_term = gradient_matching_loss(linear, points, values, grads, lam=0.25)
    value_term, gradient_term = value_term.detach(), gradient_term.detach()
    assert float(value_term) == pytest.approx(0.5)
    assert float(gradient_term) == pytest.approx(2.0)
    assert float(total.detach()) == pytest.approx(0.5 + 0.25 * 2.0)
    total.backward()  # the gradient term reaches the weights through the double backward
    # d/dw of mean ||w - g||^2 * lam = lam * mean 2 (w - g) = 0.25 * (0, 0, -2); value term adds x * err
    torch.testing.assert_close(linear.weight.grad, torch.tensor([[1.0, 0.0, -0.5]]))


def test_gradient_matching_value_weights():
    """Per-point weights scale each point's value residual: mean(w * |F - M|^2)."""
    linear, points, values = _linear_case()
    grads = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    _, value_term, _ = gradient_matching_loss(linear, points, values, grads, lam=0.25,
                                              value_weights=torch.tensor([5.0, 3.0]))
    assert float(value_term.detach()) == pytest.approx(1.5)


# ------------------------------------------------------------------------- fine-tuning


def test_finetune_lowers_loss_and_ad_error_and_keeps_m(sphere_m, exact_reference):
    before = _state(sphere_m)
    calls = []
    # 60 steps: with the default surface weight (100) the angle falls more slowly than the 0.7x
    # this short run checks; 10 keeps the check about the optimisation, not the default's trade-off
    cfg = FinetuneConfig(sigmas=(3e-2,), steps=60, surface_weight=10.0, **FAST)
    result = finetune(sphere_m, cfg, reference=exact_reference,
                      progress=lambda i, step, v, g: calls.append((i, step, v, g)))
    _assert_same_state(before, _state(sphere_m))
    assert all(p.requires_grad for p in sphere_m.parameters())  # M's flags are untouched too
    member = result.best
    assert [c[1] for c in calls] == list(range(1, 61)) and {c[0] for c in calls} == {0}
    assert np.mean(member.gradient_terms[-5:]) < 0.5 * np.mean(member.gradient_terms[:5])
    assert member.final_value_term < 1e-3  # the consistency term keeps F close to M
    assert result.criterion == "mesh" and result.value == 3e-2 and result.parameter == "sigma"
    assert result.error < result.pre_error and result.improved
    # judged on other exact surface points than the selection set
    pre = analytic_normal_error(sphere_m, SPHERE, count=2048, seed=99)["ad_normal_angle_deg"]
    post = analytic_normal_error(result.field, SPHERE, count=2048, seed=99)["ad_normal_angle_deg"]
    assert post < 0.7 * pre, (pre, post)
    # accuracy-vs-time curve: starts at M, seconds increase, ends at the final step
    steps = [c[1] for c in member.curve]
    seconds = [c[0] for c in member.curve]
    assert steps[0] == 0 and steps[-1] == 60 and len(steps) == 11
    assert member.curve[0][2] == pytest.approx(result.pre_error)
    assert all(b > a for a, b in zip(seconds, seconds[1:]))
    assert member.seconds_per_step > 0 and member.targets_seconds > 0
    json.dumps(result.to_dict(history=True))


def test_fresh_consistency_term_runs_and_still_improves(sphere_m, exact_reference):
    """The extra |F - M|^2 term on fresh points near the batch: M untouched, the AD normals
    still improve, and the run differs from the plain loss (the term is really applied).
    Whether it preserves the surface better is measured on real meshes (docs/commands.md), not
    asserted on this tiny field (where it did not)."""
    before = _state(sphere_m)
    base = FinetuneConfig(sigmas=(3e-2,), steps=30, **FAST)
    plain = finetune(sphere_m, base, reference=exact_reference)
    fresh = finetune(sphere_m, FinetuneConfig(**{**base.__dict__, "fresh_consistency": 0.01}),
                     reference=exact_reference)
    _assert_same_state(before, _state(sphere_m))
    assert fresh.error < fresh.pre_error
    assert fresh.members[0].final_loss != plain.members[0].final_loss


def test_surface_weight_holds_the_zero_level_set(sphere_m, exact_reference):
    """A heavier value term at the pool's level-set points keeps F's zero level set nearer
    M's (mean |F| on the true sphere) than the plain loss at the same, large lambda."""
    base = FinetuneConfig(sigmas=(3e-2,), steps=40, surface_weight=0.0, **{**FAST, "lam": 1.0})
    plain = finetune(sphere_m, base, reference=exact_reference)
    held = finetune(sphere_m, replace(base, surface_weight=50.0), reference=exact_reference)
    with torch.no_grad():
        drift_plain = float(plain.field(exact_reference.points).abs().mean())
        drift_held = float(held.field(exact_reference.points).abs().mean())
    assert drift_held < drift_plain


def test_default_schedule_improves(sphere_m, exact_reference):
    """The default loss and schedule (surface weight, ramp, weight average) over a run long
    enough for them still lowers the AD error on independent exact surface points."""
    cfg = FinetuneConfig(sigmas=(3e-2,), steps=200, pool_size=2**13, holdout=512, batch=1024)
    assert cfg.warmup > 0 and cfg.weight_average > 0 and cfg.surface_weight > 0
    result = finetune(sphere_m, cfg, reference=exact_reference)
    pre = analytic_normal_error(sphere_m, SPHERE, count=2048, seed=99)["ad_normal_angle_deg"]
    post = analytic_normal_error(result.field, SPHERE, count=2048, seed=99)["ad_normal_angle_deg"]
    assert post < 0.7 * pre, (pre, post)


def test_warmup_and_weight_average_act(sphere_m, exact_reference):
    """The ramp changes the run; the weight average leaves the iterates (and losses) as they
    were and changes only the weights the member ends with."""
    base = FinetuneConfig(sigmas=(3e-2,), steps=20, **FAST)
    plain = finetune(sphere_m, base, reference=exact_reference)
    ramped = finetune(sphere_m, replace(base, warmup=10), reference=exact_reference)
    assert ramped.members[0].final_loss != plain.members[0].final_loss
    averaged = finetune(sphere_m, replace(base, weight_average=0.5), reference=exact_reference)
    # same iterates as the plain run (the average does not feed back), different end weights
    assert averaged.members[0].final_loss == plain.members[0].final_loss
    last = dict(plain.field.named_parameters())
    ended = dict(averaged.field.named_parameters())
    assert any(not torch.equal(last[name], ended[name]) for name in last)


def test_freeze_mlp_trains_the_grid_only(sphere_m, exact_reference):
    """freeze_mlp: the MLP's weights come out as M's, the grid's moved, the AD normals still
    improve; a module without grid_parameters() is refused with a usage error."""
    result = finetune(sphere_m, FinetuneConfig(sigmas=(3e-2,), steps=30, freeze_mlp=True, **FAST),
                      reference=exact_reference)
    for mine, theirs in zip(result.field.mlp_parameters(), sphere_m.mlp_parameters(), strict=True):
        assert torch.equal(mine, theirs)
    assert any(not torch.equal(mine, theirs)
               for mine, theirs in zip(result.field.grid_parameters(), sphere_m.grid_parameters(), strict=True))
    assert result.error < result.pre_error
    plain = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1))
    with pytest.raises(HnfUsageError, match="grid_parameters"):
        finetune(plain, FinetuneConfig(freeze_mlp=True, **FAST), reference=exact_reference)


def test_ensemble_keeps_the_sensible_sigma(sphere_m, exact_reference):
    before = _state(sphere_m)
    cfg = FinetuneConfig(sigmas=(0.5, 3e-2), steps=40, **FAST)
    result = finetune(Checkpoint(sphere_m, [0.0, 0.0, 0.0], 1.0, {"kind": "analytic"}), cfg, reference=exact_reference)
    _assert_same_state(before, _state(sphere_m))
    errors = [m.error for m in result.members]
    assert errors[1] < errors[0], errors
    assert result.best_index == 1 and result.value == 3e-2
    assert result.error == min(errors)


def test_ensemble_selection_with_known_scores(sphere_m, monkeypatch):
    """The best member is the one the evaluation scores lowest, whatever its position."""
    current = {}
    real_targets = ft.compute_targets
    scores = {1e-2: 9.0, 2e-2: 1.0, 3e-2: 5.0}

    def targets(field_m, points, *, value, **kw):
        current["value"] = value
        return real_targets(field_m, points, value=value, **kw)

    def fake_error(field, selection, limit=None):
        score = scores.get(current.get("value"), 20.0)
        return {"ang_deg": score, "aa1": 0.0, "aa2": 0.0, "l2": 0.0}

    monkeypatch.setattr(ft, "compute_targets", targets)
    monkeypatch.setattr(ft, "ad_normal_error", fake_error)
    cfg = FinetuneConfig(sigmas=(1e-2, 2e-2, 3e-2), steps=2, pool_size=2**11, holdout=64, batch=128, k=16)
    result = finetune(sphere_m, cfg)
    assert result.criterion == "polyfit-agreement"
    assert [m.error for m in result.members] == [9.0, 1.0, 5.0]
    assert result.best_index == 1 and result.value == 2e-2


def test_polyfit_agreement_and_fd_targets_and_checkpoint(sphere_m, tmp_path):
    cfg = FinetuneConfig(target="fd", hs=(2 / 64, 2 / 128), steps=5, pool_size=2**11, holdout=256, batch=256)
    result = finetune(sphere_m, cfg)
    assert result.criterion == "polyfit-agreement" and result.parameter == "h"
    assert result.value in (2 / 64, 2 / 128)
    assert math.isfinite(result.pre_error) and all(math.isfinite(m.error) for m in result.members)
    parent = Checkpoint(sphere_m, [0.1, 0.0, 0.0], 2.0, {"kind": "analytic", "shape": "sphere"}, sha256="ab" * 32)
    path = tmp_path / "ft.ckpt"
    save_checkpoint(ft.finetuned_checkpoint(result, parent), path)
    loaded = load_checkpoint(path)
    assert loaded.parent["sha256"] == "ab" * 32 and loaded.scale == 2.0
    assert loaded.training["kind"] == "finetune" and loaded.training["config"]["target"] == "fd"
    x = torch.rand(64, 3) * 2 - 1
    torch.testing.assert_close(loaded.field(x), result.field(x).detach())


def test_finetune_pool_mix_and_targets(sphere_m):
    points = finetune_pool(sphere_m, 1000, seed=3)
    assert points.shape == (1000, 3) and points.dtype == torch.float32
    assert points.abs().max() <= 1.0
    with torch.no_grad():
        on = sphere_m(points[:500]).abs()
    assert float(on.max()) < 1e-4  # the first half lies on M's zero level set
    near = (points[500:875].norm(dim=1) - 0.5).abs()
    assert float(near.median()) < 0.03
    torch.testing.assert_close(points, finetune_pool(sphere_m, 1000, seed=3))  # reproducible
    values, grads = compute_targets(sphere_m, points[:200], target="polyfit", value=1e-2, k=16)
    assert values.shape == (200,) and grads.shape == (200, 3) and not grads.requires_grad
    _, fd = compute_targets(sphere_m, points[:200], target="fd", value=2 / 128)
    cos = torch.nn.functional.cosine_similarity(grads, fd, dim=1)
    assert float(cos.mean()) > 0.95


@pytest.mark.parametrize("overrides", [
    dict(sigmas=()), dict(sigmas=(1e-2, -1.0)), dict(sigmas=(float("nan"),)), dict(target="ad"),
    dict(target="fd", hs=(0.0,)), dict(steps=0), dict(lr=0.0), dict(lr=float("inf")), dict(lam=-1.0),
    dict(batch=0), dict(pool_size=-3), dict(k=4), dict(sampler="halton"), dict(holdout=0),
    dict(judge_sigma=0.0), dict(eval_every=0), dict(steps=2.5), dict(lr_final=0.0), dict(lr_final=float("nan")),
    dict(sigmas=(2.0,)), dict(fresh_consistency=-0.1), dict(fresh_consistency=float("inf")),
    dict(surface_weight=-1.0), dict(surface_weight=float("nan")), dict(warmup=-1), dict(warmup=2.5),
    dict(weight_average=1.0), dict(weight_average=-0.1), dict(freeze_mlp=1), dict(freeze_mlp="yes"),
    dict(jitter=-1e-3), dict(jitter=float("nan")), dict(jitter=0.5), dict(jitter="2e-3"),
])
def test_bad_finetune_config(overrides):
    with pytest.raises(HnfUsageError):
        FinetuneConfig(**overrides).validated()


def test_finetune_config_normalises_sequences():
    cfg = FinetuneConfig(sigmas=[1e-3, 5e-3, 1e-2], hs=[2 / 64]).validated()
    assert cfg.sigmas == (1e-3, 5e-3, 1e-2) and cfg.judge == 5e-3 and cfg.members == cfg.sigmas
    assert FinetuneConfig(target="fd", hs=ft.FD_STEPS).validated().members == ft.FD_STEPS
    assert FinetuneConfig(steps=300).curve_every == 30


# ------------------------------------------------------------------- training options


def test_train_with_eikonal_fd_eikonal_and_warm_start_regularisation():
    torch.manual_seed(0)
    field = _tiny_field(64)
    pool = shape_pool(SPHERE, 4096, 256, seed=0)
    cfg = TrainConfig(steps=8, batch=256, pool_size=4096, eikonal=1e-3, fd_eikonal=1e-3, fd_h=2 / 128,
                      reg_from_step=4, reg_k=16)
    totals = []
    summary = train_sdf(field, pool, cfg, progress=lambda step, loss: totals.append(loss))
    assert len(totals) == 8
    assert summary["losses_used"] == ["mse", "eikonal", "fd_eikonal", "consistency", "gradient"]
    assert all(math.isfinite(v) for v in summary["final_losses"].values())
    reg = summary["regularisation"]
    assert reg["from_step"] == 4 and reg["target_points"] == 4096 and reg["targets_seconds"] > 0
    json.dumps(summary)


def test_train_default_reports_mse_only_and_reg_from_zero_runs():
    torch.manual_seed(0)
    pool = shape_pool(SPHERE, 2048, 128, seed=0)
    summary = train_sdf(_tiny_field(64), pool, TrainConfig(steps=3, batch=128))
    assert summary["losses_used"] == ["mse"] and "regularisation" not in summary
    assert summary["final_losses"]["mse"] == pytest.approx(summary["final_loss"])
    summary = train_sdf(_tiny_field(64), pool, TrainConfig(steps=2, batch=128, reg_from_step=0, reg_k=8))
    assert summary["losses_used"] == ["consistency", "gradient"]


@pytest.mark.parametrize("overrides", [
    dict(eikonal=-1.0), dict(fd_eikonal=float("nan")), dict(fd_h=0.0), dict(reg_from_step=10),
    dict(reg_from_step=-1), dict(reg_lambda=-0.5), dict(reg_sigma=0.0), dict(reg_k=0),
])
def test_bad_train_options(overrides):
    with pytest.raises(HnfUsageError):
        TrainConfig(steps=10, **overrides).validated()


def test_reg_k_must_exceed_the_fit_coefficients():
    pool = shape_pool(SPHERE, 1024, 64, seed=0)
    with pytest.raises(HnfUsageError, match="reg-k"):
        train_sdf(_tiny_field(64), pool, TrainConfig(steps=2, batch=64, reg_from_step=1, reg_k=4))


def test_m_is_not_aliased_by_the_result(sphere_m, exact_reference):
    result = finetune(copy.deepcopy(sphere_m), FinetuneConfig(steps=2, pool_size=2**11, holdout=64, batch=64, k=16),
                      reference=exact_reference)
    shared = {id(p) for p in sphere_m.parameters()} & {id(p) for p in result.field.parameters()}
    assert not shared


def test_compiled_evaluations_of_m_change_nothing_but_speed(sphere_m, monkeypatch):
    """`finetune(..., compile_field=True)` routes M's pool, target and judge evaluations
    through the compiled wrapper (here an identity compiler that counts its calls), and
    gives the same member as the plain run."""
    calls = []

    def counting_compile(module, **kwargs):
        def run(points):
            calls.append(len(points))
            return module(points)
        return run

    cfg = FinetuneConfig(sigmas=(3e-2,), steps=3, pool_size=2**11, holdout=64, batch=128, k=16)
    plain = finetune(sphere_m, cfg)
    monkeypatch.setattr(torch, "compile", counting_compile)
    compiled = finetune(sphere_m, cfg, compile_field=True)
    assert sum(calls) >= cfg.pool_size * cfg.k  # at least the targets went through it
    _assert_same_state(_state(plain.field), _state(compiled.field))
    assert compiled.error == plain.error


def test_jittered_batch_carries_the_targets_to_the_moved_points():
    points = torch.rand(512, 3) * 2 - 1
    points[0] = 1.0  # on the cube's corner: the moved point is clamped back into the cube
    normal = torch.tensor([0.6, 0.0, 0.8])
    values = points @ normal - 0.1  # a plane: the first-order step is exact
    gradients = normal.expand(512, 3)
    moved, moved_values = jittered_batch(points, values, gradients, 1e-2, torch.Generator().manual_seed(3))
    assert moved.abs().max() <= 1.0 and not torch.equal(moved, points)
    torch.testing.assert_close(moved_values, moved @ normal - 0.1)
    assert 5e-3 < float((moved - points)[1:].std()) < 2e-2
    again, _ = jittered_batch(points, values, gradients, 1e-2, torch.Generator().manual_seed(3))
    assert torch.equal(again, moved)  # the generator makes it reproducible
    same, same_values = jittered_batch(points, values, gradients, 0.0)
    assert same is points and same_values is values  # 0: the paper's fixed pool
