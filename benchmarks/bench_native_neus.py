"""Normals of a NeuS field through hnf's reader: AD (NeuS's own normals) vs polyfit vs fd (issue 41).

Builds a field of NeuS's ``SDFNetwork`` architecture (hnf's reconstruction,
:class:`~hnf_cli.fields.neus_sdf.NeusSdf`: positional encoding, weight-normed softplus MLP with
a skip layer; IDR's sphere initialisation) and fits it to the analytic torus SDF for
``--steps`` Adam steps on values only (as a NeuS fit sees no exact normals). It is saved as a
run folder exactly as NeuS's ``exp_runner.py`` lays it out (``exp/CASE/wmask/checkpoints/
ckpt_NNNNNN.pth`` with every member of its save dict, ``recording/config.conf``, the data's
``public_data/CASE/cameras_sphere.npz`` with a scale matrix), then read back by ``hnf normals
RUN`` (in-process) at exact surface points mapped to the data frame, and each method's normals
are compared with the exact ones.

NeuS computes its normals by autodiff (``SDFNetwork.gradient``): its "native" normals are the
``ad`` row. Example::

    python benchmarks/bench_native_neus.py --seed 0
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import native_normals  # noqa: E402
from benchmarks.common import environment, write_report  # noqa: E402
from hnf_cli.fields.neus_sdf import NeusSdf, NeusSdfConfig  # noqa: E402
from hnf_cli.geometry.shapes import make_shape  # noqa: E402

CONF = """general {{
    base_exp_dir = ./exp/CASE_NAME/wmask
    recording = [ ./, ./models ]
}}
dataset {{
    data_dir = ./public_data/CASE_NAME/
    render_cameras_name = cameras_sphere.npz
    object_cameras_name = cameras_sphere.npz
}}
model {{
    sdf_network {{
        d_out = {d_out}
        d_in = 3
        d_hidden = {hidden}
        n_layers = {layers}
        skip_in = [{skip}]
        multires = {multires}
        bias = 0.5
        scale = 1.0
        geometric_init = True
        weight_norm = True
    }}
}}
"""
METHODS = ("ad", "polyfit", "fd")
SCALE_MAT_SCALE, SCALE_MAT_CENTER = 2.0, (0.4, -1.0, 3.0)


def sphere_init(network: NeusSdf, config: NeusSdfConfig, generator: torch.Generator) -> None:
    """IDR's geometric initialisation (an SDF close to a sphere of radius 0.5), in weight-norm form."""
    width_in = config.input_width
    shapes = config.layer_shapes()
    with torch.no_grad():
        for layer, (fan_out, fan_in) in enumerate(shapes):
            module = getattr(network, f"lin{layer}")
            if layer == len(shapes) - 1:
                weight = math.sqrt(math.pi) / math.sqrt(fan_in) + 1e-4 * torch.randn(fan_out, fan_in,
                                                                                     generator=generator)
                bias = torch.full((fan_out,), -0.5)
            else:
                weight = torch.randn(fan_out, fan_in, generator=generator) * math.sqrt(2.0 / fan_out)
                if layer == 0:
                    weight[:, 3:] = 0.0
                elif layer in config.skip_in:
                    weight[:, -(width_in - 3):] = 0.0
                bias = torch.zeros(fan_out)
            norms = weight.norm(dim=1, keepdim=True).clamp_min(1e-12)
            module.weight_v.copy_(weight)
            module.weight_g.copy_(norms)
            module.bias.copy_(bias)


def fit(config: NeusSdfConfig, steps: int, seed: int) -> NeusSdf:
    """A NeuS network from IDR's sphere initialisation, fitted to the torus."""
    generator = torch.Generator().manual_seed(seed)
    network = NeusSdf(config)
    sphere_init(network, config, generator)
    settings = native_normals.FitSettings(steps=steps, lr=1e-3, near_points=2048)
    return native_normals.fit_to_shape(network, make_shape("torus"), generator, settings)


def write_run(root: Path, network: NeusSdf, config: NeusSdfConfig, step: int) -> Path:
    """The NeuS run folder of ``network`` under ``root`` (the folder NeuS ran in)."""
    run = root / "exp" / "torus" / "wmask"
    (run / "checkpoints").mkdir(parents=True)
    (run / "recording").mkdir(parents=True)
    (run / "recording" / "config.conf").write_text(CONF.format(
        d_out=config.d_out, hidden=config.d_hidden, layers=config.n_layers, skip=config.skip_in[0],
        multires=config.multires))
    state = {k: v.detach().clone() for k, v in network.state_dict().items()}
    save = {"nerf": {}, "sdf_network_fine": state, "variance_network_fine": {"variance": torch.tensor(0.3)},
            "color_network_fine": {}, "optimizer": {"state": {}, "param_groups": []}, "iter_step": step}
    torch.save(save, run / "checkpoints" / f"ckpt_{step:0>6d}.pth")
    data = root / "public_data" / "torus"
    data.mkdir(parents=True)
    matrix = np.diag([SCALE_MAT_SCALE] * 3 + [1.0])
    matrix[:3, 3] = SCALE_MAT_CENTER
    np.savez(data / "cameras_sphere.npz", scale_mat_0=matrix, world_mat_0=np.eye(4))
    return run


def main() -> None:
    parser = native_normals.arguments(__doc__.splitlines()[0], steps=400, name="native_neus")
    parser.add_argument("--hidden", type=int, default=128, help="d_hidden (NeuS's confs: 256)")
    parser.add_argument("--layers", type=int, default=8, help="n_layers (NeuS's confs: 8)")
    parser.add_argument("--multires", type=int, default=6, help="positional-encoding frequencies (NeuS's: 6)")
    args = native_normals.parse(parser)
    config = NeusSdfConfig(d_out=args.hidden + 1, d_hidden=args.hidden, n_layers=args.layers,
                           skip_in=(args.layers // 2,), multires=args.multires).validated()
    network = fit(config, args.steps, args.seed)
    generator = torch.Generator().manual_seed(args.seed + 1)
    model_points, exact = native_normals.surface_points(make_shape("torus"), args.points, generator)
    # the scale_mat has no rotation: normals are frame-free
    data_points = model_points * SCALE_MAT_SCALE + torch.tensor(SCALE_MAT_CENTER, dtype=torch.float64)
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        run = write_run(root, network, config, args.steps)
        results = native_normals.normal_errors(run, data_points.numpy(), exact, METHODS, root)
    rows = {method: r.summary() for method, r in results.items()}
    rows["native"] = {**rows["ad"], "note": "NeuS's normals are autodiff gradients (SDFNetwork.gradient)"}
    sdf = np.abs(results[METHODS[-1]].sdf) / SCALE_MAT_SCALE
    result = {"benchmark": "native_neus", "seed": args.seed, "steps": args.steps,
              "architecture": config.to_dict(), "points": args.points, "shape": "torus (major 0.55, minor 0.25)",
              "surface_mean_abs_sdf": float(sdf.mean()), "methods": rows, "environment": environment(),
              "command": native_normals.command_line()}
    lines = ["| field | points | AD = NeuS native (mean / median deg) | polyfit | fd |", "|---|---|---|---|---|",
             f"| NeuS SDFNetwork {args.layers}x{args.hidden}, multires {args.multires}, torus, {args.steps} steps "
             f"| {args.points} | " + " | ".join(f"{rows[m]['mean_deg']:.3f} / {rows[m]['median_deg']:.3f}"
                                                for m in METHODS) + " |"]
    write_report(args.out, result, "\n".join(lines))


if __name__ == "__main__":
    main()
