"""The default sigma / h follow the field's finest grid cell (issue 41, item 5).

``finest_cell()`` of each field kind is checked two ways: against the resolution definitions of
its config (hnf's native grids: N_l cells across [-1, 1]; triplanes: max_res texels, max_res - 1
cells; tiny-cuda-nn grids: vertices 1 / S_l apart on [0, 1], S_l = base * scale^l - 1; nerfstudio:
that grid on [0, 1]^3 = [-2, 2]^3 of the contracted scene), and by finding, along a line of
normalised points, the kinks of the trilinear features the field itself computes: their spacing
is the cell in the frame the operators work in. Then real ``hnf normals`` / ``curvature`` /
``evaluate`` runs show the default chosen from it and recorded (``settings.sigma_from``), given
values kept, and a field without a grid keeping the fixed default.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
import torch

from hnf_cli.fields.checkpoint import Checkpoint, save_checkpoint
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.field import HybridField
from hnf_cli.fields.nerfstudio_sdf import NerfstudioSdf, NerfstudioSdfConfig
from hnf_cli.fields.tcnn import tcnn_from_native
from hnf_cli.length_scales import finest_cell
from hnf_cli.methods import DEFAULT_FIELD_CELL, MAX_DEFAULT_LENGTH, METHODS, default_length
from tests.conftest import run_cli


def expected_length(method: str, cell: float | None, curvature: bool = False) -> float:
    """The rule, from the registry's numbers: the fixed default, raised to ``cells`` finest cells."""
    entry = METHODS[method]
    fixed = entry.curvature_default if curvature else entry.default
    cells = entry.curvature_cells if curvature else entry.cells
    return fixed if cells is None or cell is None else min(max(fixed, cells * cell), MAX_DEFAULT_LENGTH)


def expected_from(method: str, cell: float | None, curvature: bool = False) -> str:
    """How :func:`default_length` says it chose, from the registry's numbers."""
    entry = METHODS[method]
    cells = entry.curvature_cells if curvature else entry.cells
    if cell is None:
        return "fixed default"
    if cells is None:
        return f"fixed default (finest cell {cell:.6g})"
    if cells * cell <= (entry.curvature_default if curvature else entry.default):
        return f"fixed default (above finest cell x {cells:g} = {cells * cell:.3g})"
    return f"finest cell x {cells:g} (cell {cell:.6g})"


@pytest.fixture
def multiples(monkeypatch):
    """The registry with a floor of finest cells for each length (hnf ships none: the measured best
    length does not follow the cell, docs/benchmarks.md); the mechanism must still apply them."""
    from dataclasses import replace

    for name, normals, curvature in (("polyfit", 3.0, 3.5), ("gad", 2.0, None), ("fd", 2.5, 3.25)):
        monkeypatch.setitem(METHODS, name, replace(METHODS[name], cells=normals, curvature_cells=curvature))


def kink_spacing(features, low: float, high: float, steps: int = 4000) -> float:
    """Median distance between the kinks of ``features`` (a map of (N, 3) points to (N, C)) along
    the x axis from ``low`` to ``high`` (y, z fixed off the grid lines): where the second
    difference of a piecewise-linear function is not zero."""
    x = torch.linspace(low, high, steps + 1, dtype=torch.float64)
    points = torch.stack([x, torch.full_like(x, 0.1234567), torch.full_like(x, -0.2345678)], dim=1)
    with torch.no_grad():
        values = features(points.float()).double().reshape(len(x), -1)
    second = (values[2:] - 2 * values[1:-1] + values[:-2]).abs().sum(dim=1)
    kinks = x[1:-1][second > 1e-3 * float(second.max())].numpy()
    groups = np.split(kinks, np.where(np.diff(kinks) > 2.5 * (high - low) / steps)[0] + 1)  # neighbours: one kink
    centres = np.array([group.mean() for group in groups if len(group)])
    assert len(centres) >= 4, "too few kinks to measure the cell"
    return float(np.median(np.diff(centres)))


def randomised(module: torch.nn.Module) -> torch.nn.Module:
    """``module`` with every weight uniform in [-1, 1] (grids start near zero: no visible kinks)."""
    torch.manual_seed(0)
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.uniform_(-1.0, 1.0)
    return module.eval()


# --------------------------------------------------------------------------- finest_cell per field kind

@pytest.mark.parametrize("config, cell", [
    (FieldConfig(), 2 / 2048),  # hnf's default: 2048 cells across [-1, 1]
    (FieldConfig.preset("ngp", levels=4, log2_table_size=10, min_res=8, max_res=512), 2 / 512),
    (FieldConfig.preset("dense"), 2 / 256),
    (FieldConfig.preset("dense", levels=1, min_res=24, max_res=24), 2 / 24),
    (FieldConfig.preset("triplane", max_res=65), 2 / 64),
], ids=["default-ngp", "ngp-512", "dense-256", "dense-24", "triplane-65"])
def test_native_fields_finest_cell_is_two_over_the_finest_resolution(config, cell):
    with torch.device("meta"):
        field = HybridField(config)
    assert math.isclose(finest_cell(field), cell, rel_tol=1e-12)


@pytest.mark.parametrize("input_map, span", [("signed", 2.0), ("unit", 1.0)])
def test_tcnn_layout_finest_cell_follows_tiny_cuda_nns_level_scale(input_map, span):
    from dataclasses import replace

    config = replace(tcnn_from_native(FieldConfig.preset("ngp", levels=5, log2_table_size=12, min_res=16,
                                                         max_res=256)), input_map=input_map).validated()
    field = HybridField(config)
    top = config.base_resolution * config.per_level_scale ** (config.levels - 1) - 1  # tcnn's S of the last level
    assert math.isclose(finest_cell(field), span / top, rel_tol=1e-5)
    # hnf's default field in the tcnn layout (issue 41: the calibration holds there too)
    default = HybridField(tcnn_from_native(FieldConfig()))
    assert math.isclose(finest_cell(default), 2 / 2047, rel_tol=1e-5)


def test_an_instant_ngp_field_placed_on_the_signed_cube_has_twice_its_unit_cell():
    from dataclasses import replace

    from hnf_cli.interop.sources import to_signed_cube

    config = replace(tcnn_from_native(FieldConfig.preset("ngp", levels=3, log2_table_size=10, min_res=8,
                                                         max_res=64)), input_map="unit").validated()
    field = HybridField(config).eval()
    unit_cell = finest_cell(field)
    ckpt = to_signed_cube(Checkpoint(field=field, center=[0.0] * 3, scale=1.0, source={"kind": "import"}))
    assert ckpt.field.config.input_map == "signed"
    assert math.isclose(finest_cell(ckpt.field), 2 * unit_cell, rel_tol=1e-12)


def test_nerfstudio_sdf_cell_is_four_over_its_finest_scale():
    config = NerfstudioSdfConfig(num_levels=4, base_res=16, max_res=256, log2_hashmap_size=12, num_layers=2,
                                 hidden_dim=16, geo_feat_dim=8, skip_in=())
    # level scales 16 * b^l - 1, b = (256 / 16)^(1 / 3): the last is 255 vertices apart on [0, 1]
    assert math.isclose(finest_cell(NerfstudioSdf(config)), 4 / 255, rel_tol=1e-5)
    from dataclasses import replace

    assert finest_cell(NerfstudioSdf(replace(config, use_grid_feature=False))) is None


def test_fields_without_a_grid_have_no_cell():
    assert finest_cell(torch.nn.Linear(3, 1)) is None
    assert finest_cell(object()) is None


@pytest.mark.parametrize("kind", ["native-dense", "tcnn-signed", "triplane"])
def test_the_kinks_of_the_grid_features_are_one_cell_apart(kind):
    if kind == "native-dense":
        field = HybridField(FieldConfig.preset("dense", levels=1, min_res=20, max_res=20, hidden=8))
    elif kind == "triplane":
        field = HybridField(FieldConfig.preset("triplane", features=4, max_res=21, hidden=8))
    else:
        native = FieldConfig.preset("dense", levels=1, min_res=20, max_res=20, hidden=8)
        field = HybridField(tcnn_from_native(native))
    encoding = randomised(field).encoding
    assert kink_spacing(encoding, -0.7, 0.7) == pytest.approx(finest_cell(field), rel=0.01)


def test_the_nerfstudio_grid_kinks_are_one_cell_apart_in_the_normalised_frame():
    config = NerfstudioSdfConfig(num_levels=1, base_res=48, max_res=48, log2_hashmap_size=19, num_layers=2,
                                 hidden_dim=16, geo_feat_dim=8, skip_in=(), smoothstep=False, grid_type="Dense")
    field = randomised(NerfstudioSdf(config))
    seen = []
    hook = field.encoding.register_forward_hook(lambda module, args, out: seen.append(out))

    def features(points: torch.Tensor) -> torch.Tensor:  # what the field's own forward feeds its grid
        seen.clear()
        field(points)
        return seen[0]

    try:
        spacing = kink_spacing(features, -0.7, 0.7)
    finally:
        hook.remove()
    assert spacing == pytest.approx(finest_cell(field), rel=0.01)


# --------------------------------------------------------------------------- the default in real runs

@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
    """A small, coarse hash-grid checkpoint (finest resolution 32) and query points."""
    folder = tmp_path_factory.mktemp("sigma-from-resolution")
    torch.manual_seed(0)
    field = HybridField(FieldConfig.preset("ngp", levels=3, log2_table_size=10, min_res=8, max_res=32, hidden=16))
    ckpt = folder / "grid.ckpt"
    save_checkpoint(Checkpoint(field=field, center=[0.0] * 3, scale=1.0, source={"kind": "mesh"}), ckpt)
    points = folder / "points.npy"
    np.save(points, np.random.default_rng(0).uniform(-0.5, 0.5, size=(32, 3)))
    return ckpt, points, folder, 2 / 32


def _report(args, capsys):
    code, stdout, err = run_cli([*args, "--json", "-q", "-f"], capsys)
    assert code == 0, err
    return json.loads(stdout)


def test_the_shipped_defaults_on_a_coarse_grid(grid_run, capsys):
    """polyfit's sigma and FD's h stay fixed (measured: they do not follow the cell); GAD's sigma is
    at least half a finest cell."""
    ckpt, points, folder, cell = grid_run
    settings = _report(["normals", ckpt, "--points", points, "-o", folder / "fixed.h5"], capsys)["settings"]
    assert (settings["sigma"], settings["h"]) == (METHODS["polyfit"].default, METHODS["fd"].default)
    assert settings["sigma_from"] == settings["h_from"] == f"fixed default (finest cell {cell:.6g})"
    assert (settings["sigma_from"], settings["h_from"]) == (expected_from("polyfit", cell), expected_from("fd", cell))
    gad = _report(["normals", ckpt, "-m", "gad", "--points", points, "-o", folder / "gad.h5"], capsys)["settings"]
    assert gad["sigma"] == 0.5 * cell > METHODS["gad"].default
    assert gad["sigma_from"] == f"finest cell x 0.5 (cell {cell:.6g})" == expected_from("gad", cell)


def test_normals_default_follows_the_finest_cell_and_is_recorded(grid_run, multiples, capsys):
    ckpt, points, folder, cell = grid_run
    assert METHODS["polyfit"].cells * cell > METHODS["polyfit"].default  # the floor binds on this coarse grid
    settings = _report(["normals", ckpt, "--points", points, "-o", folder / "n.h5"], capsys)["settings"]
    assert math.isclose(settings["sigma"], METHODS["polyfit"].cells * cell, rel_tol=1e-12)
    assert settings["sigma_from"] == f"finest cell x {METHODS['polyfit'].cells:g} (cell {cell:.6g})"
    assert math.isclose(settings["h"], expected_length("fd", cell), rel_tol=1e-12)
    assert settings["h_from"] == expected_from("fd", cell)
    import h5py

    with h5py.File(folder / "n.h5") as f:  # the output file records the same choice
        assert f.attrs["sigma"] == settings["sigma"] and f.attrs["sigma_from"] == settings["sigma_from"]


def test_gad_and_curvature_take_their_own_multiples(grid_run, multiples, capsys):
    ckpt, points, folder, cell = grid_run
    gad = _report(["normals", ckpt, "-m", "gad", "--points", points, "-o", folder / "g.h5"], capsys)["settings"]
    assert math.isclose(gad["sigma"], expected_length("gad", cell), rel_tol=1e-12)
    assert gad["sigma_from"] == expected_from("gad", cell)
    curvature = _report(["curvature", ckpt, "--points", points, "-o", folder / "c.h5"], capsys)["settings"]
    assert math.isclose(curvature["sigma"], expected_length("polyfit", cell, curvature=True), rel_tol=1e-12)
    assert math.isclose(curvature["h"], expected_length("fd", cell, curvature=True), rel_tol=1e-12)
    assert curvature["sigma_from"] == expected_from("polyfit", cell, curvature=True)
    assert curvature["sigma"] != gad["sigma"]  # each its own multiple


def test_given_lengths_are_kept(grid_run, multiples, capsys):
    ckpt, points, folder, _ = grid_run
    settings = _report(["normals", ckpt, "--points", points, "--sigma", "0.0123", "--h", "0.0321",
                        "-o", folder / "given.h5"], capsys)["settings"]
    assert (settings["sigma"], settings["sigma_from"]) == (0.0123, "given")
    assert (settings["h"], settings["h_from"]) == (0.0321, "given")


def test_a_field_without_a_grid_keeps_the_fixed_default(tmp_path, multiples, capsys, monkeypatch):
    (tmp_path / "mlp_field.py").write_text(
        "import torch\n\n"
        "def make():\n"
        "    torch.manual_seed(0)\n"
        "    return torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Softplus(), torch.nn.Linear(16, 1))\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "mlp_field", raising=False)
    points = tmp_path / "points.npy"
    np.save(points, np.random.default_rng(1).uniform(-0.5, 0.5, size=(16, 3)))
    settings = _report(["normals", "--field", "mlp_field:make", "--points", points, "-o", tmp_path / "m.h5"],
                       capsys)["settings"]
    assert (settings["sigma"], settings["sigma_from"]) == (METHODS["polyfit"].default, "fixed default")
    assert (settings["h"], settings["h_from"]) == (METHODS["fd"].default, "fixed default")


def test_evaluate_records_each_lengths_origin(grid_run, multiples, tmp_path, capsys):
    import trimesh

    ckpt, _, _, cell = grid_run
    mesh = tmp_path / "ball.obj"
    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(mesh)
    report = _report(["evaluate", "--mesh", mesh, ckpt, "--methods", "polyfit,fd", "--curvature-methods", "",
                      "--eval-points", "64", "--no-surface", "--sfd-h", "0.02", "-o", tmp_path / "e.json"], capsys)
    settings = report["settings"]
    assert math.isclose(settings["polyfit_sigma"], expected_length("polyfit", cell), rel_tol=1e-12)
    assert settings["sigma_from"] == settings["lengths_from"]["polyfit_sigma"] == expected_from("polyfit", cell)
    assert settings["h_from"] == expected_from("fd", cell)
    assert settings["lengths_from"]["sfd_h"] == "given" and settings["sfd_h"] == 0.02
    polyfit_row = next(row for row in report["rows"] if row["method"] == "polyfit")
    assert polyfit_row["value"] == settings["polyfit_sigma"]


@pytest.mark.parametrize("layout", ["native", "tcnn"])
def test_default_fields_keep_the_fixed_defaults(layout):
    """The calibration target: on hnf's default field (both layouts) the defaults stay the fixed ones."""
    config = FieldConfig() if layout == "native" else tcnn_from_native(FieldConfig())
    with torch.device("meta"):
        default = HybridField(config)
    assert finest_cell(default) == pytest.approx(DEFAULT_FIELD_CELL, rel=1e-3)
    for name, entry in METHODS.items():
        for curvature, fixed in ((False, entry.default), (True, entry.curvature_default)):
            if fixed is not None:
                value, how = default_length(name, default, curvature)
                assert value == fixed and how.startswith("fixed default"), (name, curvature, how)


def test_the_default_never_leaves_the_domain(multiples):
    from types import SimpleNamespace

    value, how = default_length("polyfit", SimpleNamespace(finest_cell=lambda: 1.0))  # a grid of 2 cells
    assert value == MAX_DEFAULT_LENGTH and "capped" in how
