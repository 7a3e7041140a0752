"""--sigma auto / adaptive (hnf_cli.operators.bandwidth) and the fit's uncertainty (polyfit_stats)."""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import pytest
import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.geometry.shapes import make_shape
from hnf_cli.operators import curvature, polyfit_gradient
from hnf_cli.operators.bandwidth import SigmaSearch, cached_select_sigma, parse_sigma, select_sigma, sigma_at
from hnf_cli.operators.dispatch import curvature_quantity
from hnf_cli.operators.polyfit_stats import polyfit_with_uncertainty
from tests.conftest import assert_one_line_error, run_cli
from tests.reliability_support import tiny_field

TORUS = make_shape("torus")


def white_noise(x: torch.Tensor, amplitude: float) -> torch.Tensor:
    """Deterministic, spatially uncorrelated noise of std ``amplitude`` (uniform on +-sqrt(3) amplitude)."""
    h = torch.sin((x.double() * torch.tensor([127.1, 311.7, 74.7], dtype=torch.float64)).sum(-1)) * 43758.5453
    return (h - h.floor() - 0.5) * math.sqrt(12.0) * amplitude


def grid_noise(res: int, amplitude: float, seed: int = 0):
    """Trilinear interpolation of a random grid of cell 2 / res: noise at a hash grid's scale."""
    grid = torch.randn(res + 1, res + 1, res + 1, generator=torch.Generator().manual_seed(seed),
                       dtype=torch.float64) * amplitude

    def noise(x: torch.Tensor) -> torch.Tensor:
        u = ((x.double() + 1) / 2 * res).clamp(0, res - 1e-6)
        i = u.floor().long()
        f = u - i
        out = torch.zeros(len(x), dtype=torch.float64)
        for corner in range(8):
            d = [(corner >> a) & 1 for a in range(3)]
            w = torch.ones(len(x), dtype=torch.float64)
            for a in range(3):
                w = w * (f[:, a] if d[a] else 1 - f[:, a])
            out = out + w * grid[i[:, 0] + d[0], i[:, 1] + d[1], i[:, 2] + d[2]]
        return out

    return noise


def torus_points(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    u, v = (torch.rand(2, n, generator=g, dtype=torch.float64) * 2 * math.pi)
    ring = TORUS.major + TORUS.minor * torch.cos(v)
    return torch.stack([ring * torch.cos(u), ring * torch.sin(u), TORUS.minor * torch.sin(v)], -1).float()


def angle_deg(g: torch.Tensor, exact: torch.Tensor) -> torch.Tensor:
    n = torch.nn.functional.normalize(g.double(), dim=-1)
    return torch.rad2deg(torch.arccos((n * exact).sum(-1).clamp(-1, 1)))


# --------------------------------------------------------------------------- parsing


@pytest.mark.parametrize("text,expected", [("auto", "auto"), (" Adaptive ", "adaptive"), ("2e-3", 2e-3)])
def test_parse_sigma(text, expected):
    assert parse_sigma(text) == expected


@pytest.mark.parametrize("text", ["fast", "", "0", "-1e-2", "nan", "inf"])
def test_parse_sigma_refuses(text):
    with pytest.raises(HnfUsageError, match="--sigma"):
        parse_sigma(text)


# --------------------------------------------------------------------------- the fit with uncertainty


@pytest.mark.parametrize("sampler", ["iid", "sobol", "shared"])
def test_fit_is_bit_identical_to_polyfit(sampler):
    field = lambda x: TORUS.sdf(x) + 1e-4 * torch.sin(300 * x).sum(-1)  # noqa: E731
    p = torus_points(200, 1)
    fit = polyfit_with_uncertainty(field, p, sigma=2e-3, seed=0, sampler=sampler, chunk=37)
    assert torch.equal(fit.gradient, polyfit_gradient(field, p, sigma=2e-3, seed=0, sampler=sampler))
    quad = polyfit_with_uncertainty(field, p, sigma=2e-3, seed=0, sampler=sampler, degree=2)
    values, grad = curvature(field, p, "mean", sigma=2e-3, seed=0, sampler=sampler)
    assert torch.equal(grad, quad.gradient)
    assert torch.equal(values, curvature_quantity("mean", quad.gradient, quad.hessian))


def test_per_point_sigma_is_each_points_own_fit():
    p = torus_points(64, 2)
    sigma = torch.where(torch.arange(64) % 2 == 0, 3e-3, 2e-2).double()
    fit = polyfit_with_uncertainty(TORUS.sdf, p, sigma=sigma, seed=5)
    for value in (3e-3, 2e-2):
        alone = polyfit_with_uncertainty(TORUS.sdf, p, sigma=value, seed=5).gradient
        rows = sigma == value
        assert torch.equal(fit.gradient[rows], alone[rows])
    with pytest.raises(HnfUsageError, match="per-point sigma"):
        polyfit_with_uncertainty(TORUS.sdf, p, sigma=-sigma)


def test_uncertainty_matches_white_noise_errors():
    """With spatially white noise the residual model is exact: the predicted angular std
    gives the Rayleigh mean of the true angle errors, and the mean-curvature std the true one."""
    amplitude = 1e-3
    field = lambda x: TORUS.sdf(x.double()) + white_noise(x, amplitude)  # noqa: E731
    p = torus_points(1500, 3)
    fit = polyfit_with_uncertainty(field, p, sigma=5e-3, k=128, seed=0)
    exact = TORUS.normals(p.double())
    errors = angle_deg(fit.gradient, exact)
    predicted_mean = fit.normal_uncertainty_deg.double().mean() * math.sqrt(math.pi) / 2
    assert errors.mean() == pytest.approx(float(predicted_mean), rel=0.15)
    # a point's uncertainty grows with the noise it sees
    assert fit.residual_rms.mean() == pytest.approx(amplitude, rel=0.1)
    quad = polyfit_with_uncertainty(field, p, sigma=3e-2, k=256, seed=0, degree=2)
    h_err = curvature_quantity("mean", quad.gradient, quad.hessian).double() - TORUS.mean_curvature(p.double())
    ratio = h_err.std() / quad.mean_curvature_uncertainty.double().pow(2).mean().sqrt()
    assert 0.75 < float(ratio) < 1.33


def test_uncertainty_ranks_noisy_points_higher():
    """Noise on half the torus only: the uncertainty ranks the true errors (Spearman > 0.5)."""
    from scipy.stats import spearmanr

    field = lambda x: TORUS.sdf(x.double()) + white_noise(x, 2e-3) * (x[:, 0] > 0)  # noqa: E731
    p = torus_points(800, 4)
    fit = polyfit_with_uncertainty(field, p, sigma=5e-3, k=128, seed=0)
    errors = angle_deg(fit.gradient, TORUS.normals(p.double()))
    assert spearmanr(fit.normal_uncertainty_deg.numpy(), errors.numpy()).statistic > 0.5


# --------------------------------------------------------------------------- the criterion


def _oracle(field, p, exact, ladder, target):
    errs = []
    for s in ladder:
        if target == "normals":
            errs.append(float(angle_deg(polyfit_gradient(field, p, sigma=float(s), seed=3), exact).mean()))
        else:
            h, _ = curvature(field, p, "mean", sigma=float(s), seed=3)
            errs.append(float(((h.double() - exact).abs() / exact.abs()).mean()))
    return np.asarray(errs)


@pytest.mark.parametrize("target", ["normals", "curvature"])
def test_auto_sigma_near_the_optimum_on_a_noisy_torus(target):
    """Torus + noise of known amplitude: the chosen sigma's error, with the default fit, is close
    to the best of a fine sweep against the exact normals / curvature (selection points of
    another seed). Normals: spatially white noise; curvature: three levels of grid noise (cells
    2/64 to 2/256). (With the paper's i.i.d. k = 256 fit, the default before issue 32, the
    normals were a known miss: the chosen 2.5x the best sigma gave 2x the best error; the
    antithetic Sobol fit's error grows more slowly above its best sigma. Normals on that grid
    noise are still a miss: the criterion rises from the finest cell on and the choice is the
    bracket's end.)"""
    if target == "normals":
        field = lambda x: (TORUS.sdf(x.double()) + white_noise(x, 1e-4)).float()  # noqa: E731
    else:
        noises = [grid_noise(res, 3e-4 * 64 / res, seed=i) for i, res in enumerate((64, 128, 256))]
        field = lambda x: (TORUS.sdf(x.double()) + sum(n(x) for n in noises)).float()  # noqa: E731
    p = torus_points(400, 9)
    exact = TORUS.normals(p.double()) if target == "normals" else TORUS.mean_curvature(p.double())
    choice = select_sigma(field, torus_points(256, 0), SigmaSearch(target=target, points=256))
    errs = _oracle(field, p, exact, np.geomspace(1e-3, 1.28e-1, 22), target)
    chosen = _oracle(field, p, exact, [choice.sigma], target)[0]
    assert not choice.at_bracket_end
    assert chosen <= 1.5 * errs.min(), (choice.sigma, chosen, errs.min())
    assert len(choice.criterion) == len(choice.ladder) - 1


def test_no_minimum_in_range_warns_and_takes_the_bracket_end():
    noise = grid_noise(64, 3e-4)
    field = lambda x: (TORUS.sdf(x.double()) + noise(x)).float()  # noqa: E731
    choice = select_sigma(field, torus_points(128, 0), SigmaSearch(points=128, low=5e-4, high=2e-3))
    # below the noise's cell (2 / 64) the criterion only rises: no interior minimum
    assert choice.at_bracket_end and choice.sigma in (choice.ladder[0], choice.ladder[-1])
    assert "no minimum" in choice.warnings[0]
    assert choice.report()["at_bracket_end"] is True


def test_no_zero_level_set_is_one_clear_error():
    with pytest.raises(HnfError, match="zero level set") as info:
        select_sigma(lambda x: x.norm(dim=-1) + 5.0, options=SigmaSearch(points=16, k=16))
    assert "\n" not in str(info.value)


def test_choice_is_cached(tmp_path):
    noise = grid_noise(32, 3e-4)
    calls = []

    def field(x):
        calls.append(len(x))
        return (TORUS.sdf(x.double()) + noise(x)).float()

    opts = SigmaSearch(points=32, k=16, per_point=True)
    first = cached_select_sigma(field, "ab" * 32, opts, cache_dir=tmp_path)
    n_calls = len(calls)
    second = cached_select_sigma(field, "ab" * 32, opts, cache_dir=tmp_path)
    assert len(calls) == n_calls and second.cached and not first.cached
    assert second.sigma == first.sigma and np.array_equal(second.point_sigma, first.point_sigma)
    other = cached_select_sigma(field, "cd" * 32, opts, cache_dir=tmp_path)  # another checkpoint
    assert not other.cached
    for f in tmp_path.iterdir():
        f.write_text("{not json")
    assert not cached_select_sigma(field, "ab" * 32, opts, cache_dir=tmp_path).cached
    q = torus_points(10, 1)
    assert sigma_at(first, q).shape == (10,)


# --------------------------------------------------------------------------- the commands


@pytest.fixture
def tiny(tmp_path_factory, monkeypatch, tmp_path):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "cache"))
    return tiny_field(tmp_path_factory)


def test_default_sigma_stays_the_fixed_registry_value(tiny, tmp_path, capsys):
    # auto is opt-in: on the shared meshes it was not closer to the oracle than 1e-2 (docs/choosing-sigma.md)
    code, stdout, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--k", "64",
                                 "-o", tmp_path / "n.h5", "--json", "--quiet"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    assert "sigma_selection" not in report
    assert report["settings"]["sigma"] == 1e-2 and report["settings"]["sigma_mode"] == "fixed"


def test_normals_auto_is_recorded_and_cached(tiny, tmp_path, capsys):
    out = tmp_path / "n.h5"
    code, stdout, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--k", "64", "-o", out,
                                 "--sigma", "auto", "--json", "--quiet"], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    chosen = report["sigma_selection"]["sigma"]
    assert report["settings"]["sigma"] == chosen and report["settings"]["sigma_mode"] == "auto"
    with h5py.File(out) as f:
        assert f["normal_uncertainty_deg"].shape == (64,)
        assert json.loads(f.attrs["sigma_selection"])["sigma"] == chosen
        assert f.attrs["sigma"] == chosen
    # cached beside the ground truth ($HNF_CACHE_DIR/sigma): a second run reads it and chooses the same
    cache = list((tmp_path / "cache" / "sigma").glob("*.json"))
    assert len(cache) == 1 and json.loads(cache[0].read_text())["choice"]["sigma"] == chosen
    code, stdout, _ = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--k", "64", "-o", out,
                               "--sigma", "auto", "--force", "--json", "--quiet"], capsys)
    assert json.loads(stdout)["sigma_selection"] == report["sigma_selection"]


def test_explicit_sigma_is_unchanged(tiny, tmp_path, capsys):
    from hnf_cli.fields.checkpoint import load_checkpoint

    out = tmp_path / "n.h5"
    code, stdout, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sigma", "2e-3", "-o", out,
                                 "--json", "--quiet"], capsys)
    assert code == 0, err
    assert "sigma_selection" not in json.loads(stdout)
    ckpt = load_checkpoint(tiny.checkpoint)
    pts = (np.load(tiny.points) - np.asarray(ckpt.center)) * ckpt.scale
    expected = torch.nn.functional.normalize(polyfit_gradient(ckpt.field, torch.from_numpy(pts).float(),
                                                              sigma=2e-3, seed=0), dim=-1)  # the same defaults
    with h5py.File(out) as f:
        np.testing.assert_array_equal(f["normals"][:], expected.double().numpy())


def test_adaptive_writes_a_sigma_per_point(tiny, tmp_path, capsys):
    out = tmp_path / "c.ply"
    code, stdout, err = run_cli(["curvature", tiny.checkpoint, "--points", tiny.points, "--k", "32", "-o", out,
                                 "--sigma", "adaptive", "--json", "--quiet"], capsys)
    assert code == 0, err
    header = out.read_bytes().split(b"end_header")[0].decode()
    assert "property float sigma" in header or "property double sigma" in header
    assert "uncertainty" not in header  # the uncertainty goes to HDF5 only; PLY columns stay as they were
    sel = json.loads(stdout)["sigma_selection"]
    assert sel["point_sigma"]["min"] <= sel["point_sigma"]["max"]
    h5 = tmp_path / "adaptive.h5"
    code, _, err = run_cli(["curvature", tiny.checkpoint, "--points", tiny.points, "--k", "32", "-o", h5,
                            "--sigma", "adaptive", "--quiet"], capsys)
    assert code == 0, err
    with h5py.File(h5) as f:
        sigma = f["sigma"][:]
        assert sigma.shape == (64,) and (sigma > 0).all()
        assert f["mean_curvature_uncertainty"].shape == (64,) and f["normal_uncertainty_deg"].shape == (64,)


@pytest.mark.parametrize("value", ["fast", "0", "-3"])
def test_bad_sigma_exits_2(tiny, tmp_path, capsys, value):
    code, _, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sigma", value, "-o",
                            tmp_path / "n.h5"], capsys)
    assert_one_line_error(code, err, 2, "--sigma")


def test_adaptive_needs_polyfit(tiny, tmp_path, capsys):
    code, _, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sigma", "adaptive", "-m", "gad",
                            "-o", tmp_path / "n.h5"], capsys)
    assert_one_line_error(code, err, 2, "adaptive", "polyfit")


def test_sweep_sigma_without_mesh(tiny, tmp_path, capsys):
    out = tmp_path / "s.json"
    code, stdout, err = run_cli(["sweep-sigma", tiny.checkpoint, "--k", "32", "-o", out, "--quiet"], capsys)
    assert code == 0, err
    report = json.loads(out.read_text())
    assert float(stdout) == pytest.approx(report["best"], rel=1e-5)
    assert report["mesh"] is None and len(report["sigma_criterion"]["curve"]) >= 2
    assert out.with_suffix(".png").stat().st_size > 1000
    code, _, err = run_cli(["sweep-sigma", tiny.checkpoint, "-m", "fd", "-o", tmp_path / "f.json"], capsys)
    assert_one_line_error(code, err, 2, "--mesh")
