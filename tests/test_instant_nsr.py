"""instant-nsr-pl run folders read directly (issue 41, item 2).

Each test writes a run folder as instant-nsr-pl's ``launch.py --train`` lays it out
(``exp/NAME/@TIMESTAMP/config/parsed.yaml``, the resolved OmegaConf config, and
``ckpt/epoch=E-step=S.ckpt``, a PyTorch Lightning checkpoint whose ``state_dict`` holds the
system's weights under ``model.*`` and whose optimiser and scheduler states pickle OmegaConf
``ListConfig`` objects, as Lightning saves ``AdamW(betas=config.args.betas)``; a stand-in
``omegaconf`` module is registered while saving, so the files name the real globals while
omegaconf itself is not installed). hnf must give the SDF that the independent reference
below computes from instant-nsr-pl's definitions (``models/geometry.py``,
``models/network_utils.py`` at e5fe3f2), in float64:

- ``contract_to_unisphere`` (AABB): u = (x + radius) / (2 radius);
- tiny-cuda-nn's HashGrid of u (:func:`tests.tcnn_reference.reference_encoding`), channels past
  ``current_level * F`` zeroed for a ProgressiveBandHashGrid, ``current_level = min(start_level
  + max(step - start_step, 0) // update_steps, n_levels)``;
- ``include_xyz``: ``[2 u - 1, features]``;
- VanillaMLP: weight-normed ``nn.Linear`` layers (``W = g v / |v|``), Softplus(beta = 100) with
  ``sphere_init`` (else ReLU); or ``tcnn.Network``: bias-free row-major matrices on the input
  padded with ones to 16 (FullyFusedMLP) or 8 (CutlassMLP);
- channel 0 is the SDF.
"""

from __future__ import annotations

import contextlib
import copyreg
import json
import math
import os
import sys
import types
import typing
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from hnf_cli.interop.sources import load_source
from tests.conftest import assert_one_line_error, run_cli
from tests.tcnn_reference import reference_encoding
from tests.test_crafted_files import assert_refused, run_limited

GRID = {"n_levels": 6, "n_features_per_level": 2, "log2_hashmap_size": 12, "base_resolution": 8,
        "per_level_scale": 1.5}
STEP_NAME = "epoch={epoch}-step={step}.ckpt"


# --------------------------------------------------------------------------- omegaconf stand-in

def _stand_in_omegaconf() -> dict[str, types.ModuleType]:
    """Modules named as omegaconf's, whose classes pickle as OmegaConf 2.3's do (NEWOBJ +
    BUILD of ``__dict__``: ``_metadata`` a ContainerMetadata with ``typing.Any`` / ``list``
    types, ``_content`` a list of AnyNodes, ``_parent``)."""
    base, nodes, listconfig = (types.ModuleType(n) for n in ("omegaconf.base", "omegaconf.nodes",
                                                              "omegaconf.listconfig"))

    class ContainerMetadata:
        def __init__(self, **values):
            self.__dict__.update(values)

    class AnyNode:
        def __init__(self, value, parent):
            self._val, self._parent = value, parent
            self._metadata = ContainerMetadata(ref_type=typing.Any, object_type=None, optional=True, key=None,
                                               flags={}, flags_root=False, resolver_cache={})

    class ListConfig:
        def __init__(self, content):
            self._metadata = ContainerMetadata(ref_type=typing.Any, object_type=list, optional=True, key="betas",
                                               flags={}, flags_root=False, key_type=int, element_type=typing.Any)
            self._parent = None
            self._content = [AnyNode(v, self) for v in content]

        def __reduce_ex__(self, protocol):
            return copyreg.__newobj__, (type(self),), dict(self.__dict__)

    for module, cls in ((base, ContainerMetadata), (nodes, AnyNode), (listconfig, ListConfig)):
        cls.__module__, cls.__qualname__ = module.__name__, cls.__name__
        setattr(module, cls.__name__, cls)
    package = types.ModuleType("omegaconf")
    package.__path__ = []  # a package: its submodules import from sys.modules
    package.base, package.nodes, package.listconfig = base, nodes, listconfig
    return {m.__name__: m for m in (package, base, nodes, listconfig)}


@contextlib.contextmanager
def omegaconf_stand_in():
    """The stand-in omegaconf modules registered in ``sys.modules`` for the block."""
    modules = _stand_in_omegaconf()
    saved = {name: sys.modules.get(name) for name in modules}
    sys.modules.update(modules)
    try:
        yield modules
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


def _save_lightning(data: dict, path: Path) -> None:
    with omegaconf_stand_in() as modules:
        list_config = modules["omegaconf.listconfig"].ListConfig
        data["optimizer_states"] = [{"state": {}, "param_groups": [
            {"lr": 0.01, "betas": list_config([0.9, 0.99]), "eps": 1e-15, "weight_decay": 0.01, "amsgrad": False,
             "name": "geometry", "params": [0, 1, 2]}]}]
        data["lr_schedulers"] = [{"_milestones": list_config([5000]), "last_epoch": data["global_step"],
                                  "_schedulers": [{"factor": 1.0}, {"gamma": 0.99}]}]
        torch.save(data, path)


# --------------------------------------------------------------------------- run folders

def grid_param_count(grid: dict) -> int:
    total = 0
    for level in range(grid["n_levels"]):
        scale = 2.0 ** (level * math.log2(grid["per_level_scale"])) * grid["base_resolution"] - 1.0
        size = -(-(math.ceil(scale) + 1) ** 3 // 8) * 8
        total += min(size, 2 ** grid["log2_hashmap_size"])
    return total * grid["n_features_per_level"]


def parsed_config(*, network: str, progressive: bool, radius: float, hidden: int, layers: int,
                  feature_dim: int = 13, fd_eps="progressive", activation: str = "ReLU") -> dict:
    """``parsed.yaml`` as ``OmegaConf.save`` writes a resolved neuralangelo-dtu-wmask.yaml (small sizes)."""
    encoding = {"otype": "ProgressiveBandHashGrid" if progressive else "HashGrid", **GRID, "include_xyz": True}
    if progressive:
        encoding.update(start_level=2, start_step=0, update_steps=100)
    if network == "VanillaMLP":
        mlp = {"otype": "VanillaMLP", "activation": "ReLU", "output_activation": "none", "n_neurons": hidden,
               "n_hidden_layers": layers, "sphere_init": True, "sphere_init_radius": 0.5, "weight_norm": True}
    else:
        mlp = {"otype": network, "activation": activation, "output_activation": "none", "n_neurons": hidden,
               "n_hidden_layers": layers, "sphere_init": True, "sphere_init_radius": 0.5, "weight_norm": True}
    root = "./load/DTU-neus/dtu_scan63"
    return {
        "name": "neuralangelo-dtu-wmask-dtu_scan63", "tag": "", "seed": 42,
        "dataset": {"name": "dtu", "root_dir": root, "cameras_file": "cameras_sphere.npz", "img_downscale": 2,
                    "n_test_traj_steps": 60, "apply_mask": True},
        "model": {"name": "neus", "radius": radius, "num_samples_per_ray": 1024, "train_num_rays": 256,
                  "grid_prune": True, "learned_background": False, "background_color": "white",
                  "variance": {"init_val": 0.3, "modulate": False},
                  "geometry": {"name": "volume-sdf", "radius": radius, "feature_dim": feature_dim,
                               "grad_type": "finite_difference", "finite_difference_eps": fd_eps,
                               "isosurface": {"method": "mc", "resolution": 512, "chunk": 2097152, "threshold": 0.0},
                               "xyz_encoding_config": encoding, "mlp_network_config": mlp},
                  "texture": {"name": "volume-radiance", "input_feature_dim": feature_dim + 3,
                              "dir_encoding_config": {"otype": "SphericalHarmonics", "degree": 4},
                              "mlp_network_config": {"otype": "VanillaMLP", "activation": "ReLU",
                                                     "output_activation": "none", "n_neurons": 64,
                                                     "n_hidden_layers": 2},
                              "color_activation": "sigmoid"}},
        "system": {"name": "neus-system", "optimizer": {"name": "AdamW", "args": {"lr": 0.01, "betas": [0.9, 0.99],
                                                                                   "eps": 1.0e-15}},
                   "constant_steps": 5000,
                   "scheduler": {"name": "SequentialLR", "interval": "step", "milestones": [5000], "schedulers": [
                       {"name": "ConstantLR", "args": {"factor": 1.0, "total_iters": 5000}},
                       {"name": "ExponentialLR", "args": {"gamma": 0.9998487}}]}},
        "checkpoint": {"save_top_k": -1, "every_n_train_steps": 20000},
        "export": {"chunk_size": 2097152, "export_vertex_color": True},
        "trainer": {"max_steps": 20000, "log_every_n_steps": 100, "num_sanity_val_steps": 0,
                    "val_check_interval": 500, "limit_train_batches": 1.0, "limit_val_batches": 2,
                    "enable_progress_bar": True, "precision": 16},
        "cmd_args": {"config": "configs/neuralangelo-dtu-wmask.yaml", "gpu": "0", "resume": None,
                     "resume_weights_only": False, "train": True, "validate": False, "test": False,
                     "predict": False, "exp_dir": "./exp", "runs_dir": "./runs", "verbose": False},
        "trial_name": "@20261222-120000", "exp_dir": "./exp/neuralangelo-dtu-wmask-dtu_scan63",
        "save_dir": "./exp/neuralangelo-dtu-wmask-dtu_scan63/@20261222-120000/save",
        "ckpt_dir": "./exp/neuralangelo-dtu-wmask-dtu_scan63/@20261222-120000/ckpt",
        "code_dir": "./exp/neuralangelo-dtu-wmask-dtu_scan63/@20261222-120000/code",
        "config_dir": "./exp/neuralangelo-dtu-wmask-dtu_scan63/@20261222-120000/config",
    }


def geometry_weights(config: dict, seed: int, *, sphere: bool = False) -> dict[str, torch.Tensor]:
    """``model.geometry.*`` weights for ``config``: random (``sphere``: the geometric init
    that makes the SDF about |2u - 1| - 0.5, tiny grid features)."""
    gen = torch.Generator().manual_seed(seed)
    geo = config["model"]["geometry"]
    enc, mlp = geo["xyz_encoding_config"], geo["mlp_network_config"]
    prefix = "model.geometry.encoding.encoding." + ("encoding." if enc["otype"] == "ProgressiveBandHashGrid" else "")
    n_grid = grid_param_count(enc)
    spread = 1e-3 if sphere else 0.5
    weights = {prefix + "params": ((torch.rand(n_grid, generator=gen) * 2 - 1) * spread).half()}
    width, hidden, layers, out = 3 + enc["n_levels"] * enc["n_features_per_level"], mlp["n_neurons"], \
        mlp["n_hidden_layers"], geo["feature_dim"]
    dims = [width] + [hidden] * layers + [out]
    if mlp["otype"] == "VanillaMLP":
        for i, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(dims) - 2
            w = torch.randn(fan_out, fan_in, generator=gen) * math.sqrt(2 / fan_out)
            b = torch.randn(fan_out, generator=gen) * 0.1
            if sphere:
                b = torch.full((fan_out,), -0.5) if last else torch.zeros(fan_out)
                if last:
                    w = torch.full((fan_out, fan_in), math.sqrt(math.pi) / math.sqrt(fan_in))
                elif i == 0:
                    w[:, 3:] = 0.0
            g = w.norm(dim=1, keepdim=True) * (1 if sphere else (1 + 0.3 * torch.rand(fan_out, 1, generator=gen)))
            base = f"model.geometry.network.layers.{2 * i}."
            weights.update({base + "weight_g": g, base + "weight_v": w, base + "bias": b})
    else:
        align = 16 if mlp["otype"] == "FullyFusedMLP" else 8
        pad_in, pad_out = -(-width // align) * align, -(-out // align) * align
        parts = [torch.randn(hidden, pad_in, generator=gen) * math.sqrt(2 / hidden)]
        parts += [torch.randn(hidden, hidden, generator=gen) * math.sqrt(2 / hidden) for _ in range(layers - 1)]
        parts.append(torch.randn(pad_out, hidden, generator=gen) * math.sqrt(1 / hidden))
        weights["model.geometry.network.params"] = torch.cat([p.reshape(-1) for p in parts]).half()
    return weights


def write_run(folder: Path, config: dict, checkpoints: dict[int, dict[str, torch.Tensor]]) -> Path:
    """``exp/NAME/@TIMESTAMP/`` with parsed.yaml and one Lightning checkpoint per step."""
    run = folder / "exp" / config["name"] / config["trial_name"]
    (run / "config").mkdir(parents=True, exist_ok=True)
    (run / "ckpt").mkdir(exist_ok=True)
    (run / "config" / "parsed.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    (run / "config" / "raw.yaml").write_text("model:\n  radius: ${model.radius}\n")
    for step, geometry in checkpoints.items():
        state = OrderedDict(geometry)
        state["model.variance.variance"] = torch.tensor(0.3)
        state["model.texture.network.layers.0.weight"] = torch.zeros(64, 32)
        state["model.scene_aabb"] = torch.tensor([-1.0, -1, -1, 1, 1, 1])
        ckpt_dir = run / "ckpt"
        data = {"epoch": 0, "global_step": step, "pytorch-lightning_version": "1.9.5", "state_dict": state,
                "loops": {"fit_loop": {"epoch_loop.state_dict": {"_batches_that_stepped": step}}},
                "callbacks": {"ModelCheckpoint{'monitor': None, 'mode': 'min', 'every_n_train_steps': 20000}": {
                    "monitor": None, "best_model_path": "", "dirpath": str(ckpt_dir), "best_k_models": {},
                    "kth_value": torch.tensor(float("inf")), "last_model_path": ""}},
                "native_amp_scaling_state": {"scale": 65536.0, "growth_factor": 2.0, "_growth_tracker": 0}}
        _save_lightning(data, ckpt_dir / STEP_NAME.format(epoch=0, step=step))
    return run


# --------------------------------------------------------------------------- the reference

def reference_sdf(x: np.ndarray, config: dict, weights: dict[str, torch.Tensor], step: int) -> np.ndarray:
    """instant-nsr-pl's ``VolumeSDF.forward_level(x)`` in float64 (module doc), scene units."""
    geo = config["model"]["geometry"]
    enc, mlp = geo["xyz_encoding_config"], geo["mlp_network_config"]
    radius = geo["radius"]
    u = (np.asarray(x, np.float64) + radius) / (2 * radius)
    params = next(v for k, v in weights.items() if k.endswith("params") and ".encoding" in k).double().numpy()
    features, _ = reference_encoding(u, params, dim=3, levels=enc["n_levels"], features=enc["n_features_per_level"],
                                     base=enc["base_resolution"], scale_step=enc["per_level_scale"],
                                     log2_t=enc["log2_hashmap_size"])
    if enc["otype"] == "ProgressiveBandHashGrid":
        level = min(enc["start_level"] + max(step - enc["start_step"], 0) // enc["update_steps"], enc["n_levels"])
        features[:, level * enc["n_features_per_level"]:] = 0.0
    z = np.concatenate([u * 2 - 1, features], axis=1)
    if mlp["otype"] == "VanillaMLP":
        count = mlp["n_hidden_layers"] + 1
        for i in range(count):
            base = f"model.geometry.network.layers.{2 * i}."
            g, v, b = (weights[base + n].double().numpy() for n in ("weight_g", "weight_v", "bias"))
            z = z @ (g * v / np.linalg.norm(v, axis=1, keepdims=True)).T + b
            if i < count - 1:
                z = np.logaddexp(0.0, 100.0 * z) / 100.0  # Softplus(beta=100): sphere_init
        return z[:, 0]
    align = 16 if mlp["otype"] == "FullyFusedMLP" else 8
    hidden, layers = mlp["n_neurons"], mlp["n_hidden_layers"]
    pad_in = -(-z.shape[1] // align) * align
    flat = weights["model.geometry.network.params"].double().numpy()
    z = np.concatenate([z, np.ones((len(z), pad_in - z.shape[1]))], axis=1)  # Identity encoding pads with 1
    start = 0
    for i in range(layers + 1):
        rows, cols = (hidden, pad_in) if i == 0 else (hidden, hidden)
        if i == layers:
            rows = -(-geo["feature_dim"] // align) * align
        w = flat[start:start + rows * cols].reshape(rows, cols)
        start += rows * cols
        z = z @ w.T
        if i < layers:
            z = np.maximum(z, 0.0) if mlp["activation"] == "ReLU" else np.logaddexp(0.0, 10.0 * z) / 10.0
    return z[:, 0]


def _points(radius: float, n: int = 1500, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((n, 3)) * 2 - 1) * radius * 0.999


def _hnf_sdf(source, x: np.ndarray, **options) -> np.ndarray:
    ckpt = load_source(source, **options)
    with torch.no_grad():
        return ckpt.normalized_field()(torch.from_numpy(x).float()).double().numpy()


# --------------------------------------------------------------------------- tests

@pytest.mark.parametrize("parametrized", [False, True])
def test_vanilla_mlp_run_mid_training_gives_the_framework_sdf(tmp_path, parametrized):
    config = parsed_config(network="VanillaMLP", progressive=True, radius=1.5, hidden=32, layers=2)
    weights = geometry_weights(config, seed=1)
    x = _points(1.5)
    theirs = reference_sdf(x, config, weights, 250)
    if parametrized:  # torch.nn.utils.parametrizations.weight_norm's names for g and v
        weights = {k.replace("weight_g", "parametrizations.weight.original0")
                   .replace("weight_v", "parametrizations.weight.original1"): v for k, v in weights.items()}
    run = write_run(tmp_path, config, {250: weights})  # level min(2 + 250 // 100, 6) = 4 of 6
    ours = _hnf_sdf(run, x)
    spread = float(theirs.max() - theirs.min())
    assert float(np.abs(ours - theirs).max()) <= 1e-4 * spread
    unmasked = reference_sdf(x, config, geometry_weights(config, seed=1), 10**6)  # ignoring the mask
    assert float(np.abs(unmasked - theirs).max()) > 0.05 * spread
    ckpt = load_source(run)
    assert ckpt.source["format"] == "instant-nsr-pl" and ckpt.source["step"] == 250
    assert ckpt.source["active_levels"] == 4 and ckpt.scale == pytest.approx(1 / 1.5)
    # the finest active level (tiny-cuda-nn's scale S_3 = 8 * 1.5^3 - 1 over [0, 1]) on [-1, 1]
    assert ckpt.field.finest_cell() == pytest.approx(2 / (8 * 1.5**3 - 1), rel=1e-6)
    native = ckpt.field.native_gradient()
    # 'progressive': eps = 2 radius / (base * scale^(level - 1)), scene units; / radius normalised
    assert native.taps == 6 and native.epsilon == pytest.approx(2 / (8 * 1.5**3), rel=1e-9)


@pytest.mark.parametrize("network,activation", [("FullyFusedMLP", "ReLU"), ("CutlassMLP", "Softplus")])
def test_tcnn_mlp_run_gives_the_framework_sdf(tmp_path, network, activation):
    config = parsed_config(network=network, progressive=False, radius=1.0, hidden=32, layers=2,
                           fd_eps=0.002, activation=activation)
    weights = geometry_weights(config, seed=2)
    run = write_run(tmp_path, config, {20000: weights})
    x = _points(1.0, seed=1)
    theirs = reference_sdf(x, config, weights, 20000)
    ours = _hnf_sdf(run / "config" / "parsed.yaml", x)
    assert float(np.abs(ours - theirs).max()) <= 1e-4 * float(theirs.max() - theirs.min())
    ckpt = load_source(run)
    assert ckpt.source["active_levels"] == 6
    assert ckpt.field.native_gradient().epsilon == pytest.approx(0.002)


def test_step_picks_the_checkpoint_and_its_mask(tmp_path, capsys):
    config = parsed_config(network="VanillaMLP", progressive=True, radius=1.0, hidden=16, layers=1)
    early, late = geometry_weights(config, seed=3), geometry_weights(config, seed=4)
    run = write_run(tmp_path, config, {100: early, 300: late})
    x = _points(1.0, n=400, seed=2)
    for source, step, weights in ((run, None, late), (run, 100, early),
                                  (run / "ckpt" / STEP_NAME.format(epoch=0, step=100), None, early)):
        used = 300 if weights is late else 100
        theirs = reference_sdf(x, config, weights, used)
        ours = _hnf_sdf(source, x, **({"options": _options(step)} if step else {}))
        assert float(np.abs(ours - theirs).max()) <= 1e-4 * float(theirs.max() - theirs.min())
    code, _, err = run_cli(["normals", run, "--step", "7", "-o", tmp_path / "o.h5"], capsys)
    assert_one_line_error(code, err, 2, "--step 7", "100, 300")
    assert not (tmp_path / "o.h5").exists()


def _options(step: int):
    from hnf_cli.interop.sources import SourceOptions

    return SourceOptions(step=step)


def test_normals_mesh_and_import_through_the_cli(tmp_path, capsys):
    import h5py
    import trimesh

    from hnf_cli.fields.checkpoint import load_checkpoint

    config = parsed_config(network="VanillaMLP", progressive=True, radius=2.0, hidden=32, layers=2)
    weights = geometry_weights(config, seed=5, sphere=True)
    run = write_run(tmp_path, config, {250: weights})
    x = _points(2.0, n=256, seed=3)
    np.save(tmp_path / "points.npy", x)
    code, _, err = run_cli(["normals", run, "--points", tmp_path / "points.npy", "-m", "ad", "-o",
                            tmp_path / "n.h5", "-q", "--no-compile"], capsys)
    assert code == 0, err
    theirs = reference_sdf(x, config, weights, 250)
    with h5py.File(tmp_path / "n.h5") as f:
        sdf, normals = f["sdf"][:], f["normals"][:]
    assert float(np.abs(sdf - theirs).max()) <= 1e-4 * float(theirs.max() - theirs.min())
    h = 1e-6  # the reference's central differences (float64) against hnf's autodiff normals
    grad = np.stack([(reference_sdf(x + h * e, config, weights, 250) - reference_sdf(x - h * e, config, weights, 250))
                     / (2 * h) for e in np.eye(3)], axis=1)
    cos = (normals * grad).sum(1) / np.linalg.norm(normals, axis=1) / np.linalg.norm(grad, axis=1)
    assert float(np.median(np.degrees(np.arccos(np.clip(cos, -1, 1))))) < 1e-2

    code, _, err = run_cli(["normals", run, "--points", tmp_path / "points.npy", "-m", "native", "-o",
                            tmp_path / "native.h5", "-q", "--no-compile"], capsys)
    assert code == 0, err
    eps = 2 * 2.0 / (8 * 1.5 ** (4 - 1))  # 'progressive' at level 4, scene units
    taps = np.stack([reference_sdf(x + eps * e, config, weights, 250) - reference_sdf(x - eps * e, config, weights, 250)
                     for e in np.eye(3)], axis=1)  # instant-nsr-pl's 6 taps (none reaches the box's clamp here)
    with h5py.File(tmp_path / "native.h5") as f:
        native = f["normals"][:]
    inside = (np.abs(x) + eps < 2.0).all(axis=1)
    expected = taps / np.linalg.norm(taps, axis=1, keepdims=True)
    assert float(np.abs(native - expected)[inside].max()) < 1e-3

    code, _, err = run_cli(["mesh", run, "-o", tmp_path / "m.ply", "--resolution", "48", "-q", "--no-compile"],
                           capsys)
    assert code == 0, err
    mesh = trimesh.load(tmp_path / "m.ply", process=False)
    assert mesh.is_watertight and len(mesh.faces) > 500
    header = (tmp_path / "m.ply").read_bytes()[:2000].split(b"end_header")[0]
    assert b"property float nx" in header
    on_surface = reference_sdf(np.asarray(mesh.vertices), config, weights, 250)  # in the run's scene frame
    assert float(np.abs(on_surface).max()) < 0.02 * float(theirs.max() - theirs.min()), np.abs(on_surface).max()

    code, out, err = run_cli(["import", run, "-o", tmp_path / "i.ckpt", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["max_abs_difference"] == 0.0
    back = load_checkpoint(tmp_path / "i.ckpt")
    assert back.config.layout == "instant-nsr-pl" and back.config.active_levels == 4
    assert back.field.finest_cell() == load_source(run).field.finest_cell()
    with torch.no_grad():
        again = back.normalized_field()(torch.from_numpy(x).float()).double().numpy()
    assert float(np.abs(again - theirs).max()) <= 1e-4 * float(theirs.max() - theirs.min())


# --------------------------------------------------------------------------- crafted runs

class _Marker:
    def __reduce__(self):
        return os.system, ("touch marker",)


def _crafted(tmp_path: Path, name: str):
    """(run folder, needle) of crafted run ``name``: each edits a valid run."""
    config = parsed_config(network="VanillaMLP", progressive=True, radius=1.0, hidden=16, layers=1)
    weights = geometry_weights(config, seed=6)
    run = write_run(tmp_path / name, config, {250: weights})
    ckpt = run / "ckpt" / STEP_NAME.format(epoch=0, step=250)
    parsed = run / "config" / "parsed.yaml"

    def edit_checkpoint(change):
        with omegaconf_stand_in():
            data = torch.load(ckpt, weights_only=False)  # the test's own file
            change(data)
            torch.save(data, ckpt)

    if name == "pickled-object":
        edit_checkpoint(lambda d: d["callbacks"].update(hook=_Marker()))
        return run, "pickles Python objects"
    if name == "alias-bomb":
        lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
        lines += [f"a{i}: &a{i} [*a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, *a{i - 1}, "
                  f"*a{i - 1}, *a{i - 1}, *a{i - 1}]" for i in range(1, 9)]
        parsed.write_text("\n".join(lines) + "\n")
        return run, "parsed.yaml"
    if name == "deep-config":
        parsed.write_text("model: " + "[" * 5000 + "]" * 5000 + "\n")
        return run, "parsed.yaml"
    if name == "huge-grid":
        config["model"]["geometry"]["xyz_encoding_config"].update(n_levels=32, log2_hashmap_size=30,
                                                                  n_features_per_level=8, per_level_scale=1.5)
        parsed.write_text(yaml.safe_dump(config))
        return run, "over the budget"
    if name == "nan-weights":
        edit_checkpoint(lambda d: d["state_dict"]["model.geometry.network.layers.0.bias"].fill_(float("nan")))
        return run, "NaN"
    if name == "missing-key":
        edit_checkpoint(lambda d: d["state_dict"].pop("model.geometry.network.layers.2.weight_v"))
        return run, "layers.2.weight_v"
    if name == "wrong-shape":
        config["model"]["geometry"]["mlp_network_config"]["n_neurons"] = 24
        parsed.write_text(yaml.safe_dump(config))
        return run, "do not match"
    if name == "fifo-checkpoint":
        ckpt.unlink()
        os.mkfifo(ckpt)  # no writer: opening it would block
        return run, "FIFO"
    if name == "not-an-archive":
        ckpt.write_bytes(b"not a zip" * 100)
        return run, "not a torch zip archive"
    if name == "nerf-run":
        config["model"]["geometry"]["name"] = "volume-density"
        parsed.write_text(yaml.safe_dump(config))
        return run, "NeRF"
    if name == "bad-step":
        edit_checkpoint(lambda d: d.update(global_step=-5))
        return run, "global_step"
    if name == "python-tag":
        parsed.write_text("!!python/object/apply:os.system ['touch marker']\n")
        return run, "model.geometry"
    if name == "many-globals":  # each distinct name would be one more class in torch's allow-list
        names = b"".join(b"ctyping\na%d\n" % i for i in range(64))
        _insert_into_pickle(ckpt, b"X\x03\x00\x00\x00zzz(" + names + b"ts")
        return run, "distinct OmegaConf / typing globals"
    if name in ("fd-eps-tiny", "fd-eps-huge"):
        config["model"]["geometry"]["finite_difference_eps"] = 1e-12 if name == "fd-eps-tiny" else 1e6
        parsed.write_text(yaml.safe_dump(config))
        return run, "finite_difference_eps"
    if name == "fifo-config":
        parsed.unlink()
        os.mkfifo(parsed)  # no writer: recognised by its name, then named by the reader, never opened
        return run, "FIFO"
    raise AssertionError(name)


def _insert_into_pickle(ckpt: Path, entry: bytes) -> None:
    """Add the pickle opcodes ``entry`` (a key, a value, SETITEM) to the top dict of ``ckpt``'s data.pkl."""
    import zipfile

    with zipfile.ZipFile(ckpt) as archive:
        members = [(info.filename, archive.read(info)) for info in archive.infolist()]
    with zipfile.ZipFile(ckpt, "w", zipfile.ZIP_STORED) as archive:
        for member, data in members:
            if member.endswith("data.pkl"):
                assert data[:5] == b"\x80\x02}q\x00", data[:8]  # PROTO 2, EMPTY_DICT, BINPUT 0
                data = data[:5] + entry + data[5:]
            archive.writestr(member, data)


HOSTILE = ("pickled-object", "alias-bomb", "deep-config", "huge-grid", "fifo-checkpoint", "python-tag",
           "many-globals")
"""Files that would run code, block or exhaust memory if read naively: a child process under an
address-space limit must refuse each."""
DAMAGED = ("nan-weights", "missing-key", "wrong-shape", "not-an-archive", "nerf-run", "bad-step", "fd-eps-tiny",
           "fd-eps-huge", "fifo-config")
"""Damaged or mismatched runs: refused in-process (the same one-line error, faster)."""


@pytest.mark.parametrize("name", HOSTILE)
def test_hostile_runs_are_refused_in_a_limited_child(tmp_path, name):
    run, needle = _crafted(tmp_path, name)
    out = tmp_path / name / "out.h5"
    result = run_limited(["normals", str(run), "--n", "8", "-o", str(out), "-q"], cwd=tmp_path / name)
    assert_refused(result, needle)
    assert not out.exists() and not (tmp_path / name / "marker").exists()


def test_damaged_runs_are_refused_with_one_line(tmp_path, capsys):
    for name in DAMAGED:
        run, needle = _crafted(tmp_path, name)
        for command in (["normals", run, "--n", "8", "-o", tmp_path / "o.h5", "-q"],
                        ["import", run, "-o", tmp_path / "o.ckpt"]):
            code, _, err = run_cli(command, capsys)
            assert_one_line_error(code, err, 1, needle)
        assert not (tmp_path / "o.h5").exists() and not (tmp_path / "o.ckpt").exists(), name


def test_a_step_of_non_ascii_digits_is_not_a_step(tmp_path, capsys):
    config = parsed_config(network="VanillaMLP", progressive=True, radius=1.0, hidden=16, layers=1)
    run = write_run(tmp_path, config, {250: geometry_weights(config, seed=6)})
    ckpt = run / "ckpt" / STEP_NAME.format(epoch=0, step=250)
    ckpt.rename(ckpt.with_name("epoch=0-step=\u0662\u0665\u0660.ckpt"))  # Arabic-Indic 250: int() reads it
    code, _, err = run_cli(["normals", run, "--step", "250", "--n", "8", "-o", tmp_path / "o.h5", "-q"], capsys)
    assert_one_line_error(code, err, 2, "no checkpoint of that step")
    assert not (tmp_path / "o.h5").exists()


def test_native_refuses_a_step_below_the_points_resolution_and_a_zero_gradient():
    from hnf_cli.errors import HnfError
    from hnf_cli.length_scales import NativeGradient
    from hnf_cli.operators.native import native_difference_gradient

    x = torch.tensor([[0.5, -0.25, 0.75], [1.0, 0.0, 0.0]])
    sphere = lambda p: p.norm(dim=1) - 0.5  # noqa: E731
    good = native_difference_gradient(sphere, x, NativeGradient("instant-nsr-pl", 6, 1e-3, "test"))
    assert torch.allclose(good, x / x.norm(dim=1, keepdim=True), atol=1e-3)
    with pytest.raises(HnfError, match="below the float32 resolution"):  # 1e-8 < 1.0 * 2^-20
        native_difference_gradient(sphere, x, NativeGradient("instant-nsr-pl", 6, 1e-8, "test"))
    with pytest.raises(HnfError, match="zero at every one of the 2 points"):
        native_difference_gradient(lambda p: torch.zeros(len(p)), x, NativeGradient("Neuralangelo", 4, 1e-2, "test"))
