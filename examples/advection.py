"""2D advection of a Gaussian pulse with a hybrid neural field (paper section 5.3, appendix D).

    .venv/bin/python examples/advection.py [--out runs/advection] [--integrator midpoint] [--sigmas 0.01] [--quick]

u_t = -a . grad u, a = (0.25, 0.25), pulse at (-0.6, -0.6) with standard deviation 0.1,
u = 0 on the boundary of [-1, 1]^2, dt = 0.05 for 100 steps. The solution is a 2D
dense-grid field refitted at every step (the INSR scheme), with grad u by autodiff or by
the polynomial fit (one run per --sigmas value), integrated in time by --integrator
(implicit midpoint by fixed-point iterations of the refit, forward Euler or RK4); the
--check-integrators repeat the polynomial-fit runs with other integrators. References:
the analytic solution, an upwind finite-difference grid solver (forward Euler and
--integrator) and, per sigma and integrator, the ideal scheme (exact gradient of the
Gaussian-smoothed solution, in Fourier space). Writes ``advection.png`` (MSE against the
analytic solution over time, and snapshots) and ``metrics.json`` into ``--out``. Each
finished neural run is cached in ``--out/cache`` (keyed by its settings), so a rerun, or
several processes with ``--only``, reuse it. The core is
:mod:`hnf_cli.applications.advection`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hnf_cli.applications import advection as adv
from hnf_cli.applications.integrators import INTEGRATORS, Scheme
from hnf_cli.errors import HnfError
from hnf_cli.fields.field import HybridField
from hnf_cli.io.atomic import atomic_output


def finite_or_none(obj):
    """``obj`` with every non-finite float replaced by None (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


def floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/advection"), help="output folder (default runs/advection)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fits and samples")
    p.add_argument("--quick", action="store_true", help="tiny field, 6 steps (a smoke run of seconds)")
    p.add_argument("--steps", type=int, default=adv.STEPS, help="time steps (default 100, t = 0..5 s)")
    p.add_argument("--dt", type=float, default=adv.DT, help="time step in seconds (default 0.05)")
    p.add_argument("--integrator", default="midpoint", choices=INTEGRATORS,
                   help="time integrator of the AD and polynomial-fit runs and the second grid solver:\n"
                        "midpoint (implicit midpoint rule by --midpoint-iters fixed-point iterations of the\n"
                        "refit, as INSR), euler (forward Euler, the paper's text) or rk4 (default midpoint)")
    p.add_argument("--midpoint-iters", type=int, default=3,
                   help="fixed-point iterations (refits) per midpoint step (default 3)")
    p.add_argument("--check-integrators", default="euler",
                   help="further integrators of the polynomial-fit runs, comma-separated ('' for none; default euler)")
    p.add_argument("--sigmas", default="0.01",
                   help="polynomial-fit widths, one run each (default 0.01: the stability rule's value for\n"
                        "midpoint with 3 iterations at dt 0.05, see hnf_cli.applications.advection.stable_sigma)")
    p.add_argument("--k", type=int, default=32, help="samples per polynomial fit (default 32)")
    p.add_argument("--sampler", default="iid", choices=["iid", "sobol", "shared"], help="polynomial-fit samples")
    p.add_argument("--no-ad", action="store_true", help="skip the autodiff run")
    p.add_argument("--iters", type=int, default=40,
                   help="Adam steps of each refit (default 40); the refit budget per time step is this\n"
                        "times 1 (euler), --midpoint-iters (midpoint) or 4 (rk4)")
    p.add_argument("--points", type=int, default=2**13, help="uniform points per time step (default 2^13)")
    p.add_argument("--batch", type=int, default=2**12, help="points per Adam step (default 2^12)")
    p.add_argument("--lr", type=float, default=2e-3, help="refit learning rate (default 2e-3)")
    p.add_argument("--init-iters", type=int, default=1500, help="Adam steps of the initial fit (default 1500)")
    p.add_argument("--fd-resolution", type=int, default=65, help="grid solver nodes per axis (default 65)")
    p.add_argument("--center", default=",".join(f"{c:g}" for c in adv.CENTER),
                   help="initial pulse centre x,y (default -0.6,-0.6)")
    p.add_argument("--std", type=float, default=adv.PULSE_STD, help="initial pulse standard deviation (default 0.1)")
    p.add_argument("--snapshots", default="0,1,2,3,5", help="snapshot times in seconds")
    p.add_argument("--cache", type=Path, default=None,
                   help="folder of the cached initial fits and runs (default OUT/cache)")
    p.add_argument("--overlay", type=Path, nargs="*", default=[],
                   help="cached runs (.npz from a cache folder, any settings) drawn beside these runs")
    p.add_argument("--only", default=None,
                   help="compute only these neural runs (comma-separated keys such as ad@midpoint,\n"
                        "polyfit0.01@rk4; 'none' computes none); the others are read from the cache or\n"
                        "left out. Lets several processes share the work, then one plots all")
    args = p.parse_args()
    try:
        args.center = floats(args.center)
        if len(args.center) != 2:
            raise ValueError
    except ValueError:
        p.error(f"--center must be two numbers x,y, got {args.center!r}")
    try:
        args.sigmas = floats(args.sigmas)
    except ValueError:
        p.error(f"--sigmas must be comma-separated numbers, got {args.sigmas!r}")
    args.check_integrators = [c.strip() for c in args.check_integrators.split(",") if c.strip()]
    for name in args.check_integrators:
        if name not in INTEGRATORS:
            p.error(f"--check-integrators: unknown integrator {name!r}; choose from {', '.join(INTEGRATORS)}")
    return args


def sigma_rule(dt: float, scheme: Scheme) -> float | None:
    """:func:`adv.stable_sigma` for the record (None where no candidate is stable)."""
    try:
        return adv.stable_sigma(dt, scheme)
    except ValueError:
        return None


def run_key(method: str, sigma: float | None, integrator: str) -> str:
    return f"{method}{'' if sigma is None else f'{sigma:g}'}@{integrator}"


def settings_hash(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]


def save_run(path: Path, run: adv.AdvectionRun) -> None:
    """Cache a run as .npz (no pickles: arrays and a JSON string)."""
    snaps = {f"snap_{t:.6f}": img for t, img in run.snapshots.items()}
    meta = json.dumps(finite_or_none({"name": run.name, "crashed_at": run.crashed_at, "seconds": run.seconds,
                                      "info": run.info}))
    with atomic_output(path, force=True) as tmp, open(tmp, "wb") as f:
        np.savez(f, times=np.asarray(run.times), mse=np.asarray(run.mse), meta=np.asarray(meta), **snaps)


def load_run(path: Path) -> adv.AdvectionRun:
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        snaps = {round(float(k[5:]), 6): data[k] for k in data.files if k.startswith("snap_")}
        return adv.AdvectionRun(meta["name"], times=data["times"].tolist(), mse=data["mse"].tolist(),
                                snapshots=snaps, crashed_at=meta["crashed_at"], seconds=meta["seconds"],
                                info=meta["info"])


def plot(path: Path, runs: list[adv.AdvectionRun], ideal: list[adv.AdvectionRun], fds: list[adv.AdvectionRun],
         snap_times: list[float], title: str, exact_fn) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [("analytic", None), ("FD grid", fds[0])] + [(r.name, r) for r in runs]
    fig = plt.figure(figsize=(2.3 * len(snap_times) + 6.5, 1.95 * len(rows) + 0.6), constrained_layout=True)
    grid = fig.add_gridspec(len(rows), len(snap_times) + 2, width_ratios=[1] * len(snap_times) + [0.08, 3.2])
    ax = fig.add_subplot(grid[:, -1])
    colors = {"euler": "tab:orange", "midpoint": "tab:blue", "rk4": "tab:green"}
    for fd, ls in zip(fds, ["-", "--"]):
        ax.semilogy(fd.times, fd.mse, color="k", lw=1.5, ls=ls, label=fd.name)
    seen: dict[str, int] = {}
    for r in runs:
        color = "tab:red" if r.info.get("method") == "ad" else colors[r.info["integrator"]]
        nth = seen[color] = seen.get(color, -1) + 1  # a second run of one integrator: dashed, and so on
        ax.semilogy(r.times, r.mse, color=color, lw=2.0, ls=["-", "--", "-."][nth % 3], label=r.name)
        if r.crashed_at is not None:
            last = max((j for j, m in enumerate(r.mse) if math.isfinite(m)), default=0)
            ax.plot([r.times[last]], [r.mse[last]], "x", color=color, ms=12, mew=3)
    for q in ideal:
        ax.semilogy(q.times, q.mse, color=colors[q.info["integrator"]], lw=1.0, ls=":", label=q.name)
    power = float(np.mean(adv.field_image(lambda x: exact_fn(x.double(), 0.0), 129) ** 2))
    ax.axhline(power, color="0.5", lw=0.8, ls="-.", label="mean u^2 (the error of u = 0)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("MSE against the analytic solution")
    ax.set_ylim(1e-7, 1e2)
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=9)
    for i, (name, run) in enumerate(rows):
        for j, t in enumerate(snap_times):
            a = fig.add_subplot(grid[i, j])
            if run is None:
                img = adv.field_image(lambda x, t=t: exact_fn(x.double(), t), 129)
            else:
                img = run.snapshots.get(round(t, 6))
            if img is not None:
                im = a.imshow(img.T, origin="lower", extent=(-1, 1, -1, 1), vmin=-0.3, vmax=1.2, cmap="viridis")
            elif run.crashed_at is not None and t >= run.crashed_at - 1e-9:
                a.text(0.5, 0.5, "crashed", ha="center", va="center", transform=a.transAxes, color="tab:red")
            else:
                a.text(0.5, 0.5, "not run", ha="center", va="center", transform=a.transAxes, color="0.4")
            a.set_xticks([])
            a.set_yticks([])
            if i == 0:
                a.set_title(f"t = {t:g} s", fontsize=9)
            if j == 0:
                a.set_ylabel(name if len(name) < 22 else name.replace(", ", ",\n"), fontsize=7)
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
    cache = args.cache or args.out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    refit = adv.RefitConfig(iters=args.iters, points=args.points, batch=args.batch, lr=args.lr,
                            init_iters=args.init_iters).validated()
    pulse = {"center": tuple(args.center), "std": args.std}
    schemes = {name: Scheme(name, args.midpoint_iters).validated()
               for name in [args.integrator] + args.check_integrators}
    snap_times = [float(s) for s in args.snapshots.split(",")]
    snap_steps = sorted({int(round(t / args.dt)) for t in snap_times if round(t / args.dt) <= args.steps})
    snap_times = [s * args.dt for s in snap_steps]
    base = {"refit": refit.__dict__, "dt": args.dt, "steps": args.steps, "seed": args.seed, "overrides": overrides,
            "pulse": pulse, "snapshots": snap_steps}

    init_settings = {"refit": refit.__dict__, "seed": args.seed, "overrides": overrides, "pulse": pulse}
    init_path = cache / f"u0-{settings_hash(init_settings)}.pt"
    torch.manual_seed(args.seed)
    u0 = HybridField(adv.advection_field_config(**overrides))
    t0 = time.perf_counter()
    if init_path.exists():
        u0.load_state_dict(torch.load(init_path, map_location="cpu", weights_only=True))
        init = json.loads(init_path.with_suffix(".json").read_text())
        print(f"initial fit read from {init_path}", flush=True)
    else:
        print(f"fitting u_0 ({args.init_iters} Adam steps) ...", flush=True)
        init_loss = adv.fit_initial_condition(u0, refit, seed=args.seed,
                                              initial=lambda x: adv.gaussian_pulse(x, **pulse))
        init = {"loss": init_loss, "mse": adv.field_mse(u0, 0.0, **pulse), "seconds": time.perf_counter() - t0}
        with atomic_output(init_path, force=True) as tmp:
            torch.save(u0.state_dict(), tmp)
        with atomic_output(init_path.with_suffix(".json"), force=True) as tmp:
            tmp.write_text(json.dumps(init))
    print(f"  MSE {init['mse']:.2e} ({init['seconds']:.1f} s)", flush=True)
    state = {k: v.detach().clone() for k, v in u0.state_dict().items()}

    fds = [adv.fd_advection(resolution=args.fd_resolution, steps=args.steps, dt=args.dt, snapshot_steps=snap_steps,
                            scheme=Scheme(name, args.midpoint_iters), **pulse)
           for name in dict.fromkeys(["euler", args.integrator])]
    for fd in fds:
        print(f"{fd.name}: final MSE {fd.mse[-1]:.2e}", flush=True)
    ideal = [adv.spectral_ideal(s, steps=args.steps, dt=args.dt, scheme=Scheme(name, args.midpoint_iters), **pulse)
             for s in args.sigmas for name in INTEGRATORS]
    plan = ([] if args.no_ad else [("ad", None, args.integrator)])
    plan += [("polyfit", s, name) for name in schemes for s in args.sigmas]
    only = None if args.only is None else {k.strip() for k in args.only.split(",") if k.strip()}
    runs = []
    for method, sigma, name in plan:
        key = run_key(method, sigma, name)
        settings = base | {"method": method, "sigma": sigma, "k": args.k, "sampler": args.sampler,
                           "scheme": schemes[name].__dict__}
        path = cache / f"{key}-{settings_hash(settings)}.npz"
        if path.exists():
            runs.append(load_run(path))
            print(f"{key}: read from {path}", flush=True)
            continue
        if only is not None and key not in only:
            print(f"{key}: not in --only and not cached; left out", flush=True)
            continue
        t0 = time.perf_counter()

        def progress(step: int, mse: float, t0=t0, key=key) -> None:
            if step % 5 == 0:
                print(f"    {key} step {step:3d}  t = {step * args.dt:4.2f} s  MSE {mse:.2e}  "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)

        print(f"{key}:", flush=True)
        run = adv.neural_advection(method, sigma=sigma, k=args.k, sampler=args.sampler, steps=args.steps,
                                   dt=args.dt, refit=refit, seed=args.seed, snapshot_steps=snap_steps,
                                   config_overrides=overrides, initial_state=state, progress=progress,
                                   scheme=schemes[name], **pulse)
        save_run(path, run)
        runs.append(run)
        print(f"  final MSE {run.mse[-1]:.2e}" + (f", crashed at t = {run.crashed_at:g} s" if run.crashed_at
                                                  else "") + f" ({run.seconds:.0f} s)", flush=True)

    for path in args.overlay:
        if not path.is_file():
            raise HnfError(f"--overlay: no cached run {path}")
        runs.append(load_run(path))
        print(f"overlay {runs[-1].name}: read from {path}", flush=True)
    title = (f"dt={args.dt:g}, {args.steps} steps; refit: {args.iters} Adam steps on {args.points} points per fit\n"
             f"(euler 1, midpoint {args.midpoint_iters}, rk4 4 fits per step); dotted: ideal schemes (Fourier space)")
    plot(args.out / "advection.png", runs, ideal, fds, snap_times, title,
         lambda x, t: adv.analytic_solution(x, t, adv.VELOCITY, pulse["center"], pulse["std"]))
    metrics = {
        "setup": {"velocity": adv.VELOCITY, **pulse, "dt": args.dt, "steps": args.steps, "domain": [-1, 1],
                  "boundary": "u = 0 (Dirichlet)", "integrator": args.integrator,
                  "midpoint_fixed_point_iters": args.midpoint_iters, "check_integrators": args.check_integrators},
        "field_config": u0.config.to_dict(),
        "refit": {**refit.__dict__},
        "polyfit": {"sigmas": args.sigmas, "k": args.k, "sampler": args.sampler,
                    "stability_rule_sigma": {name: sigma_rule(args.dt, scheme) for name, scheme in schemes.items()}},
        "initial_fit": init,
        "fd": [fd.summary() | {"resolution": args.fd_resolution, "courant": fd.info["courant"],
                               "integrator": fd.info["integrator"]} for fd in fds],
        "ideal": [q.summary() | {"integrator": q.info["integrator"], "sigma": q.info["sigma"],
                                 "max_amplification": q.info["max_amplification"]} for q in ideal],
        "runs": [r.summary() | {"method": r.info["method"], "sigma": r.info["sigma"],
                                "integrator": r.info["integrator"], "refits_per_step": r.info["refits_per_step"]}
                 for r in runs],
        "curves": {"times": fds[0].times, **{fd.name: fd.mse for fd in fds}, **{r.name: r.mse for r in runs},
                   **{q.name: q.mse for q in ideal}},
        "paper": {"claim": "AD diverges after about 2 s and crashes; the polynomial fit stays accurate at all "
                           "time steps, below the FD grid solver's error",
                  "field": "dense grid, 4 levels, resolutions 16..128 (as here)"},
        "seed": args.seed,
        "quick": args.quick,
    }
    metrics["seconds"] = time.perf_counter() - start
    with atomic_output(args.out / "metrics.json", force=True) as tmp:
        tmp.write_text(json.dumps(finite_or_none(metrics), indent=2, allow_nan=False) + "\n")
    print(f"{metrics['seconds']:.0f} s; wrote {args.out}/advection.png, metrics.json", flush=True)


if __name__ == "__main__":
    try:
        main()
    except HnfError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2 if isinstance(exc, ValueError) else 1)
