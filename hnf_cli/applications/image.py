"""Image gradients of a 2D hybrid field (paper appendix B.2).

A grey-level image of H rows and W columns lives on [-1, 1]^2 with **x along the
columns** (left to right) and **y along the rows** (top to bottom): pixel (i, j) covers
the square of side 2/W x 2/H whose centre is ``((2j + 1)/W - 1, (2i + 1)/H - 1)``, the
convention of ``torch.nn.functional.grid_sample(align_corners=False)``. Gradients are
``(d value / dx, d value / dy)`` in those normalised units, for the field (autodiff,
finite differences, polynomial fit) and for the Sobel reference alike; arrays of pixel
gradients have shape ``(H, W, 2)``, last axis (x, y).

Pieces: :func:`load_image` (a photograph bundled with scikit-image, no download),
:func:`pixel_centres`, :func:`sample_image` (bilinear), :func:`fit_image_field`
(Adam on random positions of the image, the paper's relative L2 loss),
:func:`field_image`, :func:`field_gradient_image`, :func:`sobel_gradient`,
:func:`weighted_angle_error_deg` (the paper's metric), :func:`psnr` and
:func:`gradient_reference` (Sobel gradients at sampled pixels, the ``reference`` of
:func:`~hnf_cli.training.finetune.finetune`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.evaluation.metrics import angle_errors_deg
from hnf_cli.operators import gradient
from hnf_cli.training.train import make_adam

__all__ = [
    "BUNDLED_IMAGES",
    "GradientReference",
    "ImageFitConfig",
    "field_gradient_image",
    "field_image",
    "fit_image_field",
    "gradient_reference",
    "interior_mask",
    "load_image",
    "pixel_centres",
    "pixel_size",
    "psnr",
    "sample_image",
    "sobel_gradient",
    "weighted_angle_error_deg",
]

BUNDLED_IMAGES: tuple[str, ...] = (
    "camera", "astronaut", "brick", "cell", "chelsea", "coffee", "coins", "grass", "gravel", "moon", "page",
    "rocket", "text",
)
"""Photographs that scikit-image ships inside its package (``skimage.data``; no
download). Colour ones are converted to grey; ``NAME-grey`` is accepted too."""

_CHUNK = 2**16


def load_image(name: str) -> np.ndarray:
    """A bundled scikit-image photograph as a float64 ``(H, W)`` grey image in [0, 1].

    ``name`` is one of :data:`BUNDLED_IMAGES`, optionally with a ``-grey`` (``-gray``)
    suffix; colour images are converted by ``skimage.color.rgb2gray`` (luminance).
    """
    import skimage.color
    import skimage.data

    base = name.removesuffix("-grey").removesuffix("-gray")
    if base not in BUNDLED_IMAGES:
        raise HnfUsageError(f"unknown image {name!r}; choose one of: {', '.join(BUNDLED_IMAGES)}")
    image = getattr(skimage.data, base)()
    if image.ndim == 3:
        image = skimage.color.rgb2gray(image[..., :3])
    elif np.issubdtype(image.dtype, np.integer):
        image = image / float(np.iinfo(image.dtype).max)
    return np.clip(np.asarray(image, dtype=np.float64), 0.0, 1.0)


def pixel_size(shape: tuple[int, int]) -> tuple[float, float]:
    """Pixel side along x and y in normalised units: ``(2 / W, 2 / H)``."""
    h, w = shape
    return 2.0 / w, 2.0 / h


def pixel_centres(shape: tuple[int, int], device: str | torch.device = "cpu") -> torch.Tensor:
    """``(H * W, 2)`` float32 pixel centres (x, y) in row-major pixel order, so that
    ``values.reshape(H, W)`` is an image."""
    h, w = shape
    xs = (2 * torch.arange(w, dtype=torch.float64) + 1) / w - 1
    ys = (2 * torch.arange(h, dtype=torch.float64) + 1) / h - 1
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([xx, yy], dim=-1).reshape(-1, 2).float().to(device)


def sample_image(image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Bilinear image values ``(N,)`` at points ``(N, 2)`` of [-1, 1]^2 (border
    clamped); exact at pixel centres. ``image`` is an ``(H, W)`` tensor."""
    grid = points.to(image.dtype).reshape(1, -1, 1, 2)
    out = torch.nn.functional.grid_sample(image[None, None], grid, mode="bilinear", padding_mode="border",
                                          align_corners=False)
    return out.reshape(-1)


def sobel_gradient(image: np.ndarray) -> np.ndarray:
    """Sobel gradient ``(H, W, 2)`` of an ``(H, W)`` image in normalised units.

    ``scipy.ndimage.sobel`` along an axis is 8 x the per-pixel derivative (central
    difference [-1, 0, 1] times smoothing [1, 2, 1]); one pixel is 2/W in x and 2/H
    in y, so d/dx = sobel_cols * W / 16 and d/dy = sobel_rows * H / 16. A linear ramp
    gives its exact slope away from the one-pixel border (where the image is padded by
    repeating its edge; see :func:`interior_mask`).
    """
    from scipy import ndimage

    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 2:
        raise HnfUsageError(f"expected a grey (H, W) image, got shape {image.shape}")
    h, w = image.shape
    gx = ndimage.sobel(image, axis=1, mode="nearest") * (w / 16.0)
    gy = ndimage.sobel(image, axis=0, mode="nearest") * (h / 16.0)
    return np.stack([gx, gy], axis=-1)


def interior_mask(shape: tuple[int, int], border: int = 1) -> np.ndarray:
    """``(H, W)`` bool mask without the ``border`` outermost pixels on each side."""
    mask = np.zeros(shape, dtype=bool)
    mask[border:shape[0] - border, border:shape[1] - border] = True
    return mask


def weighted_angle_error_deg(pred: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float:
    """The paper's image-gradient metric: mean angle (degrees) between predicted and
    reference gradients, weighted by the reference gradient's magnitude.

    Parameters
    ----------
    pred, ref : np.ndarray, shape (..., 2)
        Predicted and reference gradients (e.g. ``(H, W, 2)`` images).
    mask : np.ndarray of bool, shape (...), optional
        Pixels to use (default all). Pixels whose reference is zero weigh nothing and are
        left out; an invalid prediction (NaN, infinite or zero) counts 180 degrees.

    Returns
    -------
    float
        ``sum_i |r_i| angle(p_i, r_i) / sum_i |r_i|`` in [0, 180].
    """
    pred = np.asarray(pred, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if pred.shape != ref.shape or pred.shape[-1] != 2:
        raise HnfUsageError(f"gradients must have equal shapes (..., 2), got {pred.shape} and {ref.shape}")
    p = pred.reshape(-1, 2)
    r = ref.reshape(-1, 2)
    weight = np.linalg.norm(r, axis=1)
    keep = weight > 0
    if mask is not None:
        keep &= np.asarray(mask, dtype=bool).reshape(-1)
    if not keep.any():
        raise HnfUsageError("the reference gradient is zero on every selected pixel")
    angles = angle_errors_deg(p[keep], r[keep])
    return float(np.sum(weight[keep] * angles) / np.sum(weight[keep]))


def psnr(pred: np.ndarray, target: np.ndarray, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB: ``10 log10(peak^2 / MSE)`` (inf if equal)."""
    mse = float(np.mean((np.asarray(pred, dtype=np.float64) - np.asarray(target, dtype=np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(peak**2 / mse)


@dataclass(frozen=True)
class ImageFitConfig:
    """Settings of :func:`fit_image_field` (defaults: the paper's Adam at lr 1e-2, decayed)."""

    steps: int = 1000
    """Adam steps."""
    batch: int = 2**14
    """Random positions per step, uniform in [-1, 1]^2 (values by bilinear interpolation)."""
    lr: float = 1e-2
    """Initial learning rate (the paper's)."""
    lr_final: float = 1e-3
    """Learning rate at the last step (exponential decay)."""
    loss: str = "relative-l2"
    """``relative-l2`` (the paper's, Instant NGP's: (F - I)^2 / (F^2 + 0.01), F detached
    in the denominator) or ``mse``."""
    seed: int = 0
    """Seeds the batches."""

    def validated(self) -> ImageFitConfig:
        if self.loss not in ("relative-l2", "mse"):
            raise HnfUsageError(f"unknown image loss {self.loss!r}; choose relative-l2 or mse")
        for name in ("steps", "batch"):
            if int(getattr(self, name)) < 1:
                raise HnfUsageError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("lr", "lr_final"):
            if not getattr(self, name) > 0:
                raise HnfUsageError(f"{name} must be positive, got {getattr(self, name)}")
        return self


def fit_image_field(field: torch.nn.Module, image: np.ndarray, config: ImageFitConfig | None = None,
                    progress: Callable[[int, float], object] | None = None) -> dict[str, Any]:
    """Fit a 2D scalar field to an ``(H, W)`` image in place; return a summary.

    Each step draws ``config.batch`` uniform positions in [-1, 1]^2 (not only pixel
    centres: the field is then a continuous image, which the sample-based operators
    probe between pixels) and regresses the bilinear image value there.
    ``progress(step, loss)`` is called after each step.

    Returns
    -------
    dict
        ``config``, ``seconds``, ``steps_per_second``, ``final_loss`` (mean of the last
        10 steps), ``losses`` (every 10th step) and ``psnr`` (at the pixel centres).
    """
    config = (config or ImageFitConfig()).validated()
    device = next(field.parameters()).device
    target = torch.as_tensor(np.asarray(image), dtype=torch.float32, device=device)
    if target.ndim != 2:
        raise HnfUsageError(f"expected a grey (H, W) image, got shape {tuple(target.shape)}")
    optimizer = make_adam(list(field.parameters()), config.lr, device)
    decay = (config.lr_final / config.lr) ** (1.0 / max(config.steps - 1, 1))
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=decay)
    generator = torch.Generator(device=device).manual_seed(config.seed)
    field.train()
    losses: list[float] = []
    start = time.perf_counter()
    for step in range(config.steps):
        points = torch.rand(config.batch, 2, generator=generator, device=device) * 2 - 1
        values = sample_image(target, points)
        pred = field(points).reshape(-1)
        err = (pred - values) ** 2
        if config.loss == "relative-l2":
            err = err / (pred.detach() ** 2 + 0.01)
        loss = err.mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise HnfUsageError(f"image fitting diverged at step {step} (loss {value}); lower the learning rate")
        losses.append(value)
        if progress is not None:
            progress(step + 1, value)
    seconds = time.perf_counter() - start
    field.eval()
    return {
        "config": asdict(config),
        "seconds": seconds,
        "steps_per_second": config.steps / seconds,
        "final_loss": float(np.mean(losses[-10:])),
        "losses": losses[::10],
        "psnr": psnr(field_image(field, target.shape), image),
    }


def _device(field: Callable) -> torch.device:
    """The device of a module's parameters; the CPU for a plain callable."""
    param = next(field.parameters(), None) if isinstance(field, torch.nn.Module) else None
    return param.device if param is not None else torch.device("cpu")


@torch.no_grad()
def field_image(field: Callable[[torch.Tensor], torch.Tensor], shape: tuple[int, int]) -> np.ndarray:
    """The field's values at the pixel centres, as a float64 ``(H, W)`` image (``field``:
    a module or any callable mapping ``(N, 2)`` points to ``(N,)`` values)."""
    points = pixel_centres(shape, _device(field))
    values = torch.cat([field(points[i:i + _CHUNK]).reshape(-1) for i in range(0, len(points), _CHUNK)])
    return values.double().cpu().numpy().reshape(shape)


def field_gradient_image(field: Callable[[torch.Tensor], torch.Tensor], shape: tuple[int, int], method: str,
                         **options: Any) -> np.ndarray:
    """The field's gradient at the pixel centres, float64 ``(H, W, 2)`` (x, y), by
    :func:`hnf_cli.operators.gradient` (``method`` ``ad``, ``fd``, ``polyfit``, ...;
    ``options`` such as ``sigma``, ``h``, ``k``, ``sampler``, ``seed`` go through)."""
    points = pixel_centres(shape, _device(field))
    grad = gradient(field, points, method, **options)
    return grad.detach().double().cpu().numpy().reshape(*shape, 2)


@dataclass
class GradientReference:
    """Reference gradients at some pixels, in the form that
    :func:`~hnf_cli.training.finetune.finetune` takes as ``reference``."""

    points: torch.Tensor
    """``(N, 2)`` pixel centres."""
    normals: np.ndarray
    """``(N, 2)`` reference (Sobel) gradients there (not unit length)."""


def gradient_reference(ref: np.ndarray, count: int, seed: int = 0, mask: np.ndarray | None = None,
                       device: str | torch.device = "cpu") -> GradientReference:
    """``count`` random pixels (without replacement, seeded) among those of ``mask``
    with a non-zero reference gradient, drawn with probability proportional to its
    magnitude (so that the fine-tuning judge, an unweighted mean angle, estimates the
    weighted metric), and their ``(H, W, 2)`` reference gradients ``ref``."""
    h, w, _ = ref.shape
    flat = ref.reshape(-1, 2)
    weight = np.linalg.norm(flat, axis=1)
    if mask is not None:
        weight = weight * np.asarray(mask, dtype=bool).reshape(-1)
    candidates = np.flatnonzero(weight > 0)
    if len(candidates) == 0:
        raise HnfUsageError("the reference gradient is zero on every selected pixel")
    rng = np.random.default_rng(seed)
    prob = weight[candidates] / weight[candidates].sum()
    chosen = rng.choice(candidates, size=min(count, len(candidates)), replace=False, p=prob)
    points = pixel_centres((h, w), device)[torch.as_tensor(chosen, device=device)]
    return GradientReference(points=points, normals=flat[chosen].copy())
