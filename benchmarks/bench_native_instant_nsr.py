"""Normals of an instant-nsr-pl field through hnf's reader: its own finite differences vs AD, polyfit, fd (issue 41).

Builds a field of instant-nsr-pl's ``VolumeSDF`` architecture (hnf's reconstruction,
:class:`~hnf_cli.fields.instant_nsr_sdf.InstantNsrSdf`: tiny-cuda-nn HashGrid with the
progressive band mask, ``include_xyz``, a softplus(beta = 100) MLP from the sphere
initialisation) with ``configs/neuralangelo-dtu-wmask.yaml``'s grid (16 levels x 2, base 32,
per-level scale 1.3195: finest 2048 over the box; ``--log2-table`` rows per level) and fits
it to the analytic torus SDF for ``--steps`` Adam steps on values only (a NeuS fit sees no
exact normals). It is saved as a run folder exactly as instant-nsr-pl's ``launch.py`` lays it
out (``exp/NAME/@TIMESTAMP/config/parsed.yaml`` and ``ckpt/epoch=0-step=S.ckpt``, a Lightning
checkpoint, weight norm as ``weight_g`` / ``weight_v``), then read back by ``hnf normals RUN``
(in-process) at exact surface points, and each method's normals are compared with the exact
ones. ``native`` is instant-nsr-pl's own normal: 6-tap central differences at its
``finite_difference_eps: progressive`` step (2 radius / the current level's resolution).

Example::

    python benchmarks/bench_native_instant_nsr.py --seed 0
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import native_normals  # noqa: E402
from hnf_cli.fields.instant_nsr_sdf import InstantNsrSdf, InstantNsrSdfConfig  # noqa: E402
from hnf_cli.geometry.shapes import make_shape  # noqa: E402

METHODS = ("ad", "polyfit", "fd", "native")
FEATURE_DIM = 13
START_LEVEL, UPDATE_STEPS = 4, 1000


def parsed_yaml(config: InstantNsrSdfConfig, max_steps: int) -> dict:
    """The SDF part of a resolved neuralangelo-dtu-wmask.yaml, as ``OmegaConf.save`` writes it."""
    encoding = {"otype": "ProgressiveBandHashGrid", "n_levels": config.levels,
                "n_features_per_level": config.features_per_level, "log2_hashmap_size": config.log2_hashmap_size,
                "base_resolution": config.base_resolution, "per_level_scale": config.per_level_scale,
                "include_xyz": True, "start_level": START_LEVEL, "start_step": 0, "update_steps": UPDATE_STEPS}
    mlp = {"otype": "VanillaMLP", "activation": "ReLU", "output_activation": "none", "n_neurons": config.hidden,
           "n_hidden_layers": config.hidden_layers, "sphere_init": True, "sphere_init_radius": 0.5,
           "weight_norm": True}
    geometry = {"name": "volume-sdf", "radius": config.radius, "feature_dim": FEATURE_DIM,
                "grad_type": "finite_difference", "finite_difference_eps": "progressive",
                "isosurface": {"method": "mc", "resolution": 512, "chunk": 2097152, "threshold": 0.0},
                "xyz_encoding_config": encoding, "mlp_network_config": mlp}
    return {"name": "neuralangelo-torus", "tag": "", "seed": 42,
            "model": {"name": "neus", "radius": config.radius, "geometry": geometry},
            "trainer": {"max_steps": max_steps}, "trial_name": "@20261222-120000"}


def sphere_init(network: InstantNsrSdf, generator: torch.Generator) -> None:
    """VanillaMLP's sphere initialisation (an SDF near |2u - 1| - 0.5) on the SDF row."""
    with torch.no_grad():
        layers = list(network.layers)
        for i, layer in enumerate(layers):
            fan_out, fan_in = layer.weight.shape
            if i == len(layers) - 1:
                layer.weight.copy_(math.sqrt(math.pi) / math.sqrt(fan_in)
                                   + 1e-4 * torch.randn(fan_out, fan_in, generator=generator))
                layer.bias.fill_(-0.5)
            else:
                weight = torch.randn(fan_out, fan_in, generator=generator) * math.sqrt(2 / fan_out)
                if i == 0:
                    weight[:, 3:] = 0.0
                layer.weight.copy_(weight)
                layer.bias.zero_()
        network.encoding.params.uniform_(-1e-4, 1e-4, generator=generator)


def fit(config: InstantNsrSdfConfig, steps: int, seed: int) -> InstantNsrSdf:
    """An instant-nsr-pl network from its sphere initialisation, fitted to the torus (normalised
    frame: SDF / radius)."""
    generator = torch.Generator().manual_seed(seed)
    network = InstantNsrSdf(config)
    sphere_init(network, generator)
    settings = native_normals.FitSettings(steps=steps, lr=1e-2, betas=(0.9, 0.99), eps=1e-15)
    return native_normals.fit_to_shape(network, make_shape("torus"), generator, settings)


def write_run(root: Path, network: InstantNsrSdf, config: InstantNsrSdfConfig, step: int,
              generator: torch.Generator) -> Path:
    """The run folder of ``network`` (VanillaMLP weights in weight-norm form, the feature rows random)."""
    parsed = parsed_yaml(config, step)
    run = root / "exp" / parsed["name"] / parsed["trial_name"]
    (run / "config").mkdir(parents=True)
    (run / "ckpt").mkdir()
    (run / "config" / "parsed.yaml").write_text(yaml.safe_dump(parsed, sort_keys=False))
    state = {"model.geometry.encoding.encoding.encoding.params": network.encoding.params.detach().half()}
    layers = list(network.layers)
    for i, layer in enumerate(layers):
        weight, bias = layer.weight.detach(), layer.bias.detach()
        if i == len(layers) - 1:  # the colour features: rows the SDF never reads
            extra = torch.randn(FEATURE_DIM - 1, weight.shape[1], generator=generator) * 0.1
            weight, bias = torch.cat([weight, extra]), torch.cat([bias, torch.zeros(FEATURE_DIM - 1)])
        base = f"model.geometry.network.layers.{2 * i}."
        state[base + "weight_g"] = weight.norm(dim=1, keepdim=True)
        state[base + "weight_v"] = weight.clone()
        state[base + "bias"] = bias.clone()
    state["model.variance.variance"] = torch.tensor(0.3)
    data = {"epoch": 0, "global_step": step, "pytorch-lightning_version": "1.9.5", "state_dict": state,
            "loops": {}, "callbacks": {}, "lr_schedulers": [],
            "optimizer_states": [{"state": {}, "param_groups": [{"lr": 0.01, "betas": [0.9, 0.99]}]}]}
    torch.save(data, run / "ckpt" / f"epoch=0-step={step}.ckpt")
    return run


def main() -> None:
    parser = native_normals.arguments(__doc__.splitlines()[0], steps=300, name="native_instant_nsr")
    parser.add_argument("--train-step", type=int, default=20000,
                        help="global_step of the checkpoint (sets the progressive mask: level 4 + step // 1000)")
    parser.add_argument("--log2-table", type=int, default=17, help="log2_hashmap_size (the config's: 19)")
    args = native_normals.parse(parser)
    levels = min(START_LEVEL + args.train_step // UPDATE_STEPS, 16)
    config = InstantNsrSdfConfig(radius=1.0, levels=16, features_per_level=2, log2_hashmap_size=args.log2_table,
                                 base_resolution=32, per_level_scale=1.3195079107728942, active_levels=levels,
                                 include_xyz=True, hidden=64, hidden_layers=1, activation="Softplus100").validated()
    network = fit(config, args.steps, args.seed)
    generator = torch.Generator().manual_seed(args.seed + 1)
    surface, exact = native_normals.surface_points(make_shape("torus"), args.points, generator)
    with tempfile.TemporaryDirectory() as tmp:
        run = write_run(Path(tmp), network, config, args.train_step, generator)
        scene = surface.numpy() * config.radius  # the run's scene frame
        results = native_normals.normal_errors(run, scene, exact, METHODS, Path(tmp), seed=args.seed)
        native, finest_cell = native_normals.native_settings(run)
    caption = (f"instant-nsr-pl VolumeSDF (16 levels x 2, 2^{args.log2_table} rows, {levels} active at step "
               f"{args.train_step}; VanillaMLP 64 x 1, softplus 100), fitted {args.steps} steps to the torus; "
               f"native = 6-tap central differences at eps {native.epsilon:.3g} (normalised frame, {native.rule}); "
               f"finest cell {finest_cell:.3g}")
    meta = {"seed": args.seed, "steps": args.steps, "train_step": args.train_step, "active_levels": levels}
    native_normals.write_results(args.out, meta, results, native, finest_cell, caption)


if __name__ == "__main__":
    main()
