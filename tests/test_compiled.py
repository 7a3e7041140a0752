"""`--compile`: the torch.compile'd field gives the plain field's results, falls back
cleanly when compilation fails, and never compiles what needs gradients."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from hnf_cli.fields.checkpoint import Checkpoint, save_checkpoint
from hnf_cli.fields.compiled import CompiledField, compile_field
from hnf_cli.fields.field import HybridField
from hnf_cli.operators import autodiff_gradient, polyfit_gradient
from tests.conftest import compile_test_config, run_cli, small_config


def _field(arch: str = "ngp") -> HybridField:
    torch.manual_seed(0)
    field = HybridField(compile_test_config() if arch == "ngp" else small_config(arch))
    with torch.no_grad():
        for p in field.encoding.parameters():
            p.uniform_(-0.1, 0.1)
    return field.eval().requires_grad_(False)


def _points(n: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(n, 3, generator=torch.Generator().manual_seed(seed)) * 1.8 - 0.9


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
def test_compiled_values_match_and_one_graph_serves_every_size():
    field = _field("ngp")
    wrapped = compile_field(field)
    assert compile_field(wrapped) is wrapped and wrapped.config is field.config
    with torch.no_grad():
        for n in (3000, 3001, 517):  # dynamic shapes: the operators' last chunk is shorter
            x = _points(n, seed=n)
            torch.testing.assert_close(wrapped(x), field(x), rtol=1e-5, atol=1e-6)
    if wrapped.fallback_reason is not None:
        pytest.skip(f"torch.compile is unavailable here: {wrapped.fallback_reason}")
    # the operator through the wrapper equals the operator on the plain field
    x = _points(64, seed=1)
    torch.testing.assert_close(polyfit_gradient(wrapped, x, sigma=0.02, k=32, sampler="sobol", seed=0),
                               polyfit_gradient(field, x, sigma=0.02, k=32, sampler="sobol", seed=0),
                               rtol=1e-4, atol=1e-5)


def test_gradients_run_the_plain_module():
    # autodiff never differentiates through the compiled forward graph: without a compiled gradient
    # graph (that one: tests/test_spatial_gradient.py) it runs the plain module, compiling nothing
    field = _field("dense")
    wrapped = CompiledField(field, graphs=("forward",))
    x = _points(50)
    torch.testing.assert_close(autodiff_gradient(wrapped, x), autodiff_gradient(field, x))
    assert wrapped._compiled is None and wrapped.compile_seconds == {}


def test_compiler_failure_falls_back_with_one_warning(monkeypatch):
    field = _field("triplane")

    def broken(*args, **kwargs):
        def call(points):
            raise RuntimeError("no C++ compiler found\nsecond line")
        return call

    monkeypatch.setattr(torch, "compile", broken)
    wrapped = compile_field(field)
    x = _points(40)
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler found"):
        with torch.no_grad():
            out = wrapped(x)
    assert wrapped.fallback_reason == "RuntimeError: no C++ compiler found"
    with torch.no_grad():
        torch.testing.assert_close(out, field(x))
        torch.testing.assert_close(wrapped(x), field(x))  # no second warning: pytest.warns not needed


def test_cli_compile_flag_gives_the_same_normals(tmp_path, capsys, monkeypatch):
    """`hnf normals --compile` writes the same file as without it (compiler stubbed by the
    plain module, so this checks the wiring, not inductor)."""
    monkeypatch.setattr(torch, "compile", lambda module, **kw: module)
    field = _field("ngp")
    ckpt = tmp_path / "f.ckpt"
    save_checkpoint(Checkpoint(field=field, center=[0.0, 0.0, 0.0], scale=1.0,
                               source={"kind": "mesh", "path": "x.obj", "sha256": "0" * 64}), ckpt)
    pts = _points(100).numpy().astype(np.float64)
    np.save(tmp_path / "q.npy", pts)
    outs = []
    for flag in ([], ["--compile"]):
        out = tmp_path / f"n{len(flag)}.h5"
        code, _, err = run_cli(["normals", ckpt, "--points", tmp_path / "q.npy", "-o", out, "--k", "32",
                                "--sampler", "sobol", "--quiet", *flag], capsys)
        assert code == 0, err
        with h5py.File(out) as f:
            outs.append(f["normals"][:])
    np.testing.assert_array_equal(outs[0], outs[1])


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
def test_compiled_training_follows_the_eager_run():
    """`hnf train --compile`: the same steps, to float32 rounding, as the eager run."""
    from hnf_cli.geometry.sdf_samples import shape_pool
    from hnf_cli.geometry.shapes import Sphere
    from hnf_cli.training.train import TrainConfig, train_sdf

    pool = shape_pool(Sphere(0.5), 2**13, 512, seed=0)
    config = TrainConfig(steps=25, batch=1024, lr=1e-2, fd_eikonal=1e-3)
    fields = []
    for compiled in (False, True):
        torch.manual_seed(0)
        field = HybridField(compile_test_config())
        summary = train_sdf(field, pool, config, compile_steps=compiled)
        fields.append((field, summary))
    (eager, s_eager), (comp, s_comp) = fields
    assert s_comp["final_losses"].keys() == {"mse", "fd_eikonal"}
    assert s_comp["final_loss"] == pytest.approx(s_eager["final_loss"], rel=1e-2)
    x = _points(500)
    with torch.no_grad():
        torch.testing.assert_close(comp(x), eager(x), rtol=0, atol=2e-3)


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
def test_compiled_graphs_are_cached_under_the_hnf_cache(tmp_path, monkeypatch):
    # a second run loads the graph from disk: inductor's cache lives under $HNF_CACHE_DIR/inductor
    from hnf_cli.fields.compiled import graph_cache_dir

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path))
    assert graph_cache_dir() == tmp_path / "inductor"
    wrapped = compile_field(_field("dense"))
    with torch.no_grad():
        wrapped(_points(100))
    if wrapped.fallback_reason is not None:
        pytest.skip(f"torch.compile is unavailable here: {wrapped.fallback_reason}")
    import os

    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "inductor")
    assert any((tmp_path / "inductor").rglob("*")), "nothing was written to the graph cache"


def test_automatic_compile_needs_a_working_compiler(monkeypatch):
    from hnf_cli.fields import compiled
    from hnf_cli.fields.compile_policy import plan_graphs
    from hnf_cli.jobs.common import is_compiled, maybe_compiled

    compiled.compiler_available.cache_clear()
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    field = _field("dense")
    try:
        assert compiled.compiler_available() is False
        assert not plan_graphs(field, {"forward": 10**12}, "cpu")["forward"].compile  # auto: no compiler
        assert not is_compiled(maybe_compiled(field, None, {"forward": 10**12}))
        assert is_compiled(maybe_compiled(field, True, {"forward": 1}))  # --compile forces (then falls back)
    finally:
        compiled.compiler_available.cache_clear()
    monkeypatch.setenv("CXX", "false")  # found, but builds nothing
    try:
        assert compiled.compiler_available() is False
    finally:
        compiled.compiler_available.cache_clear()
