"""2D advection of a Gaussian pulse with a hybrid neural field (paper section 5.3, appendix D).

    .venv/bin/python examples/advection.py [--out runs/advection] [--sigmas 0.02,0.08] [--quick]

u_t = -a . grad u, a = (0.25, 0.25), pulse at (-0.6, -0.6) with standard deviation 0.1,
u = 0 on the boundary of [-1, 1]^2, forward Euler with dt = 0.05 for 100 steps. The
solution is a 2D dense-grid field refitted at every step to u - dt a . grad u, with
grad u by autodiff or by the polynomial fit (one run per --sigmas value); references:
the analytic solution, an upwind finite-difference grid solver and, per sigma, the
ideal operator (forward Euler with the exact gradient of the Gaussian-smoothed
solution, in Fourier space). Writes ``advection.png`` (MSE against the analytic
solution over time, and snapshots) and ``metrics.json`` into ``--out``. The core is
:mod:`hnf_cli.applications.advection`.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from hnf_cli.applications import advection as adv
from hnf_cli.fields.field import HybridField


def finite_or_none(obj):
    """``obj`` with every non-finite float replaced by None (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/advection"), help="output folder (default runs/advection)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fits and samples")
    p.add_argument("--quick", action="store_true", help="tiny field, 6 steps (a smoke run of seconds)")
    p.add_argument("--steps", type=int, default=adv.STEPS, help="time steps (default 100, t = 0..5 s)")
    p.add_argument("--dt", type=float, default=adv.DT, help="time step in seconds (default 0.05)")
    p.add_argument("--sigmas", default="0.02,0.08", help="polynomial-fit widths, one run each (default 0.02,0.08)")
    p.add_argument("--k", type=int, default=64, help="samples per polynomial fit")
    p.add_argument("--sampler", default="iid", choices=["iid", "sobol", "shared"], help="polynomial-fit samples")
    p.add_argument("--no-ad", action="store_true", help="skip the autodiff run")
    p.add_argument("--iters", type=int, default=60, help="Adam steps of each refit (default 60)")
    p.add_argument("--points", type=int, default=2**14, help="uniform points per refit (default 2^14)")
    p.add_argument("--batch", type=int, default=2**13, help="points per Adam step (default 2^13)")
    p.add_argument("--lr", type=float, default=2e-3, help="refit learning rate (default 2e-3)")
    p.add_argument("--init-iters", type=int, default=1500, help="Adam steps of the initial fit (default 1500)")
    p.add_argument("--fd-resolution", type=int, default=65, help="grid solver nodes per axis (default 65)")
    p.add_argument("--snapshots", default="0,1,2,3,5", help="snapshot times in seconds")
    return p.parse_args()


def plot(path: Path, runs: list[adv.AdvectionRun], ideal: list[adv.AdvectionRun], fd: adv.AdvectionRun,
         snap_times: list[float], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [("analytic", None), ("FD grid", fd)] + [(r.name, r) for r in runs]
    fig = plt.figure(figsize=(2.3 * len(snap_times) + 5.5, 1.95 * len(rows) + 0.6), constrained_layout=True)
    grid = fig.add_gridspec(len(rows), len(snap_times) + 2, width_ratios=[1] * len(snap_times) + [0.08, 2.6])
    ax = fig.add_subplot(grid[:, -1])
    palette = ["tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown"]
    ax.semilogy(fd.times, fd.mse, color="k", lw=1.8, label=fd.name)
    for i, r in enumerate(runs):
        color = "tab:red" if r.info.get("method") == "ad" else palette[i % len(palette)]
        ax.semilogy(r.times, r.mse, color=color, lw=1.8, label=r.name)
        if r.crashed_at is not None:
            last = max((j for j, m in enumerate(r.mse) if math.isfinite(m)), default=0)
            ax.plot([r.times[last]], [r.mse[last]], "x", color=color, ms=12, mew=3)
        match = [q for q in ideal if q.info["sigma"] == r.info.get("sigma")]
        if match:
            ax.semilogy(match[0].times, match[0].mse, color=color, lw=1.0, ls="--",
                        label=f"ideal fit, sigma={r.info['sigma']:g} (Euler, exact grad of G_sigma*u)")
    power = float(np.mean(adv.field_image(lambda x: adv.analytic_solution(x.double(), 0.0), 129) ** 2))
    ax.axhline(power, color="0.5", lw=0.8, ls=":", label="mean u^2 (the error of u = 0)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("MSE against the analytic solution")
    ax.set_ylim(1e-7, 1e2)
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=7.5, loc="lower right")
    ax.set_title(title, fontsize=9)
    exact_fn = adv.analytic_solution
    for i, (name, run) in enumerate(rows):
        for j, t in enumerate(snap_times):
            a = fig.add_subplot(grid[i, j])
            if run is None:
                img = adv.field_image(lambda x, t=t: exact_fn(x.double(), t), 129)
            else:
                img = run.snapshots.get(round(t, 6))
            if img is not None:
                im = a.imshow(img.T, origin="lower", extent=(-1, 1, -1, 1), vmin=-0.3, vmax=1.2, cmap="viridis")
            else:
                a.text(0.5, 0.5, "crashed", ha="center", va="center", transform=a.transAxes, color="tab:red")
            a.set_xticks([])
            a.set_yticks([])
            if i == 0:
                a.set_title(f"t = {t:g} s", fontsize=9)
            if j == 0:
                a.set_ylabel(name if len(name) < 22 else name.replace(" (", "\n("), fontsize=8)
    fig.colorbar(im, cax=fig.add_subplot(grid[:, -2]))
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    args = parse_args()
    overrides: dict = {}
    if args.quick:
        args.steps, args.iters, args.points, args.batch, args.init_iters = 6, 20, 2**11, 2**10, 150
        args.snapshots = "0,0.1,0.3"
        overrides = {"levels": 3, "min_res": 8, "max_res": 32, "hidden": 32}
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    refit = adv.RefitConfig(iters=args.iters, points=args.points, batch=args.batch, lr=args.lr,
                            init_iters=args.init_iters).validated()
    sigmas = [float(s) for s in args.sigmas.split(",") if s.strip()]
    snap_times = [float(s) for s in args.snapshots.split(",")]
    snap_steps = sorted({int(round(t / args.dt)) for t in snap_times if round(t / args.dt) <= args.steps})
    snap_times = [s * args.dt for s in snap_steps]

    print(f"fitting u_0 ({args.init_iters} Adam steps) ...", flush=True)
    t0 = time.perf_counter()
    torch.manual_seed(args.seed)
    u0 = HybridField(adv.advection_field_config(**overrides))
    init_loss = adv.fit_initial_condition(u0, refit, seed=args.seed)
    init = {"loss": init_loss, "mse": adv.field_mse(u0, 0.0), "seconds": time.perf_counter() - t0}
    print(f"  MSE {init['mse']:.2e} ({init['seconds']:.1f} s)", flush=True)
    state = {k: v.detach().clone() for k, v in u0.state_dict().items()}

    fd = adv.fd_advection(resolution=args.fd_resolution, steps=args.steps, dt=args.dt, snapshot_steps=snap_steps)
    print(f"{fd.name}: final MSE {fd.mse[-1]:.2e}", flush=True)
    ideal = [adv.spectral_euler(s, steps=args.steps, dt=args.dt) for s in sigmas]
    methods = ([] if args.no_ad else [("ad", None)]) + [("polyfit", s) for s in sigmas]
    runs = []
    for method, sigma in methods:
        t0 = time.perf_counter()

        def progress(step: int, mse: float, t0=t0) -> None:
            if step % 10 == 0:
                print(f"    step {step:3d}  t = {step * args.dt:4.2f} s  MSE {mse:.2e}  "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)

        print(f"{method}{'' if sigma is None else f' sigma={sigma:g}'}:", flush=True)
        run = adv.neural_advection(method, sigma=sigma, k=args.k, sampler=args.sampler, steps=args.steps,
                                   dt=args.dt, refit=refit, seed=args.seed, snapshot_steps=snap_steps,
                                   config_overrides=overrides, initial_state=state, progress=progress)
        runs.append(run)
        print(f"  final MSE {run.mse[-1]:.2e}" + (f", crashed at t = {run.crashed_at:g} s" if run.crashed_at
                                                  else "") + f" ({run.seconds:.0f} s)", flush=True)

    title = (f"forward Euler, dt={args.dt:g}, {args.steps} steps; field refit: {args.iters} Adam steps on "
             f"{args.points} points")
    plot(args.out / "advection.png", runs, ideal, fd, snap_times, title)
    metrics = {
        "setup": {"velocity": adv.VELOCITY, "center": adv.CENTER, "std": adv.PULSE_STD, "dt": args.dt,
                  "steps": args.steps, "domain": [-1, 1], "boundary": "u = 0 (Dirichlet)"},
        "field_config": u0.config.to_dict(),
        "refit": {**refit.__dict__},
        "polyfit": {"sigmas": sigmas, "k": args.k, "sampler": args.sampler},
        "initial_fit": init,
        "fd": fd.summary() | {"resolution": args.fd_resolution, "courant": fd.info["courant"]},
        "ideal_fit": [q.summary() for q in ideal],
        "runs": [r.summary() | {"method": r.info["method"], "sigma": r.info["sigma"]} for r in runs],
        "curves": {"times": fd.times, "fd": fd.mse, **{r.name: r.mse for r in runs},
                   **{q.name: q.mse for q in ideal}},
        "paper": {"claim": "AD diverges after about 2 s and crashes; the polynomial fit stays accurate at all "
                           "time steps, below the FD grid solver's error",
                  "field": "dense grid, 4 levels, resolutions 16..128 (as here)"},
        "seed": args.seed,
        "quick": args.quick,
    }
    metrics["seconds"] = time.perf_counter() - start
    (args.out / "metrics.json").write_text(json.dumps(finite_or_none(metrics), indent=2, allow_nan=False) + "\n")
    print(f"{metrics['seconds']:.0f} s; wrote {args.out}/advection.png, metrics.json", flush=True)


if __name__ == "__main__":
    main()
