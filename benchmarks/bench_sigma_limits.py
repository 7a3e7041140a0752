"""What field evaluations can tell about the best sigma: the measurements behind issue 16's misses.

``bench_sigma.py`` scores ``--sigma auto`` against a ground-truth sweep. This benchmark asks
why a criterion computed from the field alone lands where it does. Per field it fits the
linear polynomial fit (k = 256, iid) on a fine sigma ladder (ratio 2^(1/4), 1.25e-3 to 4e-2,
normalised frame):

* at ``--eval-points`` ground-truth points on the mesh (seed ``--points-seed``): the error
  curve and its minimum (the oracle), and the fixed default 0.01 against it;
* at 512 points of the field's own zero level set (seed ``--selection-seed``), with the
  mesh's normal at each one's closest mesh point as its truth:

  - **coherence along the normal**: the normals at ``q + t n`` for six offsets
    ``|t|`` in 0.008..0.02 are averaged into a reference. Were the field's error
    independent from one level set to the next, the average would beat the normal at
    ``q``; ``ray/oracle`` near or above 1 says the error is the same on neighbouring level
    sets: the field is the distance to a bumpy surface, which no self-consistency of a
    signed distance (``|grad f| = 1``, normals constant along normals) can detect;
  - **Richardson extrapolation**: ``2 n(sigma) - n(sqrt2 sigma)`` cancels the sigma^2 bias of
    smooth geometry; ``richardson/oracle`` above 1 says the noise it amplifies costs more
    than the bias it removes;
  - **per-point bounds**: the mean error if every point took its own best sigma
    (``per-point``), or the best sigma of its 16 nearest selection points' mean curve
    (``knn16``), both chosen with the truth: an upper bound on what ``adaptive`` can gain;
  - **uncertainty ranking**: Spearman's rho between ``normal_uncertainty_deg`` at sigma
    0.01 and the true per-point error, and the same for the uncertainty times the normal's
    change between sigma / 2 and 2 sigma (``x instability``).

The harvest (one ``.npz`` per field in ``--out``) is kept; a rerun only prints. Example::

    python benchmarks/bench_sigma_limits.py --fields /work/fields --label ngp --out runs/sigma-limits
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

LADDER = np.geomspace(1.25e-3, 4e-2, 21)  # ratio 2^(1/4)
OFFSETS = np.array([-0.02, -0.014, -0.008, 0.008, 0.014, 0.02])
SHAPES = ("bunny", "cheburashka", "cow", "fandisk", "hand", "homer", "nefertiti", "rocker-arm")
FIXED = 0.01


FIXED_INDEX = int(np.argmin(abs(LADDER - FIXED)))


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`~hnf_cli.evaluation.metrics.angle_errors_deg` of broadcast ``(..., 3)`` arrays: ``(...)``."""
    from hnf_cli.evaluation.metrics import angle_errors_deg

    a, b = np.broadcast_arrays(a, b)
    return angle_errors_deg(a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1])).reshape(a.shape[:-1])


def harvest(ckpt_path: Path, mesh: Path, points_seed: int, selection_seed: int, eval_points: int) -> dict:
    """Unit normals on :data:`LADDER` at the truth points and the selection points (and their rays)."""
    from hnf_cli.evaluation.ground_truth import ground_truth_at_points, load_mesh_arrays
    from hnf_cli.fields.checkpoint import load_checkpoint
    from hnf_cli.geometry.level_set import sample_zero_level_set
    from hnf_cli.jobs.common import SILENT, load_truth
    from hnf_cli.operators.polyfit_stats import polyfit_with_uncertainty

    ckpt = load_checkpoint(ckpt_path, torch.device("cpu"))

    def fit(points: torch.Tensor, sigma: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
        stats = polyfit_with_uncertainty(ckpt.field, points, sigma=float(sigma), k=256, seed=seed)
        normals = torch.nn.functional.normalize(stats.gradient.double(), dim=-1).numpy()
        return normals, stats.normal_uncertainty_deg.double().numpy()

    truth = load_truth(ckpt, mesh, eval_points, points_seed, torch.device("cpu"), SILENT, False)
    selection = sample_zero_level_set(ckpt.field, 512, seed=selection_seed)
    vertices, faces = load_mesh_arrays(mesh)
    in_mesh = selection.double().numpy() / ckpt.scale + np.asarray(ckpt.center)
    fits = [fit(selection, s, selection_seed) for s in LADDER]
    n_fixed = torch.from_numpy(fits[FIXED_INDEX][0]).float()
    ray = [[fit(selection + float(t) * n_fixed, s, 100 + i)[0] for s in LADDER] for i, t in enumerate(OFFSETS)]
    selection_truth = ground_truth_at_points(vertices, faces, in_mesh)["normals"]
    return {"truth_normals": truth.normals, "truth_fit": np.stack([fit(truth.points, s, 3)[0] for s in LADDER]),
            "selection": selection.numpy(), "selection_truth": selection_truth,
            "selection_fit": np.stack([f[0] for f in fits]), "selection_uncertainty": np.stack([f[1] for f in fits]),
            "ray": np.asarray(ray)}


def _at(curve: np.ndarray, sigma: float) -> float:
    """``curve`` (over :data:`LADDER`) at ``sigma``, interpolated in log-log."""
    return float(np.exp(np.interp(np.log(sigma), np.log(LADDER), np.log(curve))))


def analyse(data: dict) -> dict:
    """The row of one field (see the module docstring)."""
    from scipy.spatial import cKDTree
    from scipy.stats import spearmanr

    error = _angles(data["truth_fit"], data["truth_normals"][None]).mean(1)
    oracle = int(np.argmin(error))
    fits, truth = data["selection_fit"], data["selection_truth"]
    per_point = _angles(fits, truth[None])  # (L, M)
    reference = data["ray"].sum(0)  # (L, M, 3): the normals along each point's normal, summed
    ray_error = _angles(reference, truth[None]).mean(1)
    richardson = _angles(2 * fits[:-2] - fits[2:], truth[None]).mean(1)  # 2 n(sigma) - n(sqrt2 sigma)
    _, near = cKDTree(data["selection"]).query(data["selection"], 16)
    best_near = per_point[:, near].mean(2).argmin(0)
    instability = _angles(fits[FIXED_INDEX - 4], fits[FIXED_INDEX + 4])
    uncertainty = data["selection_uncertainty"][FIXED_INDEX]
    selection_best = per_point.mean(1).min()
    return {
        "oracle_sigma": float(LADDER[oracle]), "oracle_deg": float(error[oracle]),
        "fixed_ratio": _at(error, FIXED) / float(error[oracle]),
        "ray_ratio": float(ray_error.min() / selection_best),
        "richardson_ratio": float(richardson.min() / selection_best),
        "per_point_ratio": float(per_point.min(0).mean() / selection_best),
        "knn16_ratio": float(per_point[best_near, np.arange(per_point.shape[1])].mean() / selection_best),
        "spearman": float(spearmanr(uncertainty, per_point[FIXED_INDEX]).statistic),
        "spearman_instability": float(spearmanr(uncertainty * instability, per_point[FIXED_INDEX]).statistic),
    }


def table(rows: list[tuple[str, dict]]) -> str:
    head = ("| field | oracle sigma | oracle deg | fixed 0.01 / oracle | ray / oracle | Richardson / oracle | "
            "per-point / oracle | knn16 / oracle | Spearman | Spearman x instability |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, r in rows:
        lines.append(f"| {name} | {r['oracle_sigma']:.4f} | {r['oracle_deg']:.3f} | {r['fixed_ratio']:.3f} | "
                     f"{r['ray_ratio']:.3f} | {r['richardson_ratio']:.3f} | {r['per_point_ratio']:.3f} | "
                     f"{r['knn16_ratio']:.3f} | {r['spearman']:.2f} | {r['spearman_instability']:.2f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fields", type=Path, required=True, help="folder of SHAPE.ckpt")
    parser.add_argument("--meshes", type=Path, default=Path("../shared/meshes"))
    parser.add_argument("--shapes", default=",".join(SHAPES))
    parser.add_argument("--label", default="field", help="prefix of the rows and harvest files (ngp, dense...)")
    parser.add_argument("--points-seed", type=int, default=1)
    parser.add_argument("--selection-seed", type=int, default=0)
    parser.add_argument("--eval-points", type=int, default=1024)
    parser.add_argument("--out", type=Path, default=Path("runs/sigma-limits"))
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", str(torch.get_num_threads()))))
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for shape in filter(None, args.shapes.split(",")):
        ckpt, store = args.fields / f"{shape}.ckpt", args.out / f"{args.label}-{shape}.npz"
        if not store.exists():
            if not ckpt.exists():
                print(f"{shape}: no field {ckpt}", flush=True)
                continue
            started = time.perf_counter()
            np.savez_compressed(store, **harvest(ckpt, args.meshes / f"{shape}.obj", args.points_seed,
                                                 args.selection_seed, args.eval_points))
            print(f"{shape}: harvested in {time.perf_counter() - started:.0f} s", flush=True)
        rows.append((f"{args.label} {shape}", analyse(dict(np.load(store)))))
    text = table(rows)
    (args.out / f"{args.label}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
