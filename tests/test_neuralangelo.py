"""Neuralangelo log folders read directly (issue 41, items 1 and 4).

The folders are laid out as Neuralangelo's trainer writes them (NVlabs/neuralangelo at
94390b6: imaginaire's ``Checkpointer.save`` and ``Config.save_config``): ``config.yaml``
(``yaml.safe_dump`` of the merged config), ``epoch_EEEEE_iteration_IIIIIIIII_checkpoint.pt``
(``torch.save({"model", "optim", "sched", "epoch", "iteration"})``, the model's weights under
``module.``) and ``latest_checkpoint.txt``. hnf's SDF is checked against an independent
float64 reading written here from Neuralangelo's definitions (``NeuralSDF.encode`` /
``set_active_levels`` / ``MLPforNeuralSDF.forward``; the hash grid from
:mod:`tests.tcnn_reference`), with mid-training checkpoints whose coarse-to-fine mask leaves
fine levels out.
"""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from hnf_cli.interop.sources import SourceOptions, load_source
from tests.conftest import assert_one_line_error, run_cli
from tests.tcnn_reference import reference_encoding

SMALL = dict(levels=6, dim=2, dict_size=12, min_logres=3, max_logres=6, num_layers=2, hidden_dim=32, skip=[1],
             init_active_level=2, c2f_step=100, warm_up_end=200, taps=4, beta=100)


def neuralangelo_config(**overrides) -> dict:
    """A config as Neuralangelo's train.py dumps it (base.yaml merged with a run's settings)."""
    o = {**SMALL, **overrides}
    return {
        "logdir": "logs/dtu/scan65", "max_iter": 500000, "logging_iter": 9999999999999, "image_save_iter": 9999999999,
        "checkpoint": {"save_iter": 20000, "save_latest_iter": 9999999999, "save_epoch": 9999999999,
                       "save_period": 9999999999, "strict_resume": True},
        "trainer": {"type": "projects.neuralangelo.trainer", "ema_config": {"enabled": o.get("ema", False),
                                                                            "beta": 0.9999, "start_iteration": 0,
                                                                            "load_ema_checkpoint": False},
                    "loss_weight": {"render": 1.0, "eikonal": 0.1, "curvature": 0.0005}, "init": {"type": "none",
                                                                                               "gain": None},
                    "amp_config": {"enabled": False, "init_scale": 65536.0}, "depth_vis_scale": 0.5},
        "model": {"type": "projects.neuralangelo.model", "object": {
            "sdf": {"mlp": {"num_layers": o["num_layers"], "hidden_dim": o["hidden_dim"], "skip": o["skip"],
                            "activ": "softplus", "activ_params": {"beta": o["beta"]}, "geometric_init": True,
                            "weight_norm": True, "out_bias": 0.5, "inside_out": False},
                    "encoding": {"type": "hashgrid", "levels": o["levels"],
                                 "hashgrid": {"min_logres": o["min_logres"], "max_logres": o["max_logres"],
                                              "dict_size": o["dict_size"], "dim": o["dim"], "range": [-2, 2]},
                                 "coarse2fine": {"enabled": o.get("c2f", True),
                                                 "init_active_level": o["init_active_level"],
                                                 "step": o["c2f_step"]}},
                    "gradient": {"mode": "numerical", "taps": o["taps"]}},
            "rgb": {"mlp": {"num_layers": 4, "hidden_dim": 256, "skip": [], "activ": "relu_", "activ_params": {},
                            "weight_norm": True}, "mode": "idr", "encoding_view": {"type": "spherical", "levels": 3}},
            "s_var": {"init_val": 3.0, "anneal_end": 0.1}},
            "background": {"enabled": True, "white": False, "encoding": {"type": "fourier", "levels": 10}},
            "render": {"rand_rays": 512, "num_samples": {"coarse": 64, "fine": 16, "background": 32}},
            "appear_embed": {"enabled": False, "dim": 8}},
        "optim": {"type": "AdamW", "params": {"lr": 0.001, "weight_decay": 0.01},
                  "sched": {"iteration_mode": True, "type": "two_steps_with_warmup",
                            "warm_up_end": o["warm_up_end"], "two_steps": [300000, 400000], "gamma": 10.0}},
        "data": {"type": "projects.neuralangelo.data", "root": o.get("root", "datasets/dtu/scan65"),
                 "num_images": None, "train": {"image_size": [1200, 1600], "batch_size": 2, "subset": None},
                 "readjust": o.get("readjust", {"center": [0.0, 0.0, 0.0], "scale": 1.0})},
    }


def grid_values(cfg: dict) -> int:
    """Parameters of the config's tcnn hash grid (from the independent reference)."""
    grid = cfg["model"]["object"]["sdf"]["encoding"]
    h = grid["hashgrid"]
    growth = math.exp((math.log(2 ** h["max_logres"]) - math.log(2 ** h["min_logres"])) / (grid["levels"] - 1))
    _, count = reference_encoding(np.zeros((1, 3)), np.zeros(10**8), dim=3, levels=grid["levels"], features=h["dim"],
                                  base=2 ** h["min_logres"], scale_step=growth, log2_t=h["dict_size"])
    return count


def sdf_state(cfg: dict, seed: int = 0, grid_scale: float = 0.3, geometric: bool = False) -> dict[str, torch.Tensor]:
    """``NeuralSDF.state_dict()`` of random weights (``geometric``: Neuralangelo's sphere-like
    initialisation of radius 0.5, with small grid weights)."""
    sdf = cfg["model"]["object"]["sdf"]
    mlp, grid = sdf["mlp"], sdf["encoding"]
    g = torch.Generator().manual_seed(seed)
    width = 3 + grid["levels"] * grid["hashgrid"]["dim"]
    dims = [width] + [mlp["hidden_dim"]] * mlp["num_layers"] + [mlp["hidden_dim"]]
    state = {"tcnn_encoding.params": (torch.rand(grid_values(cfg), generator=g) * 2 - 1) * grid_scale}
    for li in range(len(dims) - 1):
        fan_in = dims[li] + (width if li in mlp["skip"] else 0)
        v = torch.randn(dims[li + 1], fan_in, generator=g) / math.sqrt(fan_in)
        if geometric:
            v = torch.randn(dims[li + 1], fan_in, generator=g) * math.sqrt(2 / dims[li + 1])
            if li == 0:
                v[:, 3:] *= 0.01
            if li in mlp["skip"]:
                v[:, -width:] = 0
        state[f"mlp.linears.{li}.weight_g"] = v.norm(dim=1, keepdim=True) * (1 + 0.2 * torch.rand(len(v), 1,
                                                                                                  generator=g))
        state[f"mlp.linears.{li}.weight_v"] = v
        state[f"mlp.linears.{li}.bias"] = torch.zeros(dims[li + 1]) if geometric else 0.1 * torch.randn(
            dims[li + 1], generator=g)
    fan_in = dims[-2] + (width if mlp["num_layers"] in mlp["skip"] else 0)
    if geometric:
        state["mlp.linear_sdf.weight"] = math.sqrt(math.pi / fan_in) + 1e-4 * torch.randn(1, fan_in, generator=g)
        state["mlp.linear_sdf.bias"] = torch.tensor([-0.5])
    else:
        state["mlp.linear_sdf.weight"] = torch.randn(1, fan_in, generator=g) / math.sqrt(fan_in)
        state["mlp.linear_sdf.bias"] = torch.tensor([0.05])
    return state


def write_run(folder: Path, cfg: dict, state: dict[str, torch.Tensor], iteration: int, epoch: int = 3,
              prefix: str = "module.neural_sdf.") -> Path:
    """A log folder as Neuralangelo's trainer writes it; returns the folder."""
    run = folder / "logs" / "dtu" / "scan65"
    run.mkdir(parents=True, exist_ok=True)
    with open(run / "config.yaml", "w") as file:
        yaml.safe_dump(cfg, file, default_flow_style=False, indent=4)
    model = {prefix + k: v.clone() for k, v in state.items()}
    model.update({"module.neural_rgb.mlp.linears.0.weight_g": torch.ones(256, 1),
                  "module.neural_rgb.mlp.linears.0.weight_v": torch.zeros(256, 9 + 16 + 32),
                  "module.background_nerf.mlp_feat.linears.0.weight": torch.zeros(256, 8),
                  "module.s_var": torch.tensor(3.0)})
    params = list(model.values())
    optim = {"state": {i: {"step": torch.tensor(float(iteration)), "exp_avg": torch.zeros_like(p),
                           "exp_avg_sq": torch.zeros_like(p)} for i, p in enumerate(params)},
             "param_groups": [{"lr": 0.001, "betas": (0.9, 0.999), "eps": 1e-08, "weight_decay": 0.01,
                               "amsgrad": False, "foreach": None, "maximize": False, "capturable": False,
                               "differentiable": False, "fused": None, "initial_lr": 0.001,
                               "params": list(range(len(params)))}]}
    sched = {"base_lrs": [0.001], "last_epoch": iteration, "verbose": False, "_step_count": iteration + 1,
             "_get_lr_called_within_step": False, "_last_lr": [0.001], "lr_lambdas": [None]}
    name = f"epoch_{epoch:05}_iteration_{iteration:09}_checkpoint.pt"
    torch.save({"model": model, "optim": optim, "sched": sched, "epoch": epoch, "iteration": iteration}, run / name)
    (run / "latest_checkpoint.txt").write_text(f"{name}\n")
    return run


def softplus(z: np.ndarray, beta: float) -> np.ndarray:
    return np.where(beta * z > 20, z, np.log1p(np.exp(np.minimum(beta * z, 20))) / beta)


def reference_sdf(x: np.ndarray, cfg: dict, state: dict[str, torch.Tensor], iteration: int) -> np.ndarray:
    """``NeuralSDF.sdf(x)`` in float64, from Neuralangelo's definitions, at model-frame points."""
    sdf = cfg["model"]["object"]["sdf"]
    mlp, enc = sdf["mlp"], sdf["encoding"]
    h, levels = enc["hashgrid"], enc["levels"]
    growth = math.exp((math.log(2 ** h["max_logres"]) - math.log(2 ** h["min_logres"])) / (levels - 1))
    low, high = h["range"]
    params = state["tcnn_encoding.params"].double().numpy()
    features, _ = reference_encoding((x - low) / (high - low), params, dim=3, levels=levels, features=h["dim"],
                                     base=2 ** h["min_logres"], scale_step=growth, log2_t=h["dict_size"])
    c2f = enc["coarse2fine"]
    if c2f["enabled"]:  # set_active_levels
        warm = cfg["optim"]["sched"]["warm_up_end"]
        anneal = min(levels, max((iteration - warm) // c2f["step"], 1))
        active = max(c2f["init_active_level"], anneal)
        features[:, active * h["dim"]:] = 0
    inputs = np.concatenate([x, features], axis=1)
    feat = inputs
    for li in range(mlp["num_layers"] + 1):
        if li in mlp["skip"]:
            feat = np.concatenate([feat, inputs], axis=1)
        if li == mlp["num_layers"]:  # linear_sdf reads what the last (feature) layer reads
            w, b = state["mlp.linear_sdf.weight"].double().numpy(), state["mlp.linear_sdf.bias"].double().numpy()
            return (feat @ w.T + b)[:, 0]
        v = state[f"mlp.linears.{li}.weight_v"].double().numpy()
        w = state[f"mlp.linears.{li}.weight_g"].double().numpy() * v / np.linalg.norm(v, axis=1, keepdims=True)
        feat = softplus(feat @ w.T + state[f"mlp.linears.{li}.bias"].double().numpy(), mlp["activ_params"]["beta"])
    raise AssertionError


def points(n: int = 3000, seed: int = 1) -> np.ndarray:
    g = np.random.default_rng(seed)
    return np.concatenate([g.uniform(-1, 1, (n, 3)), g.uniform(-1.9, 1.9, (n // 3, 3))])


@pytest.mark.parametrize("iteration, settings", [
    (450, {}),                                    # mid-training: 2 of 6 levels active (init level 2)
    (650, {"skip": [], "taps": 6}),              # 4 of 6 active
    (90, {"num_layers": 1, "skip": [1]}),        # before warm-up; skip into the SDF head's input
    (5000, {"c2f": False, "beta": 20}),          # no coarse to fine
])
def test_the_log_folder_gives_neuralangelos_sdf(tmp_path, iteration, settings):
    cfg = neuralangelo_config(**settings)
    state = sdf_state(cfg)
    run = write_run(tmp_path, cfg, state, iteration)
    x = points()
    theirs = reference_sdf(x, cfg, state, iteration)
    for source in (run, run / "config.yaml", run / f"epoch_00003_iteration_{iteration:09}_checkpoint.pt"):
        ckpt = load_source(source)
        with torch.no_grad():
            ours = ckpt.normalized_field()(torch.from_numpy(x).float()).double().numpy()
        spread = float(theirs.max() - theirs.min())
        assert float(np.abs(ours - theirs).max()) <= 1e-4 * spread, (settings, np.abs(ours - theirs).max(), spread)
        assert ckpt.source["format"] == "neuralangelo" and ckpt.source["iteration"] == iteration
    c2f = settings.get("c2f", True)
    anneal = min(6, max((iteration - 200) // 100, 1))
    active = max(2, anneal) if c2f else 6
    assert ckpt.config.active_levels == active
    if active < 6:  # the mask matters: without it the values differ
        full = reference_sdf(x, neuralangelo_config(**settings, c2f=False), state, iteration)
        assert float(np.abs(full - theirs).max()) > 1e-2 * spread
    native = ckpt.source["native_gradient"]
    assert native["taps"] == settings.get("taps", 4)
    growth = np.exp((np.log(64.0) - np.log(8.0)) / 5)  # as NeuralSDF.build_encoding computes it, in numpy
    resolution = int(np.floor(8 * growth ** ((anneal if c2f else 6) - 1))) + 1  # set_normal_epsilon
    assert native["epsilon"] == pytest.approx(1 / resolution)
    cell = 4 / (8 * (8 ** (1 / 5)) ** (active - 1) - 1)  # range 4 over tcnn's scale of the last active level
    assert ckpt.field.finest_cell() == pytest.approx(cell, rel=1e-6)


def test_step_picks_a_checkpoint_ema_prefix_and_the_data_frame(tmp_path):
    cfg = neuralangelo_config(ema=True, root=str(tmp_path / "data"), readjust={"center": [0.1, 0.0, -0.2],
                                                                             "scale": 1.5})
    early, late = sdf_state(cfg, seed=1), sdf_state(cfg, seed=2)
    write_run(tmp_path, cfg, early, 300, epoch=1, prefix="module.module.neural_sdf.")
    run = write_run(tmp_path, cfg, late, 700, epoch=2, prefix="module.module.neural_sdf.")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "transforms.json").write_text(json.dumps({"sphere_center": [1.0, 2.0, 3.0],
                                                                   "sphere_radius": 2.0, "frames": []}))
    x = points(1000)
    center, radius = np.array([1.1, 2.0, 2.8]), 2.0 * 1.5  # dataloader: (x - c - readjust.center) / (r readjust.scale)
    for step, state, iteration in ((None, late, 700), (300, early, 300)):
        ckpt = load_source(run, options=SourceOptions(step=step))
        with torch.no_grad():
            ours = ckpt.normalized_field()(torch.from_numpy(x * radius + center).float()).double().numpy()
        theirs = reference_sdf(x, cfg, state, iteration) * radius  # distances in the data's units
        assert float(np.abs(ours - theirs).max()) <= 1e-4 * float(np.ptp(theirs))
        assert "data's frame" in ckpt.source["frame"]
    ckpt = load_source(run, options=SourceOptions(frame=(1.0, 0.0, 0.0, 0.0)))  # --frame: the model frame
    assert ckpt.center == [0.0, 0.0, 0.0] and "--frame" in ckpt.source["frame"]
    with pytest.raises(Exception, match="no checkpoint of that iteration"):
        load_source(run, options=SourceOptions(step=500))


def test_cli_normals_native_mesh_and_import(tmp_path, capsys):
    import h5py
    import trimesh

    from hnf_cli.fields.checkpoint import load_checkpoint

    cfg = neuralangelo_config(levels=6, dict_size=14, num_layers=1, hidden_dim=64, skip=[])
    state = sdf_state(cfg, grid_scale=0.05, geometric=True)
    run = write_run(tmp_path, cfg, state, 480)
    code, _, err = run_cli(["normals", run, "--n", "64", "-o", tmp_path / "n.h5", "-q", "--no-compile"], capsys)
    assert code == 0, err
    pts = np.random.default_rng(0).normal(size=(200, 3))
    pts = 0.5 * pts / np.linalg.norm(pts, axis=1, keepdims=True)
    np.save(tmp_path / "p.npy", pts)
    normals = {}
    for method in ("native", "ad", "polyfit"):
        out = tmp_path / f"{method}.h5"
        code, _, err = run_cli(["normals", run, "--points", tmp_path / "p.npy", "-m", method, "-o", out, "-q",
                                "--no-compile", "--iteration", "480"], capsys)
        assert code == 0, err
        with h5py.File(out) as f:
            normals[method] = f["normals"][:]
    report = json.loads((tmp_path / "native.report.json").read_text())
    assert report["native_gradient"]["framework"] == "Neuralangelo" and report["native_gradient"]["taps"] == 4
    # the native 4-tap difference of the sphere-like field points the same way as autodiff's normals
    cos = (normals["native"] * normals["ad"]).sum(1)
    assert float(np.median(cos)) > 0.99
    code, _, err = run_cli(["mesh", run, "-o", tmp_path / "m.ply", "--resolution", "32", "-q", "--no-compile"],
                           capsys)
    assert code == 0, err
    mesh = trimesh.load(tmp_path / "m.ply", process=False)
    assert mesh.is_watertight and len(mesh.faces) > 100
    header = (tmp_path / "m.ply").read_bytes()[:1024].split(b"end_header")[0]
    assert b"property float nx" in header and b"property float nz" in header  # the field's normals per vertex
    code, _, err = run_cli(["evaluate", run, "--mesh", tmp_path / "m.ply", "--methods", "polyfit,native",
                            "--curvature-methods", "", "--no-surface", "--eval-points", "300", "-o",
                            tmp_path / "e.json", "-q", "--no-compile"], capsys)
    assert code == 0, err
    rows = {r["method"]: r for r in json.loads((tmp_path / "e.json").read_text())["rows"]}
    assert rows["native"]["native_gradient"]["epsilon"] == report["native_gradient"]["epsilon"]
    assert rows["polyfit"]["ang_deg"] < 90 and rows["native"]["ang_deg"] < 90
    code, _, err = run_cli(["import", run, "-o", tmp_path / "na.ckpt"], capsys)
    assert code == 0, err
    back, direct = load_checkpoint(tmp_path / "na.ckpt"), load_source(run)
    x = torch.from_numpy(points(500)).float()
    with torch.no_grad():
        assert torch.equal(back.normalized_field()(x), direct.normalized_field()(x))
    assert back.config.layout == "neuralangelo" and back.config.active_levels == direct.config.active_levels


def test_native_needs_a_field_with_its_own_gradient(tmp_path, capsys):
    from hnf_cli.fields.checkpoint import Checkpoint, save_checkpoint
    from hnf_cli.fields.field import HybridField
    from hnf_cli.length_scales import NativeGradient
    from hnf_cli.operators import gradient
    from hnf_cli.operators.native import native_difference_gradient
    from tests.conftest import small_config

    save_checkpoint(Checkpoint(field=HybridField(small_config("ngp")), center=[0.0] * 3, scale=1.0,
                               source={"kind": "test"}), tmp_path / "hnf.ckpt")
    np.save(tmp_path / "p.npy", np.zeros((4, 3)))
    code, _, err = run_cli(["normals", tmp_path / "hnf.ckpt", "--points", tmp_path / "p.npy", "-m", "native", "-o",
                            tmp_path / "o.h5", "-q"], capsys)
    assert_one_line_error(code, err, 2, "native")
    assert not (tmp_path / "o.h5").exists()
    with pytest.raises(Exception, match="has none"):
        gradient(lambda x: x.norm(dim=-1), torch.rand(4, 3), "native")
    # both stencils are exact on a linear function, with their taps at distance eps from the point
    plane = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64)
    seen = []
    def field(x):
        seen.append(x)
        return x.double() @ plane
    q = torch.rand(5, 3)
    for taps in (4, 6):
        seen.clear()
        g = native_difference_gradient(field, q, NativeGradient("test", taps, 1e-2, "test"))
        assert torch.allclose(g.double(), plane.expand(5, 3), atol=1e-4)
        offsets = seen[0].reshape(5, taps, 3).double() - q.double().unsqueeze(1)
        assert torch.allclose(offsets.norm(dim=-1), torch.full((5, taps), 1e-2, dtype=torch.float64), atol=1e-6)


class Payload:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def _crafted(tmp_path: Path) -> list[tuple[Path, str]]:
    cfg = neuralangelo_config()
    state = sdf_state(cfg)
    cases = []

    def case(name: str, needle: str, edit=None, cfg_text: str | None = None, config=None) -> None:
        run = write_run(tmp_path / name, config or cfg, state, 450)
        ckpt = run / "epoch_00003_iteration_000000450_checkpoint.pt"
        if edit is not None:
            data = torch.load(ckpt, weights_only=False)
            edit(data)
            torch.save(data, ckpt)
        if cfg_text is not None:
            (run / "config.yaml").write_text(cfg_text)
        cases.append((run, needle))

    case("pickle", "safely", edit=lambda d: d.update(extra=Payload()))
    case("nan", "NaN", edit=lambda d: d["model"]["module.neural_sdf.mlp.linear_sdf.weight"].fill_(float("nan")))
    case("missing", "do not match", edit=lambda d: d["model"].pop("module.neural_sdf.mlp.linear_sdf.bias"))
    case("shape", "do not match", config=neuralangelo_config(hidden_dim=16))
    case("huge", "budget", config=neuralangelo_config(levels=32, dim=8, dict_size=30, min_logres=10, max_logres=16))
    case("bomb", "", cfg_text="a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, "
        f"*{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}, *{chr(97 + i)}]\n" for i in range(9)))
    case("deep", "", cfg_text="model: " + "[" * 5000 + "]" * 5000 + "\n")
    case("tagged", "", cfg_text="!!python/object/apply:os.system ['touch pwned']\n")
    run = write_run(tmp_path / "fifo", cfg, state, 450)
    ckpt = run / "epoch_00003_iteration_000000450_checkpoint.pt"
    ckpt.unlink()
    os.mkfifo(ckpt)
    cases.append((run, "FIFO"))
    run = write_run(tmp_path / "truncated", cfg, state, 450)
    ckpt = run / "epoch_00003_iteration_000000450_checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:5000])
    cases.append((run, ""))
    return cases


def test_crafted_folders_are_refused_in_a_child_process(tmp_path, capsys):
    from tests.test_crafted_files import assert_refused, run_limited

    out = tmp_path / "o.h5"
    for run, needle in _crafted(tmp_path):
        if run.parts[-4] in DAMAGED:  # damaged, not hostile: in process (faster)
            code, _, err = run_cli(["normals", run, "--n", "8", "-o", out, "-q"], capsys)
            assert_one_line_error(code, err, 1, needle)
        else:
            result = run_limited(["normals", str(run), "--n", "8", "-o", str(out), "-q"], cwd=tmp_path)
            assert_refused(result, *([needle] if needle else []))
        assert not out.exists() and not (tmp_path / "pwned").exists(), run
    code, _, err = run_cli(["import", tmp_path / "nan" / "logs" / "dtu" / "scan65", "-o", tmp_path / "o.ckpt"],
                           capsys)
    assert_one_line_error(code, err, 1, "NaN")
    assert not (tmp_path / "o.ckpt").exists()


DAMAGED = ("nan", "missing", "shape", "truncated")


def test_an_unrecognised_folder_names_the_layouts(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.yaml").write_text("model: {}\n")
    code, _, err = run_cli(["normals", tmp_path / "run", "--n", "8", "-o", tmp_path / "o.h5"], capsys)
    assert_one_line_error(code, err, 1, "does not recognise", "Neuralangelo (config.yaml")


def _frame_case(tmp_path: Path, name: str, transforms: dict, **overrides) -> Path:
    """A valid run whose config's ``data.root`` holds ``transforms``."""
    cfg = neuralangelo_config(root=str(tmp_path / name / "data"), **overrides)
    run = write_run(tmp_path / name, cfg, sdf_state(cfg), 450)
    (tmp_path / name / "data").mkdir()
    (tmp_path / name / "data" / "transforms.json").write_text(json.dumps({"frames": [], **transforms}))
    return run


def test_bad_frames_ranges_weights_and_names_are_refused_with_one_line(tmp_path, capsys):
    ok = {"sphere_center": [0.0, 0.0, 0.0], "sphere_radius": 1.0}
    cases = [(_frame_case(tmp_path, "r-huge", {**ok, "sphere_radius": 1e308}), "sphere_radius * data.readjust.scale"),
             (_frame_case(tmp_path, "r-tiny", {**ok, "sphere_radius": 1e-12}), "sphere_radius * data.readjust.scale"),
             (_frame_case(tmp_path, "scale-huge", ok, readjust={"center": [0.0] * 3, "scale": 1e300}),
              "sphere_radius * data.readjust.scale"),
             (_frame_case(tmp_path, "c-huge", {**ok, "sphere_center": [1e308, 0.0, 0.0]}), "sphere_center")]
    cfg = neuralangelo_config()
    wide = copy.deepcopy(cfg)
    wide["model"]["object"]["sdf"]["encoding"]["hashgrid"]["range"] = [-1e308, 1e308]
    cases.append((write_run(tmp_path / "range-wide", wide, sdf_state(cfg), 450), "range"))
    flipped = copy.deepcopy(cfg)
    flipped["model"]["object"]["sdf"]["encoding"]["hashgrid"]["range"] = [2, -2]
    cases.append((write_run(tmp_path / "range-flipped", flipped, sdf_state(cfg), 450), "low < high"))
    zero_row = sdf_state(cfg)
    zero_row["mlp.linears.1.weight_v"][3] = 0.0  # g v / |v| = 0 / 0 on that row
    cases.append((write_run(tmp_path / "zero-row", cfg, zero_row, 450), "mlp.linears.1"))
    # a checkpoint name with Arabic-Indic digits is not one of Neuralangelo's names
    run = write_run(tmp_path / "digits", cfg, sdf_state(cfg), 450)
    arabic = "epoch_00003_iteration_\u0664\u0665\u0660_checkpoint.pt"
    (run / "epoch_00003_iteration_000000450_checkpoint.pt").rename(run / arabic)
    (run / "latest_checkpoint.txt").write_text(arabic + "\n")
    cases.append((run, "not a checkpoint of this folder"))
    # config.yaml a FIFO: recognised by its name, then named by the reader (never opened)
    run = write_run(tmp_path / "fifo-config", cfg, sdf_state(cfg), 450)
    (run / "config.yaml").unlink()
    os.mkfifo(run / "config.yaml")
    cases.append((run, "FIFO"))
    for run, needle in cases:
        code, _, err = run_cli(["normals", run, "--n", "8", "-o", tmp_path / "o.h5", "-q", "--no-compile"], capsys)
        assert_one_line_error(code, err, 1, needle)
        assert not (tmp_path / "o.h5").exists(), run


def test_sparse_meta_and_float8_weights_are_refused_with_one_line(tmp_path, capsys):
    cfg = neuralangelo_config()
    for name, change, needle in (("sparse", lambda t: t.to_sparse(), "sparse_coo tensor"),
                                 ("meta", lambda t: t.to("meta"), "meta tensor"),
                                 ("float8", lambda t: t.to(torch.float8_e4m3fn), "float8_e4m3fn")):
        state = sdf_state(cfg)
        state["tcnn_encoding.params"] = change(state["tcnn_encoding.params"])
        run = write_run(tmp_path / name, cfg, state, 450)
        code, _, err = run_cli(["normals", run, "--n", "8", "-o", tmp_path / "o.h5", "-q", "--no-compile"], capsys)
        assert_one_line_error(code, err, 1, "tcnn_encoding.params", needle)
        assert not (tmp_path / "o.h5").exists(), name
