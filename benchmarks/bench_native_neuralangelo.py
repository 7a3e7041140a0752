"""Normals of a Neuralangelo field through hnf's reader: its own 4-tap differences vs AD, polyfit, fd (issue 41).

Builds a field of Neuralangelo's ``NeuralSDF`` architecture (hnf's reconstruction,
:class:`~hnf_cli.fields.neuralangelo_sdf.NeuralangeloSdf`) with ``configs/base.yaml``'s grid
(16 levels x 8 features, base 2^5, finest 2^11 over the range [-2, 2]; ``--log2-table`` rows
per level instead of 2^22) and MLP (1 hidden layer, softplus beta 100, weight norm;
``--hidden`` wide), starts from Neuralangelo's geometric initialisation (a sphere of radius
``out_bias`` 0.5) and fits it to the analytic torus SDF for ``--steps`` Adam steps on values
only (a volume-rendering fit sees no exact normals), with the coarse-to-fine mask of
``--iteration``. It is saved as a log folder exactly as Neuralangelo's trainer writes it
(``config.yaml``, ``epoch_*_iteration_*_checkpoint.pt`` with the model under ``module.``,
``latest_checkpoint.txt``), read back by ``hnf normals LOGDIR`` (in-process) at exact surface
points, and each method's normals are compared with the exact ones. ``native`` is
Neuralangelo's own normal: its default ``gradient: {mode: numerical, taps: 4}`` at
``normal_eps = 1 / resolution`` of the annealed level.

Example::

    python benchmarks/bench_native_neuralangelo.py --seed 0 --threads 1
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
from hnf_cli.fields.neuralangelo_sdf import NeuralangeloSdf, NeuralangeloSdfConfig, coarse_to_fine  # noqa: E402
from hnf_cli.geometry.shapes import make_shape  # noqa: E402

METHODS = ("ad", "polyfit", "fd", "native")
WARM_UP_END, C2F_STEP, INIT_ACTIVE_LEVEL = 5000, 5000, 4  # base.yaml / dtu.yaml


def config_yaml(config: NeuralangeloSdfConfig) -> dict:
    """The parts of a Neuralangelo ``config.yaml`` (``yaml.safe_dump`` of the merged config) hnf reads, with
    their neighbours."""
    return {
        "logdir": "logs/bench/torus", "max_iter": 500000,
        "trainer": {"type": "projects.neuralangelo.trainer", "ema_config": {"enabled": False, "beta": 0.9999,
                                                                            "load_ema_checkpoint": False}},
        "model": {"type": "projects.neuralangelo.model", "object": {"sdf": {
            "mlp": {"num_layers": config.num_layers, "hidden_dim": config.hidden_dim, "skip": list(config.skip),
                    "activ": "softplus", "activ_params": {"beta": config.softplus_beta}, "geometric_init": True,
                    "weight_norm": True, "out_bias": 0.5, "inside_out": False},
            "encoding": {"type": "hashgrid", "levels": config.levels,
                         "hashgrid": {"min_logres": config.min_logres, "max_logres": config.max_logres,
                                      "dict_size": config.dict_size, "dim": config.features, "range": [-2, 2]},
                         "coarse2fine": {"enabled": True, "init_active_level": INIT_ACTIVE_LEVEL, "step": C2F_STEP}},
            "gradient": {"mode": "numerical", "taps": config.taps}}}},
        "optim": {"type": "AdamW", "params": {"lr": 0.001, "weight_decay": 0.01},
                  "sched": {"iteration_mode": True, "type": "two_steps_with_warmup", "warm_up_end": WARM_UP_END,
                            "two_steps": [300000, 400000], "gamma": 10.0}},
        "data": {"type": "projects.neuralangelo.data", "root": "datasets/bench/torus",
                 "readjust": {"center": [0.0, 0.0, 0.0], "scale": 1.0}},
    }


def geometric_init(network: NeuralangeloSdf, generator: torch.Generator) -> None:
    """Neuralangelo's geometric initialisation (SDF near |x| - 0.5), grid at tcnn's +-1e-4."""
    with torch.no_grad():
        for layer in network.mlp.linears:
            fan_out, fan_in = layer.weight_v.shape
            weight = torch.randn(fan_out, fan_in, generator=generator) * math.sqrt(2 / fan_out)
            weight[:, 3:] = 0.0
            layer.weight_v.copy_(weight)
            layer.weight_g.copy_(weight.norm(dim=1, keepdim=True))
            layer.bias.zero_()
        head = network.mlp.linear_sdf
        fan_in = head.weight.shape[1]
        head.weight.copy_(math.sqrt(math.pi / fan_in) + 1e-4 * torch.randn(1, fan_in, generator=generator))
        head.bias.fill_(-0.5)
        network.tcnn_encoding.params.uniform_(-1e-4, 1e-4, generator=generator)


def fit(config: NeuralangeloSdfConfig, steps: int, seed: int) -> NeuralangeloSdf:
    """A Neuralangelo network from its geometric initialisation, fitted to the torus."""
    generator = torch.Generator().manual_seed(seed)
    network = NeuralangeloSdf(config)
    geometric_init(network, generator)
    settings = native_normals.FitSettings(steps=steps, lr=1e-2, betas=(0.9, 0.99), eps=1e-15)
    return native_normals.fit_to_shape(network, make_shape("torus"), generator, settings)


def write_run(root: Path, network: NeuralangeloSdf, iteration: int, generator: torch.Generator) -> Path:
    """The log folder of ``network`` (the colour-feature layer, colour MLP and optimizer state random)."""
    config = network.config
    run = root / "logs" / "bench" / "torus"
    run.mkdir(parents=True)
    with open(run / "config.yaml", "w") as file:
        yaml.safe_dump(config_yaml(config), file, default_flow_style=False, indent=4)
    model = {f"module.neural_sdf.{k}": v.detach().clone() for k, v in network.state_dict().items()}
    last = f"module.neural_sdf.mlp.linears.{config.num_layers}."  # the feature layer the SDF never reads
    fan_in = config.layer_shapes()[-1][1]
    model.update({last + "weight_g": torch.ones(config.hidden_dim, 1),
                  last + "weight_v": torch.randn(config.hidden_dim, fan_in, generator=generator),
                  last + "bias": torch.zeros(config.hidden_dim), "module.s_var": torch.tensor(1.4),
                  "module.neural_rgb.mlp.linears.0.weight_v": torch.randn(256, 6 + 16 + config.hidden_dim)})
    params = list(model.values())
    optim = {"state": {i: {"step": torch.tensor(float(iteration)), "exp_avg": torch.zeros_like(p),
                           "exp_avg_sq": torch.zeros_like(p)} for i, p in enumerate(params)},
             "param_groups": [{"lr": 0.001, "betas": (0.9, 0.999), "eps": 1e-8, "weight_decay": 0.01,
                               "initial_lr": 0.001, "params": list(range(len(params)))}]}
    sched = {"base_lrs": [0.001], "last_epoch": iteration, "_step_count": iteration + 1, "lr_lambdas": [None]}
    name = f"epoch_{iteration // 500:05}_iteration_{iteration:09}_checkpoint.pt"
    torch.save({"model": model, "optim": optim, "sched": sched, "epoch": iteration // 500, "iteration": iteration},
               run / name)
    (run / "latest_checkpoint.txt").write_text(name + "\n")
    return run


def main() -> None:
    parser = native_normals.arguments(__doc__.splitlines()[0], steps=300, name="native_neuralangelo")
    parser.add_argument("--iteration", type=int, default=500000,
                        help="the checkpoint's iteration (sets the coarse-to-fine mask; default: base.yaml's "
                             "max_iter, all 16 levels active)")
    parser.add_argument("--log2-table", type=int, default=17, help="dict_size (base.yaml's: 22)")
    parser.add_argument("--hidden", type=int, default=64, help="hidden_dim (base.yaml's: 256)")
    args = native_normals.parse(parser)
    active, anneal = coarse_to_fine(args.iteration, WARM_UP_END, C2F_STEP, INIT_ACTIVE_LEVEL, 16)
    config = NeuralangeloSdfConfig(hidden_dim=args.hidden, dict_size=args.log2_table, active_levels=active,
                                   anneal_levels=anneal, iteration=args.iteration).validated()
    network = fit(config, args.steps, args.seed)
    generator = torch.Generator().manual_seed(args.seed + 1)
    surface, exact = native_normals.surface_points(make_shape("torus"), args.points, generator)
    with tempfile.TemporaryDirectory() as tmp:
        run = write_run(Path(tmp), network, args.iteration, generator)
        # the model frame (no transforms.json: the run's data root is absent)
        results = native_normals.normal_errors(run, surface.numpy(), exact, METHODS, Path(tmp), seed=args.seed)
        native, finest_cell = native_normals.native_settings(run)
    caption = (f"Neuralangelo NeuralSDF (16 levels x 8, 2^{args.log2_table} rows, {active} active at iteration "
               f"{args.iteration}; MLP 1 x {args.hidden}, softplus 100), fitted {args.steps} steps to the torus; "
               f"native = Neuralangelo's {native.taps}-tap differences at eps {native.epsilon:.3g} (model frame = "
               f"normalised frame; {native.rule}); finest cell {finest_cell:.3g}")
    meta = {"seed": args.seed, "steps": args.steps, "iteration": args.iteration, "active_levels": active}
    native_normals.write_results(args.out, meta, results, native, finest_cell, caption)


if __name__ == "__main__":
    main()
