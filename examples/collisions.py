"""Head-on elastic collisions of two neural-SDF spheres (paper section 5.2).

    .venv/bin/python examples/collisions.py [--out runs/collisions] [--trials 262144] [--quick]

Trains a 3D hash-grid field on the exact SDF of a sphere (radius 0.5) with the library's
training loop, then simulates many random head-on collisions of two copies of it: the
impulse direction is the contact normal from autodiff or from the polynomial fit (and,
as a check, from the exact sphere). Writes ``collisions.png`` (a few trajectories and
the distribution of rebound errors) and ``metrics.json`` into ``--out``. The core is
:mod:`hnf_cli.applications.collisions`.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

from hnf_cli.applications import collisions as col
from hnf_cli.geometry.shapes import Sphere
from hnf_cli.operators import gradient

PAPER = {"trials": 10**6, "ad_mean_angle_deg": 11.51, "polyfit_mean_angle_deg": 0.85,
         "field": "dense grid, 4 levels, resolutions 16..128", "polyfit": {"sigma": 0.03, "k": 64}}


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/collisions"), help="output folder (default runs/collisions)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training, the trials and the fits")
    p.add_argument("--quick", action="store_true", help="tiny field and 2048 trials (a smoke run of seconds)")
    p.add_argument("--trials", type=int, default=2**18, help="random collisions (default 2^18; the paper: 10^6)")
    p.add_argument("--arch", default="ngp", choices=["ngp", "dense", "triplane"], help="field architecture")
    p.add_argument("--steps", type=int, default=400, help="training steps (default 400)")
    p.add_argument("--batch", type=int, default=2**14, help="training points per step")
    p.add_argument("--pool-size", type=int, default=2**20, help="training pool of SDF samples")
    p.add_argument("--k", type=int, default=64, help="samples per polynomial fit (the paper: 64)")
    p.add_argument("--sigma", type=float, default=None,
                   help="polynomial-fit width; default: the best of --sigmas on the exact sphere normals")
    p.add_argument("--sigmas", default="0.003,0.005,0.01,0.02,0.03", help="candidate widths for the choice of sigma")
    p.add_argument("--plot-trials", type=int, default=4, help="trajectories drawn")
    return p.parse_args()


def plot(path: Path, trials: col.CollisionTrials, results: dict[str, col.CollisionResult], ra: torch.Tensor,
         rb: torch.Tensor, count: int, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    colors = {"ad": "tab:red", "polyfit": "tab:blue"}
    labels = {"ad": "autodiff normal", "polyfit": "polynomial-fit normal"}
    fig = plt.figure(figsize=(3.2 * count, 6.6), constrained_layout=True)
    grid = fig.add_gridspec(2, count)
    sub = slice(0, count)
    for i in range(count):
        ax = fig.add_subplot(grid[0, i])
        t = trials.subset(sub)
        for name, res in [("exact", results["exact"]), ("ad", results["ad"]), ("polyfit", results["polyfit"])]:
            paths = col.trajectories(t, res.v_a[sub], res.v_b[sub], ra[sub], rb[sub], duration=1.2)
            if name == "exact":
                for key in ("before_a", "before_b"):
                    xy = paths[key][i, :, :2].numpy()
                    ax.annotate("", xy=xy[-1], xytext=xy[0], arrowprops={"arrowstyle": "->", "color": "k"})
                style = {"color": "0.6", "lw": 5, "alpha": 0.45, "solid_capstyle": "round",
                         "label": "correct rebound (retraces the approach)", "zorder": 0}
            else:
                style = {"color": colors[name], "lw": 1.6,
                         "label": f"{labels[name]} ({res.angles[i].mean():.1f} deg)"}
            for key in ("after_a", "after_b"):
                xy = paths[key][i, :, :2].numpy()
                ax.plot(xy[:, 0], xy[:, 1], **style)
                style = {k: v for k, v in style.items() if k != "label"}
        d = trials.direction[i, :2].numpy()
        for c, r in ((-float(ra[i]) * d, float(ra[i])), (float(rb[i]) * d, float(rb[i]))):
            ax.add_patch(plt.Circle(c, r, fill=False, color="k", lw=0.8))
        ax.set_aspect("equal")
        lim = 2.1
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_title(f"trial {i}", fontsize=9)
        ax.legend(fontsize=6.5, loc="lower left")
        ax.tick_params(labelsize=7)
    ax = fig.add_subplot(grid[1, : max(1, count // 2)])
    bins = np.logspace(-2, 2.3, 60)
    for name in ("ad", "polyfit"):
        a = results[name].angles.reshape(-1).numpy()
        ax.hist(np.clip(a, bins[0], bins[-1]), bins=bins, histtype="stepfilled", alpha=0.5, color=colors[name],
                label=f"{labels[name]}: mean {a.mean():.2f} deg")
    ax.set_xscale("log")
    ax.set_xlabel("rebound direction error (deg)")
    ax.set_ylabel("bodies")
    ax.set_title(f"{summary['trials']} random collisions, both bodies", fontsize=9)
    ax.legend(fontsize=8)
    ax = fig.add_subplot(grid[1, max(1, count // 2):])
    names = ["AD (ours)", "polyfit (ours)", "AD (paper)", "polyfit (paper)"]
    values = [summary["ad"]["mean_angle_deg"], summary["polyfit"]["mean_angle_deg"], PAPER["ad_mean_angle_deg"],
              PAPER["polyfit_mean_angle_deg"]]
    bars = ax.bar(names, values, color=[colors["ad"], colors["polyfit"], "mistyrose", "lightsteelblue"],
                  edgecolor="k")
    for b, v in zip(bars, values):
        ax.text(b.get_x() + b.get_width() / 2, v, f"{v:.2f}", ha="center", va="bottom", fontsize=8)
    ax.set_ylabel("mean rebound error (deg)")
    ax.set_title(f"field: {summary['field']}; polyfit sigma={summary['sigma']:g}, k={summary['k']}", fontsize=9)
    ax.tick_params(labelsize=8)
    fig.suptitle("Elastic head-on collisions of two neural-SDF spheres (trajectories in the plane of motion)",
                 fontsize=11)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    args = parse_args()
    if args.quick:
        args.trials, args.steps, args.batch, args.pool_size = 2048, 150, 2048, 2**14
    overrides = {"levels": 4, "log2_table_size": 12, "min_res": 8, "max_res": 32, "hidden": 32} if args.quick else {}
    if args.arch == "dense" and not args.quick:
        overrides = {"max_res": 128}  # the paper's collision field: 4 levels, 16..128
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    start = time.perf_counter()

    print(f"training a {args.arch} field on the sphere: {args.steps} steps of {args.batch} points ...", flush=True)
    field, training = col.train_sphere_field(args.arch, steps=args.steps, batch=args.batch,
                                             pool_size=args.pool_size, seed=args.seed, **overrides)
    print(f"  {training['seconds']:.1f} s, held-out SDF error {training['sdf_mae_holdout']:.2e}", flush=True)

    def polyfit(sigma: float):
        return lambda p: gradient(field, p, "polyfit", sigma=sigma, k=args.k, seed=args.seed)

    ad = lambda p: gradient(field, p, "ad")  # noqa: E731
    sphere = Sphere(0.5)
    choice: dict[str, float] = {}
    if args.sigma is None:
        for s in (float(v) for v in args.sigmas.split(",")):
            choice[f"{s:g}"] = col.sphere_normal_error(polyfit(s), seed=args.seed + 1)
        sigma = float(min(choice, key=choice.get))
        print(f"  surface normal error by sigma (deg): {json.dumps({k: round(v, 3) for k, v in choice.items()})}"
              f" -> sigma = {sigma:g}", flush=True)
    else:
        sigma = args.sigma
    surface_ad = col.sphere_normal_error(ad, seed=args.seed + 1)

    trials = col.random_trials(args.trials, seed=args.seed)
    t0 = time.perf_counter()
    ra = col.contact_distance(field, col.to_local(trials.rot_a, trials.direction))
    rb = col.contact_distance(field, col.to_local(trials.rot_b, -trials.direction))
    contact_seconds = time.perf_counter() - t0
    print(f"{args.trials} trials: contact radius {float(ra.mean()):.4f} +- {float(ra.std()):.4f} "
          f"({contact_seconds:.1f} s)", flush=True)
    results = {}
    for name, fn in [("exact", lambda p: sphere.normals(p.double())), ("ad", ad), ("polyfit", polyfit(sigma))]:
        results[name] = col.simulate_collisions(fn, trials, ra, rb)
        s = results[name].summary()
        print(f"  {name:8s} mean rebound error {s['mean_angle_deg']:.3f} deg (median {s['median_angle_deg']:.3f}, "
              f"normal error {s['mean_normal_error_deg']:.3f} deg, {s['normal_seconds']:.1f} s)", flush=True)

    summary = {
        "trials": args.trials,
        "bodies_per_trial": 2,
        "field": f"{args.arch} {field.config.resolutions()[0]}..{field.config.resolutions()[-1]}, "
                 f"{field.config.levels} levels",
        "field_config": field.config.to_dict(),
        "training": {k: training[k] for k in ("seconds", "steps_per_second", "final_loss", "sdf_mae_holdout")},
        "training_settings": {"steps": args.steps, "batch": args.batch, "pool_size": args.pool_size},
        "sigma": sigma,
        "k": args.k,
        "sigma_choice_surface_error_deg": choice,
        "surface_normal_error_deg": {"ad": surface_ad, "polyfit": col.sphere_normal_error(polyfit(sigma),
                                                                                          seed=args.seed + 1)},
        "contact_radius": {"mean": float(ra.mean()), "std": float(ra.std()), "seconds": contact_seconds},
        **{name: r.summary() for name, r in results.items()},
        "paper": PAPER,
        "seed": args.seed,
        "quick": args.quick,
    }
    plot(args.out / "collisions.png", trials, results, ra, rb, min(args.plot_trials, args.trials), summary)
    summary["seconds"] = time.perf_counter() - start
    (args.out / "metrics.json").write_text(json.dumps(summary, indent=2, allow_nan=True) + "\n")
    print(f"mean rebound error: AD {summary['ad']['mean_angle_deg']:.2f} deg, polyfit "
          f"{summary['polyfit']['mean_angle_deg']:.2f} deg (paper: {PAPER['ad_mean_angle_deg']} vs "
          f"{PAPER['polyfit_mean_angle_deg']}); {summary['seconds']:.0f} s; wrote {args.out}/collisions.png, "
          f"metrics.json", flush=True)
    assert math.isfinite(summary["polyfit"]["mean_angle_deg"])


if __name__ == "__main__":
    main()
