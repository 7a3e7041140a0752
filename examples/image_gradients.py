"""Image gradients of a hybrid field (paper appendix B.2): AD, FD, polynomial fit and
AD after fine-tuning, against the Sobel gradient of the image.

    .venv/bin/python examples/image_gradients.py [--out runs/image-gradients] [--image camera]
    .venv/bin/python examples/image_gradients.py --quick --out /tmp/img      # a tiny run, seconds

Fits a 2D Instant NGP field (the paper's hash grid, ``FieldConfig.preset("ngp", dim=2)``)
to a photograph bundled with scikit-image, then compares its gradient at every pixel
centre, by each operator, with the Sobel gradient of the image (the paper's metric: mean
angle weighted by the Sobel magnitude, one-pixel border left out). FD's step h and the
fit's sigma are each the best of a small sweep on a random subset of pixels, scored by the
same metric (as ``hnf sweep-sigma`` does against a mesh). Fine-tuning (``finetune``)
trains the grid (M's MLP held) on all pixel centres with the polynomial-fit targets at
that sigma, lambda 1e-6 and lr 2e-3 decaying to 1e-4 (chosen on ``astronaut-grey``). Writes
``metrics.json``, ``image-gradients.png`` and ``gradients.npz`` (the images and every
``(H, W, 2)`` gradient, x then y) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from hnf_cli.applications.image import (
    BUNDLED_IMAGES,
    ImageFitConfig,
    field_gradient_image,
    field_image,
    fit_image_field,
    gradient_reference,
    interior_mask,
    load_image,
    pixel_centres,
    pixel_size,
    psnr,
    sobel_gradient,
    weighted_angle_error_deg,
)
from hnf_cli.evaluation.metrics import angle_errors_deg
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.field import HybridField
from hnf_cli.operators import gradient
from hnf_cli.training.finetune import FinetuneConfig, finetune

H_SWEEP_PX = (0.5, 0.75, 1.0, 1.5, 2.0)
"""FD steps tried, in pixels."""
SIGMA_SWEEP_PX = (0.25, 0.35, 0.5, 0.7, 1.0)
"""Polynomial-fit widths tried, in pixels."""
POLYFIT = dict(k=64, sampler="shared")
"""Polynomial-fit settings, for the post hoc gradient and the fine-tuning targets alike."""
METHODS = ("ad", "fd", "polyfit", "ad_finetuned")
LABELS = {"sobel": "Sobel (reference)", "ad": "AD", "fd": "FD", "polyfit": "polynomial fit (ours)",
          "ad_finetuned": "AD after fine-tuning (ours)"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/image-gradients"), help="output folder")
    p.add_argument("--image", default="camera", help=f"skimage.data image: {', '.join(BUNDLED_IMAGES)} "
                   "(colour ones turned grey; NAME-grey accepted)")
    p.add_argument("--steps", type=int, default=1000, help="Adam steps of the image fit")
    p.add_argument("--finetune-steps", type=int, default=1000, help="Adam steps of fine-tuning")
    p.add_argument("--finetune-lr", type=float, default=2e-3,
                   help="fine-tuning learning rate at the first step (the paper: 2e-2, constant)")
    p.add_argument("--finetune-lr-final", type=float, default=1e-4,
                   help="fine-tuning learning rate at the last step (exponential decay)")
    p.add_argument("--finetune-lam", type=float, default=1e-6,
                   help="weight of the gradient term (the paper: 1e-3; chosen on astronaut-grey, "
                   "docs/applications.md)")
    p.add_argument("--finetune-mlp", action="store_true",
                   help="fine-tune the MLP too (default: the grid only, M's MLP held)")
    p.add_argument("--sweep-pixels", type=int, default=2**14, help="random pixels scoring the h / sigma sweeps")
    p.add_argument("--seed", type=int, default=0, help="seeds the weights, the batches and the samplers")
    p.add_argument("--zoom", type=lambda t: tuple(int(v) for v in t.split(",")), default=None, metavar="ROW,COL",
                   help="top-left pixel of the zoomed quarter-size window (default: the one with the most "
                   "Sobel magnitude)")
    p.add_argument("--quick", action="store_true", help="tiny run (64x64 image, small field, few steps)")
    return p.parse_args(argv)


def field_config(quick: bool) -> FieldConfig:
    if quick:
        return FieldConfig.preset("ngp", dim=2, levels=8, log2_table_size=14, min_res=8, max_res=256, hidden=32)
    return FieldConfig.preset("ngp", dim=2)  # the paper's Instant NGP: 16 levels, 2^19 entries, 16..2048


def sweep(field: HybridField, method: str, values_px: tuple[float, ...], px: float, points: torch.Tensor,
          ref: np.ndarray, seed: int) -> list[dict[str, float]]:
    """Weighted angle error of ``method`` at each length (in pixels) on the sweep pixels."""
    rows = []
    for value in values_px:
        option = {"h": value * px} if method == "fd" else {"sigma": value * px, "seed": seed, **POLYFIT}
        pred = gradient(field, points, method, **option).double().cpu().numpy()
        rows.append({"pixels": value, "value": value * px, "weighted_ang_deg": weighted_angle_error_deg(pred, ref)})
    return rows


def unweighted_angle(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    keep = mask.reshape(-1) & (np.linalg.norm(ref.reshape(-1, 2), axis=1) > 0)
    return float(angle_errors_deg(pred.reshape(-1, 2)[keep], ref.reshape(-1, 2)[keep]).mean())


def gradient_rgb(grad: np.ndarray, scale: float) -> np.ndarray:
    """Colour code: hue = direction, brightness = magnitude / scale (clipped, gamma 0.5)."""
    from matplotlib.colors import hsv_to_rgb

    hue = (np.arctan2(grad[..., 1], grad[..., 0]) / (2 * np.pi)) % 1.0
    value = np.clip(np.linalg.norm(grad, axis=-1) / scale, 0, 1) ** 0.5
    return hsv_to_rgb(np.stack([hue, np.ones_like(hue), value], axis=-1))


def busiest_window(ref: np.ndarray, size: int) -> tuple[int, int]:
    """Top-left corner of the ``size`` x ``size`` window with the most Sobel magnitude."""
    mag = np.linalg.norm(ref, axis=-1)
    total = np.pad(mag.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    h, w = mag.shape
    stride = max(1, size // 8)
    best, corner = -1.0, (0, 0)
    for i in range(0, h - size + 1, stride):
        for j in range(0, w - size + 1, stride):
            s = total[i + size, j + size] - total[i, j + size] - total[i + size, j] + total[i, j]
            if s > best:
                best, corner = s, (i, j)
    return corner


def figure(path: Path, image: np.ndarray, fields: dict[str, np.ndarray], grads: dict[str, np.ndarray],
           metrics: dict, zoom: tuple[int, int] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = image.shape
    scale = float(np.percentile(np.linalg.norm(grads["sobel"], axis=-1), 99))
    size = max(16, min(h, w) // 4)
    i0, j0 = busiest_window(grads["sobel"], size) if zoom is None else (min(zoom[0], h - size), min(zoom[1], w - size))
    fig, axes = plt.subplots(3, 5, figsize=(15, 9.6), dpi=80)  # dpi 80: the PNG stays under 1 MB
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0, 0].imshow(image, cmap="gray", vmin=0, vmax=1)
    axes[0, 0].set_title(f"image ({metrics['image']}, {h}x{w})")
    axes[0, 0].add_patch(plt.Rectangle((j0 - 0.5, i0 - 0.5), size, size, fill=False, ec="yellow", lw=1))
    axes[0, 1].imshow(fields["pre"], cmap="gray", vmin=0, vmax=1)
    axes[0, 1].set_title(f"field: PSNR {metrics['psnr']['pre']:.2f} dB")
    axes[0, 2].imshow(fields["post"], cmap="gray", vmin=0, vmax=1)
    axes[0, 2].set_title(f"fine-tuned field: PSNR {metrics['psnr']['post']:.2f} dB")
    # colour wheel legend
    yy, xx = np.mgrid[-1:1:201j, -1:1:201j]
    wheel = gradient_rgb(np.stack([xx, yy], -1), 1.0)
    wheel[np.hypot(xx, yy) > 1] = 1.0
    axes[0, 3].imshow(wheel, extent=(-1, 1, 1, -1))
    axes[0, 3].set_title("colour: direction (x right, y down)\nbrightness: |gradient|")
    errors = [metrics["weighted_ang_deg"][m] for m in METHODS]
    bars = axes[0, 4]
    bars.barh(range(len(METHODS)), errors, color=["#999999", "#bb7744", "#3377bb", "#33aa55"])
    bars.set_yticks(range(len(METHODS)), ["AD", "FD", "polyfit", "AD+FT"])
    bars.invert_yaxis()
    bars.set_xticks(np.linspace(0, max(errors) * 1.1, 4).round(0))
    bars.set_title("weighted angle error (deg)")
    for y, e in enumerate(errors):
        bars.text(e, y, f" {e:.1f}", va="center")
    bars.set_xlim(0, max(errors) * 1.35)
    for col, name in enumerate(["sobel", *METHODS]):
        rgb = gradient_rgb(grads[name], scale)
        title = LABELS[name] if name == "sobel" else f"{LABELS[name]}\n{metrics['weighted_ang_deg'][name]:.2f} deg"
        axes[1, col].imshow(rgb, interpolation="nearest")
        axes[1, col].set_title(title)
        axes[2, col].imshow(rgb[i0:i0 + size, j0:j0 + size], interpolation="nearest")
    axes[2, 0].set_title(f"zoom (yellow box)\nrows {i0}-{i0 + size - 1}, cols {j0}-{j0 + size - 1}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    started = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    image = load_image(args.image)
    steps, ft_steps, sweep_pixels = args.steps, args.finetune_steps, args.sweep_pixels
    if args.quick:
        from skimage.transform import resize

        image = np.clip(resize(image, (64, 64), anti_aliasing=True), 0, 1)
        steps, ft_steps, sweep_pixels = min(steps, 150), min(ft_steps, 60), min(sweep_pixels, 1024)
    shape = image.shape
    px = pixel_size(shape)[0]
    if abs(pixel_size(shape)[1] - px) > 1e-12:
        print(f"note: non-square image {shape}; h and sigma are in units of a pixel's width")
    sobel = sobel_gradient(image)
    mask = interior_mask(shape)
    seconds: dict[str, float] = {}

    # 1. fit the field
    config = field_config(args.quick)
    field = HybridField(config)
    print(f"fitting a 2D {config.arch} field to {args.image} ({shape[0]}x{shape[1]}), {steps} steps", flush=True)
    fit = fit_image_field(field, image, ImageFitConfig(steps=steps, batch=2**14 if not args.quick else 4096,
                                                       seed=args.seed))
    seconds["fit"] = fit["seconds"]
    pre_image = field_image(field, shape)
    print(f"fit {steps} steps in {fit['seconds']:.0f} s: PSNR {psnr(pre_image, image):.2f} dB", flush=True)

    # 2. h and sigma: best of a sweep on random interior pixels (same metric)
    tick = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    candidates = np.flatnonzero(mask.reshape(-1) & (np.linalg.norm(sobel.reshape(-1, 2), axis=1) > 0))
    chosen = rng.choice(candidates, size=min(sweep_pixels, len(candidates)), replace=False)
    sweep_points = pixel_centres(shape)[torch.as_tensor(chosen)]
    sweep_ref = sobel.reshape(-1, 2)[chosen]
    sweeps = {"fd": sweep(field, "fd", H_SWEEP_PX, px, sweep_points, sweep_ref, args.seed),
              "polyfit": sweep(field, "polyfit", SIGMA_SWEEP_PX, px, sweep_points, sweep_ref, args.seed)}
    best = {m: min(rows, key=lambda r: r["weighted_ang_deg"]) for m, rows in sweeps.items()}
    h, sigma = best["fd"]["value"], best["polyfit"]["value"]
    seconds["sweep"] = time.perf_counter() - tick
    print(f"sweep: FD h = {best['fd']['pixels']} px, polyfit sigma = {best['polyfit']['pixels']} px",
          flush=True)

    # 3. post hoc gradients at every pixel centre
    grads = {"sobel": sobel}
    for name, option in (("ad", {}), ("fd", {"h": h}), ("polyfit", {"sigma": sigma, "seed": args.seed, **POLYFIT})):
        tick = time.perf_counter()
        grads[name] = field_gradient_image(field, shape, name, **option)
        seconds[name] = time.perf_counter() - tick

    # 4. fine-tune on all pixel centres (targets: the polynomial fit at sigma), then AD
    reference = gradient_reference(sobel, min(8192, len(candidates)), seed=args.seed + 1, mask=mask)
    ft_config = FinetuneConfig(sigmas=(sigma,), steps=ft_steps, lr=args.finetune_lr, lr_final=args.finetune_lr_final,
                               lam=args.finetune_lam, freeze_mlp=not args.finetune_mlp,
                               # the settings measured in docs/applications.md: no ramp, no weight
                               # average, no jitter (hnf finetune's 3D defaults were chosen later, on meshes)
                               warmup=0, weight_average=0.0, jitter=0.0,
                               batch=4096 if not args.quick else 1024, seed=args.seed, curve_points=4096,
                               **POLYFIT)
    result = finetune(field, ft_config, reference=reference, pool=pixel_centres(shape),
                      status=lambda message: print(f"fine-tuning: {message}", flush=True))
    seconds["finetune"] = result.seconds
    tuned = result.field
    tick = time.perf_counter()
    grads["ad_finetuned"] = field_gradient_image(tuned, shape, "ad")
    seconds["ad_finetuned"] = time.perf_counter() - tick
    post_image = field_image(tuned, shape)

    metrics = {
        "image": args.image,
        "shape": list(shape),
        "quick": args.quick,
        "seed": args.seed,
        "psnr": {"pre": psnr(pre_image, image), "post": psnr(post_image, image)},
        "weighted_ang_deg": {m: weighted_angle_error_deg(grads[m], sobel, mask) for m in METHODS},
        "unweighted_ang_deg": {m: unweighted_angle(grads[m], sobel, mask) for m in METHODS},
        "metric": "mean angle to the Sobel gradient weighted by its magnitude, one-pixel border excluded",
        "fd_h": {"normalised": h, "pixels": best["fd"]["pixels"]},
        "polyfit": {"sigma": sigma, "pixels": best["polyfit"]["pixels"], **POLYFIT},
        "sweeps": sweeps,
        "sweep_pixels": len(chosen),
        "field": config.to_dict(),
        "fit": {k: v for k, v in fit.items() if k != "losses"},
        "finetune": {"config": asdict(ft_config),
                     "pool": "all pixel centres", "criterion_pre_deg": result.pre_error,
                     "criterion_post_deg": result.error, "curve": [list(c) for c in result.best.curve],
                     "seconds": result.seconds},
        "seconds": seconds,
    }
    figure(args.out / "image-gradients.png", image, {"pre": pre_image, "post": post_image}, grads, metrics, args.zoom)
    np.savez_compressed(args.out / "gradients.npz", image=image, field=pre_image, field_finetuned=post_image,
                        **{name: g.astype(np.float32) for name, g in grads.items()})
    metrics["seconds"]["total"] = time.perf_counter() - started
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=True) + "\n")
    print("weighted mean angle error to Sobel (deg): "
          + ", ".join(f"{m} {v:.2f}" for m, v in metrics["weighted_ang_deg"].items()))
    print(f"PSNR {metrics['psnr']['pre']:.2f} -> {metrics['psnr']['post']:.2f} dB after fine-tuning; "
          f"{metrics['seconds']['total']:.0f} s in all; wrote image-gradients.png, metrics.json and "
          f"gradients.npz in {args.out}")
    if not all(math.isfinite(v) for v in metrics["weighted_ang_deg"].values()):
        raise SystemExit("a gradient error is not finite")
    return metrics


if __name__ == "__main__":
    main()
