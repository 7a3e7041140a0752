"""nerfstudio's own SDFField against hnf (issues 33 and 36).

nerfstudio 1.1.5 is installed by ``make setup`` with ``--no-deps`` (plus the few packages its
field modules import). Its ``SDFField`` builds its hash grid with ``tcnn.Encoding``, which needs
CUDA; here one of two stand-ins takes its place:

- hnf's tiny-cuda-nn-layout grid (:class:`~hnf_cli.fields.nerfstudio_sdf.TcnnEncoding`: one flat
  ``params`` vector, as a real checkpoint holds it) for the run-folder reader of issue 36: hnf
  must give ``forward_geonetwork(x)[:, 0]`` to float32 rounding for hash and dense grids,
  Smoothstep and Linear, with and without grid features, points inside and outside the
  contraction's unit cube, and an sdfstudio-style folder;
- nerfstudio's own pure-torch ``HashEncoding`` for the ``torch.export`` recipe of
  docs/interop.md (issue 33): the snippet there is the one run here.

Both train a small field briefly on the exact torus SDF: hnf's polynomial fit must give better
normals than the field's own autodiff. No nerfstudio import happens in hnf itself.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

try:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import nerfstudio.fields.sdf_field as sdf_module
        from nerfstudio.data.scene_box import SceneBox
        from nerfstudio.field_components.encodings import HashEncoding
        from nerfstudio.field_components.spatial_distortions import SceneContraction
        from nerfstudio.fields.sdf_field import SDFFieldConfig
except ImportError as exc:  # pragma: no cover - CI installs it (make setup)
    pytest.skip(f"nerfstudio is not installed ({exc}); `make setup` installs nerfstudio==1.1.5 --no-deps",
                allow_module_level=True)

import yaml

from hnf_cli.fields.nerfstudio_sdf import TcnnEncoding
from hnf_cli.geometry.shapes import Torus, sample_shape_surface
from hnf_cli.interop.sources import load_source
from hnf_cli.interop.tcnn_config import field_config_from_tcnn
from tests.conftest import assert_one_line_error, run_cli

FIXTURE = Path(__file__).parent / "data" / "nerfstudio" / "neus-facto.config.yml"
TORUS = Torus()


class HnfGridAsTcnn(TcnnEncoding):
    """``tcnn.Encoding(n_input_dims, encoding_config)`` served by hnf's tiny-cuda-nn-layout grid."""

    def __init__(self, n_input_dims: int, encoding_config: dict, seed: int = 1337, dtype=None):
        network = {"otype": "FullyFusedMLP", "n_neurons": 64, "n_hidden_layers": 1}  # unused: the grid only
        super().__init__(field_config_from_tcnn(encoding_config, network, dim=n_input_dims))
        torch.nn.init.uniform_(self.params, -0.3, 0.3)  # far from tcnn's +-1e-4 start, so the grid matters


class TorchHashAsTcnn(HashEncoding):
    """``tcnn.Encoding`` served by nerfstudio's own pure-torch HashEncoding (Linear only)."""

    def __init__(self, n_input_dims: int, encoding_config: dict, seed: int = 1337, dtype=None):
        c = encoding_config
        levels, base, scale = c["n_levels"], c["base_resolution"], c["per_level_scale"]
        super().__init__(num_levels=levels, min_res=base, max_res=int(round(base * scale ** (levels - 1))),
                         log2_hashmap_size=c["log2_hashmap_size"], features_per_level=c["n_features_per_level"],
                         implementation="torch")
        self.n_output_dims = self.get_out_dim()


def build_field(encoding: type, **settings) -> tuple[torch.nn.Module, SDFFieldConfig]:
    """nerfstudio's SDFField of small settings (neus-facto's shape by default), tcnn replaced by ``encoding``."""
    options = dict(num_layers=2, hidden_dim=64, geo_feat_dim=15, num_layers_color=2, hidden_dim_color=16,
                   num_levels=6, base_res=8, max_res=128, log2_hashmap_size=12, features_per_level=2,
                   use_grid_feature=True, bias=0.5, beta_init=0.8)
    options.update(settings)
    config = SDFFieldConfig(**options)
    original = sdf_module.tcnn
    sdf_module.tcnn = SimpleNamespace(Encoding=encoding)
    try:
        torch.manual_seed(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch.nn.utils.weight_norm is deprecated (nerfstudio uses it)
            field = config.setup(aabb=SceneBox(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3])).aabb, num_images=2,
                                 spatial_distortion=SceneContraction(order=float("inf")),
                                 use_average_appearance_embedding=False)
    finally:
        sdf_module.tcnn = original
    return field.eval(), config


def write_run(folder: Path, field: torch.nn.Module, config: SDFFieldConfig, step: int = 2000,
              template: str | None = None) -> Path:
    """A run folder as nerfstudio's trainer lays it out (config.yml, nerfstudio_models/step-*.ckpt)."""
    run = folder / "outputs" / "dtu-scan65" / "neus-facto" / "2026-12-19_120000"
    (run / "nerfstudio_models").mkdir(parents=True, exist_ok=True)
    text = template if template is not None else FIXTURE.read_text()
    block = yaml.dump({"sdf_field": config}).splitlines()
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("    sdf_field:"))
    end = next(i for i in range(start + 1, len(lines)) if not lines[i].startswith("      "))
    lines[start:end] = ["    " + line for line in block]
    (run / "config.yml").write_text("\n".join(lines) + "\n")
    pipeline = {f"_model.field.{k}": v.detach().clone() for k, v in field.state_dict().items()}
    pipeline["_model.field_background"] = torch.zeros(1)
    torch.save({"step": step, "pipeline": pipeline, "optimizers": {}, "schedulers": {}, "scalers": {}},
               run / "nerfstudio_models" / f"step-{step:09d}.ckpt")
    return run


def sdf_of(field: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return field.forward_geonetwork(x)[:, 0]


def test_nerfstudio_run_gives_nerfstudios_sdf(tmp_path):
    x = torch.cat([torch.rand(2000, 3) * 2 - 1, torch.rand(500, 3) * 4 - 2])  # inside and outside the unit cube
    cases = [dict(), dict(use_hash=False, max_res=32), dict(smoothstep=False), dict(use_grid_feature=False),
             dict(num_layers=8, hidden_dim=64)]  # the last: nerfstudio's default depth, its skip connection
    for i, settings in enumerate(cases):
        field, config = build_field(HnfGridAsTcnn, **settings)
        run = write_run(tmp_path / str(i), field, config)
        ckpt = load_source(run)
        with torch.no_grad():
            ours = ckpt.normalized_field()(x)
        theirs = sdf_of(field, x)
        scale = float(theirs.abs().max())
        assert float((ours - theirs).abs().max()) <= 2e-6 * max(scale, 1.0), settings
        assert ckpt.source["format"] == "nerfstudio" and ckpt.source["step"] == 2000
        assert ckpt.config.grid_type == ("Dense" if settings.get("use_hash") is False else "Hash")
    # the folder, its config.yml and its checkpoint name the same run
    for path in (run / "config.yml", run / "nerfstudio_models" / "step-000002000.ckpt"):
        with torch.no_grad():
            assert torch.equal(load_source(path).normalized_field()(x), ours)


def test_nerfstudio_is_not_imported_when_hnf_reads_a_run(tmp_path):
    field, config = build_field(HnfGridAsTcnn)
    run = write_run(tmp_path, field, config)
    code = ("import sys; from hnf_cli.interop.sources import load_source; load_source(sys.argv[1]); "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('nerfstudio', 'tinycudann')); "
            "print(bad); sys.exit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code, str(run)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


def test_step_picks_a_checkpoint_and_the_dataparser_frame_is_applied(tmp_path, capsys):
    field, config = build_field(HnfGridAsTcnn)
    run = write_run(tmp_path, field, config, step=1000)
    other, _ = build_field(HnfGridAsTcnn, bias=0.9)
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.01)
    write_run(tmp_path, other, config, step=3000)
    x = torch.rand(100, 3) * 2 - 1
    with torch.no_grad():
        assert torch.allclose(load_source(run).normalized_field()(x), sdf_of(other, x), atol=1e-5)  # the latest
        from hnf_cli.interop.sources import SourceOptions

        first = load_source(run, options=SourceOptions(step=1000))
        assert torch.allclose(first.normalized_field()(x), sdf_of(field, x), atol=1e-5)
    code, _, err = run_cli(["normals", run, "--step", "7", "-o", tmp_path / "o.h5"], capsys)
    assert_one_line_error(code, err, 2, "--step 7", "1000, 3000")
    # data points x_data: x_scene = s (R x_data + t)
    angle = 0.3
    rotation = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                             [0.0, 0.0, 1.0]], dtype=torch.float64)
    t, s = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64), 0.5
    (run / "dataparser_transforms.json").write_text(json.dumps(
        {"transform": torch.cat([rotation, t[:, None]], 1).tolist(), "scale": s}))
    data = torch.rand(200, 3, dtype=torch.float64) * 2 - 1
    scene = s * (data @ rotation.T + t)
    ckpt = load_source(run, options=SourceOptions(step=1000))
    with torch.no_grad():
        ours = ckpt.normalized_field()(data.float())
    assert torch.allclose(ours, sdf_of(field, scene.float()) / s, atol=2e-5)  # distances in data units
    assert "original frame" in ckpt.source["frame"]


def _trained(encoding: type, steps: int = 150) -> tuple[torch.nn.Module, SDFFieldConfig]:
    """The small field fitted to the exact torus SDF (values only, as an SDF fit sees them)."""
    field, config = build_field(encoding, log2_hashmap_size=14, num_levels=8, max_res=256, smoothstep=False)
    field.train()
    optimizer = torch.optim.Adam([p for n, p in field.named_parameters() if n.startswith(("glin", "encoding"))],
                                 lr=3e-3)
    generator = torch.Generator().manual_seed(0)
    for _ in range(steps):
        x = torch.rand(4096, 3, generator=generator) * 2 - 1
        loss = (field.forward_geonetwork(x)[:, 0] - TORUS.sdf(x)).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return field.eval(), config


def _angles(normals: np.ndarray, points: np.ndarray) -> float:
    exact = TORUS.normals(torch.from_numpy(points)).numpy()
    cos = np.clip((normals * exact).sum(1) / np.linalg.norm(normals, axis=1), -1, 1)
    return float(np.degrees(np.arccos(cos)).mean())


def _normal_errors(source: Path, tmp_path: Path, capsys, tag: str) -> dict[str, float]:
    import h5py

    points = sample_shape_surface(TORUS, 1024, torch.Generator().manual_seed(3)).double().numpy()
    np.save(tmp_path / "torus-points.npy", points)
    errors = {}
    for method in ("polyfit", "ad"):
        out = tmp_path / f"{tag}-{method}.h5"
        code, _, err = run_cli(["normals", source, "--points", tmp_path / "torus-points.npy", "-m", method, "-o",
                                out, "-q", "--no-compile"], capsys)
        assert code == 0, err
        with h5py.File(out) as f:
            errors[method] = _angles(f["normals"][:], points)
    return errors


def test_a_trained_run_folder_gives_better_polyfit_normals_than_its_autodiff(tmp_path, capsys):
    field, config = _trained(HnfGridAsTcnn)
    run = write_run(tmp_path, field, config)
    errors = _normal_errors(run, tmp_path, capsys, "run")
    assert errors["polyfit"] < errors["ad"], errors
    code, _, err = run_cli(["mesh", run, "-o", tmp_path / "torus.ply", "--resolution", "64", "-q", "--no-compile"],
                           capsys)
    assert code == 0, err


def test_the_interop_pages_torch_export_recipe_on_nerfstudios_field(tmp_path, capsys):
    # the snippet of docs/interop.md that defines SdfHead, run as written on nerfstudio's own field
    from tests.test_docs_snippets import ROOT, extract

    snippet = next(s for s in extract(ROOT / "docs" / "interop.md") if "class SdfHead" in s.code)
    assert "tests/test_nerfstudio.py" in (snippet.skip or ""), "the docs must say where the snippet is tested"
    namespace: dict = {"torch": torch}
    exec(compile(snippet.code, snippet.where, "exec"), namespace)
    field, _ = _trained(TorchHashAsTcnn)
    head = namespace["SdfHead"](field).eval()
    program = torch.export.export(head, (torch.rand(8, 3),), dynamic_shapes={"x": {0: torch.export.Dim("n")}})
    torch.export.save(program, str(tmp_path / "sdf.pt2"))
    errors = _normal_errors(tmp_path / "sdf.pt2", tmp_path, capsys, "pt2")
    assert errors["polyfit"] < errors["ad"], errors
    code, _, err = run_cli(["mesh", tmp_path / "sdf.pt2", "-o", tmp_path / "torus.ply", "--resolution", "64", "-q",
                            "--no-compile"], capsys)
    assert code == 0, err


def test_sdfstudio_folder(tmp_path):
    # sdfstudio: root Config with trainer.relative_model_dir = sdfstudio_models, hash_* keys, no 2 pi in the
    # positional encoding, contraction before the network (its callers contract)
    field, config = build_field(HnfGridAsTcnn, num_layers=2)
    template = FIXTURE.read_text().replace("!!python/object:nerfstudio.engine.trainer.TrainerConfig",
                                           "!!python/object:nerfstudio.configs.base_config.Config")
    run = write_run(tmp_path, field, config, template=template)
    text = (run / "config.yml").read_text()
    text = (text.replace("      features_per_level:", "      hash_features_per_level:")
            .replace("      smoothstep:", "      hash_smoothstep:")
            .replace("      use_hash: true\n",
                     "      position_encoding_max_degree: 6\n      use_position_encoding: true\n")
            .replace("relative_model_dir: !!python/object/apply:pathlib.PosixPath\n- nerfstudio_models",
                     "trainer:\n  relative_model_dir: !!python/object/apply:pathlib.PosixPath\n  - sdfstudio_models"))
    (run / "config.yml").write_text(text)
    (run / "nerfstudio_models").rename(run / "sdfstudio_models")
    x = torch.cat([torch.rand(500, 3) * 2 - 1, torch.rand(200, 3) * 4 - 2])
    contract = SceneContraction(order=float("inf"))

    def no_two_pi(inputs):  # sdfstudio's NeRFEncoding: sin, cos of x 2^f (no 2 pi)
        scaled = (inputs[..., None] * 2.0 ** torch.arange(6.0)).reshape(len(inputs), -1)
        return torch.sin(torch.cat([scaled, scaled + torch.pi / 2], -1))

    field.position_encoding.forward = no_two_pi
    field.spatial_distortion = torch.nn.Identity()  # already contracted by the caller, as in sdfstudio
    expected = sdf_of(field, contract(x))
    ckpt = load_source(run)
    assert ckpt.config.flavour == "sdfstudio"
    with torch.no_grad():
        assert torch.allclose(ckpt.normalized_field()(x), expected, atol=2e-6)


def test_bad_runs_are_refused_with_one_line(tmp_path, capsys):
    field, config = build_field(HnfGridAsTcnn)
    cases = []
    run = write_run(tmp_path / "nerf", field, config)
    text = (run / "config.yml").read_text()
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("    sdf_field:"))
    end = next(i for i in range(start + 1, len(lines)) if not lines[i].startswith("      "))
    del lines[start:end]
    nerf = "\n".join(lines).replace("nerfstudio.models.neus_facto.NeuSFactoModelConfig",
                                    "nerfstudio.models.nerfacto.NerfactoModelConfig")
    (run / "config.yml").write_text(nerf)
    cases.append((run, "without an SDF field"))
    run = write_run(tmp_path / "empty", field, config)
    for ckpt in (run / "nerfstudio_models").iterdir():
        ckpt.unlink()
    cases.append((run, "no step-*.ckpt"))
    run = write_run(tmp_path / "unknown", field, config)
    (run / "config.yml").write_text((run / "config.yml").read_text().replace(
        "nerfstudio.fields.sdf_field.SDFFieldConfig", "nerfstudio.fields.sdf_field.FancyFieldConfig"))
    cases.append((run, "FancyFieldConfig"))
    run = write_run(tmp_path / "mismatch", field, config)
    (run / "config.yml").write_text((run / "config.yml").read_text().replace("hidden_dim: 64", "hidden_dim: 32"))
    cases.append((run, "do not match"))
    run = write_run(tmp_path / "unsafe", field, config)
    (run / "config.yml").write_text("!!python/object/apply:os.system ['touch marker']\n")
    cases.append((run, "without an SDF field"))
    for run, needle in cases:
        for command in (["normals", run, "--n", "8", "-o", tmp_path / "o.h5"], ["import", run, "-o",
                                                                               tmp_path / "o.ckpt"]):
            code, _, err = run_cli(command, capsys)
            assert_one_line_error(code, err, 1, needle)
        assert not (tmp_path / "o.h5").exists() and not (tmp_path / "o.ckpt").exists()
    assert not Path("marker").exists()


def test_import_writes_an_hnf_checkpoint_with_the_same_values(tmp_path, capsys):
    from hnf_cli.fields.checkpoint import load_checkpoint

    field, config = build_field(HnfGridAsTcnn)
    run = write_run(tmp_path, field, config)
    code, out, err = run_cli(["import", run, "-o", tmp_path / "ns.ckpt", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["max_abs_difference"] == 0.0
    back = load_checkpoint(tmp_path / "ns.ckpt")
    x = torch.rand(300, 3) * 2 - 1
    with torch.no_grad():
        assert torch.allclose(back.normalized_field()(x), sdf_of(field, x), atol=2e-6)
    assert back.config.layout == "nerfstudio"
