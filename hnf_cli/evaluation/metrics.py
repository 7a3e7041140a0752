"""Error metrics for predicted normals and mean curvature.

Small pure functions over numpy arrays. Predicted normals are normalised
before comparison (a field's gradient need not be unit length); ground-truth
normals are normalised too, for safety.

Invalid predictions
-------------------
A predicted normal that has a NaN or infinite component, or zero length, is
*invalid*: it counts as the worst possible answer, a flipped normal
(angle 180 degrees, ``||n_hat - n|| = 2``), so it never looks better than a
real prediction. A non-finite predicted curvature has an infinite relative
error, so ``rre_mean`` and ``rre_rms`` become ``inf`` (a failed operator must not
win a sigma search); ``rre_mean_finite`` gives the mean over the valid points.
Both metric dicts report the count as ``n_invalid``.
Ground truth must be finite: a non-finite ground truth raises
:class:`~hnf_cli.errors.HnfError`.
"""

from __future__ import annotations

import numpy as np

from hnf_cli.errors import HnfError

__all__ = [
    "angle_errors_deg",
    "angular_accuracy",
    "curvature_metrics",
    "curvature_rre",
    "curvature_rre_mean",
    "invalid_normals",
    "mean_angle_deg",
    "normal_l2",
    "normal_metrics",
]


def invalid_normals(pred: np.ndarray) -> np.ndarray:
    """Mask of predicted normals that cannot be normalised.

    Parameters
    ----------
    pred : np.ndarray, shape (N, m)
        Predicted normals or gradients.

    Returns
    -------
    np.ndarray, shape (N,), bool
        True where a component is NaN or infinite, or the vector has zero length.
    """
    pred = np.asarray(pred, dtype=np.float64)
    finite = np.isfinite(pred).all(axis=1)
    nonzero = np.any(np.where(finite[:, None], pred, 0.0) != 0.0, axis=1)
    return ~(finite & nonzero)


def normal_l2(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean Euclidean distance between unit predicted and true normals.

    Parameters
    ----------
    pred : np.ndarray, shape (N, m)
        Predicted normals (any length; normalised here).
    gt : np.ndarray, shape (N, m)
        True unit normals.

    Returns
    -------
    float
        ``mean ||n_hat / |n_hat| - n||`` in ``[0, 2]``; invalid predictions count 2.
    """
    p, g, bad = _unit_pair(pred, gt)
    dist = np.linalg.norm(p - g, axis=1)
    dist[bad] = 2.0
    return float(dist.mean())


def angle_errors_deg(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Angle between predicted and true normals, per point, in degrees.

    Sign-sensitive: a flipped normal is 180 degrees. Computed as
    ``atan2(|n_hat - (n_hat . n) n|, n_hat . n)``, accurate for small angles.

    Parameters
    ----------
    pred : np.ndarray, shape (N, m)
        Predicted normals (any length).
    gt : np.ndarray, shape (N, m)
        True normals.

    Returns
    -------
    np.ndarray, shape (N,), float64, degrees in [0, 180]
        Invalid predictions give 180.
    """
    p, g, bad = _unit_pair(pred, gt)
    cos = np.einsum("ij,ij->i", p, g)
    sin = np.linalg.norm(p - cos[:, None] * g, axis=1)
    angle = np.degrees(np.arctan2(sin, cos))
    angle[bad] = 180.0
    return angle


def mean_angle_deg(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean angle error in degrees (the paper's "Ang"); see :func:`angle_errors_deg`."""
    return float(angle_errors_deg(pred, gt).mean())


def angular_accuracy(pred: np.ndarray, gt: np.ndarray, threshold_deg: float) -> float:
    """Percentage of points whose angle error is below a threshold (AA@threshold).

    Parameters
    ----------
    pred, gt : np.ndarray, shape (N, m)
        Predicted and true normals.
    threshold_deg : float
        Threshold in degrees (strict: an error equal to it does not count).

    Returns
    -------
    float
        Percentage in [0, 100].
    """
    return float(100.0 * np.mean(angle_errors_deg(pred, gt) < threshold_deg))


def normal_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float | int]:
    """All normal metrics of the paper at once.

    Parameters
    ----------
    pred, gt : np.ndarray, shape (N, m)
        Predicted and true normals.

    Returns
    -------
    dict
        ``l2`` (mean distance of unit normals), ``ang_deg`` (mean angle,
        degrees), ``aa1`` and ``aa2`` (percent under 1 and 2 degrees),
        ``median_ang_deg``, ``n`` (points) and ``n_invalid`` (predictions
        counted as flipped, see the module docstring).
    """
    p, g, bad = _unit_pair(pred, gt)
    cos = np.einsum("ij,ij->i", p, g)
    sin = np.linalg.norm(p - cos[:, None] * g, axis=1)
    angle = np.degrees(np.arctan2(sin, cos))
    angle[bad] = 180.0
    dist = np.linalg.norm(p - g, axis=1)
    dist[bad] = 2.0
    return {
        "l2": float(dist.mean()),
        "ang_deg": float(angle.mean()),
        "aa1": float(100.0 * np.mean(angle < 1.0)),
        "aa2": float(100.0 * np.mean(angle < 2.0)),
        "median_ang_deg": float(np.median(angle)),
        "n": int(len(angle)),
        "n_invalid": int(bad.sum()),
    }


def curvature_rre(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Relative curvature error per point (PCPNet): ``|k_hat - k| / max(|k|, 1)``.

    Parameters
    ----------
    pred : np.ndarray, shape (N,)
        Predicted curvature (same unit and sign convention as ``gt``).
    gt : np.ndarray, shape (N,)
        True curvature.

    Returns
    -------
    np.ndarray, shape (N,), float64
        Non-negative errors; ``inf`` where the prediction is not finite.
    """
    p, g = _curvature_pair(pred, gt)
    with np.errstate(invalid="ignore", over="ignore"):
        err = np.abs(p - g) / np.maximum(np.abs(g), 1.0)
    err[~np.isfinite(p)] = np.inf
    return err


def curvature_rre_mean(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean of :func:`curvature_rre` (``inf`` if any prediction is not finite)."""
    return float(curvature_rre(pred, gt).mean())


def curvature_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float | int]:
    """Curvature metrics.

    Parameters
    ----------
    pred, gt : np.ndarray, shape (N,)
        Predicted and true mean curvature.

    Returns
    -------
    dict
        ``rre_mean``: the mean of the per-point RRE (the figure hnf reports);
        ``rre_rms``: its root mean square (what the authors' code reported);
        ``rre_median``; ``rre_mean_finite``: the mean over finite predictions
        only (NaN if there are none); ``n``; ``n_invalid``: non-finite
        predictions, which make ``rre_mean`` and ``rre_rms`` infinite.
    """
    err = curvature_rre(pred, gt)
    finite = np.isfinite(err)
    return {
        "rre_mean": float(err.mean()),
        "rre_rms": float(np.sqrt(np.mean(err**2))),
        "rre_median": float(np.median(err)),
        "rre_mean_finite": float(err[finite].mean()) if finite.any() else float("nan"),
        "n": int(len(err)),
        "n_invalid": int((~finite).sum()),
    }


# --------------------------------------------------------------------------- helpers


def _unit_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.ndim != 2 or p.shape != g.shape or p.shape[0] == 0:
        raise HnfError(
            f"normals to compare have shapes {p.shape} and {g.shape}; expected two equal (N, m) "
            "with N > 0 (one row per query point)"
        )
    g_len = np.linalg.norm(g, axis=1)
    if not (np.isfinite(g).all() and (g_len > 0).all()):
        raise HnfError("ground-truth normals hold NaN, infinite or zero vectors; recompute them")
    bad = invalid_normals(p)
    safe = np.where(bad[:, None], g, p)
    # scale first so huge but finite gradients do not overflow the norm
    safe = safe / np.max(np.abs(safe), axis=1, keepdims=True)
    p_unit = safe / np.linalg.norm(safe, axis=1, keepdims=True)
    return p_unit, g / g_len[:, None], bad


def _curvature_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.ndim != 1 or p.shape != g.shape or p.shape[0] == 0:
        raise HnfError(f"curvatures to compare have shapes {p.shape} and {g.shape}; expected two equal (N,) with N > 0")
    if not np.isfinite(g).all():
        raise HnfError("ground-truth curvature holds NaN or infinite values; recompute it")
    return p, g
