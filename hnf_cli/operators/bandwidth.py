"""Choosing the fit's sigma from field evaluations alone (``--sigma auto`` / ``adaptive``).

The criterion: quasi-optimality across a geometric ladder
----------------------------------------------------------
A hybrid field is ``f = s + e``: a smooth signed distance ``s`` plus grid-scale noise
``e`` (hash collisions, the interpolation's kinks).  With Gaussian samples the linear
fit's gradient at scale ``sigma`` estimates ``grad(G_sigma * f)`` (Stein's lemma), so its
error against ``grad s`` has two parts:

* bias ``b(sigma) ~ sigma^2 / 2 * grad(lap s)``: grows like ``sigma^2``;
* noise ``v(sigma)``: the smoothed grid noise ``grad(G_sigma * e)`` plus the fit's
  sampling noise ``~ rms residual / (sigma sqrt(k))``; it falls with ``sigma``.

Neither part can be measured alone without the true surface, but their *change* between
neighbouring scales can: on the ladder ``sigma_j = sigma_0 q^j`` (``q = sqrt 2``) the
fits use the same random offsets (common random numbers, one seed), and

    D(sigma_j) = mean over surface points of angle(n(sigma_j), n(sigma_{j+1}))

is ``~ (q^beta - 1) b(sigma_j) + (1 - q^-p) v(sigma_j)`` for ``b ~ sigma^beta``,
``v ~ sigma^-p``: large at small sigma (noise), large at large sigma (bias) and smallest
where the two balance -- the *quasi-optimality criterion* of regularisation theory
(Tikhonov & Glasko), used here because it needs no noise level (Lepski's method does: it
trusts the smallest scale, which on a hybrid field is the noisy, confidently wrong
autodiff regime; held-out cross-validation predicts the field's values, noise included,
so it also prefers tiny sigma).

The minimiser of ``D`` is not the error's: the two parts enter ``D`` with different
weights.  For normals (rule ``plug-in``) the two power laws are fitted to ``D`` right of
its noise peak (four parameters in log space), which gives both weights, and the sum
``b + v`` they imply is minimised: the exponents come from the field, nothing is
calibrated.  Measured on the bunny's and the torus's default fields it lands within 15 % of
the oracle sigma where ``argmin D`` is 40 % (torus: 4 %) below it.  For curvature the
fit is poorly conditioned (``D`` is flat over a decade on real fields) and the rule is
``shift``: ``sigma* = CURVATURE_SHIFT * argmin D``, the constant chosen on the bunny alone
(:data:`CURVATURE_SHIFT`; ``benchmarks/bench_sigma.py`` reports the other shapes).  The
argmin is refined by a parabola through the smallest ``D`` and its neighbours in
``(log sigma, log D)``; if the power-law fit fails, normals fall back to
``NORMALS_SHIFT * argmin D``.

For curvature the same criterion reads the quadratic fit's mean curvature:
``D = mean |H(sigma_j) - H(sigma_{j+1})|``.

Where the smallest ``D`` is at an end of the ladder the criterion has no minimum in the
searched range: the choice is that end, with a warning in the result.

Per point (``adaptive``) each selection point's ``D`` curve is averaged over its
:data:`NEIGHBOURS` nearest selection points (one point's curve is too noisy) and
minimised; a query point takes the geometric mean of the choices of its nearest
selection points.

Cost: the selection runs on :attr:`SigmaSearch.points` points of the zero level set
(512 by default, 1024 for adaptive) at each ladder value, so about ``15 * 512 * k`` field
evaluations -- 12 % of ``hnf normals --n 65536``'s fit; the result is cached per
checkpoint sha256 and settings (:func:`cached_select_sigma`).

Units: sigma in the field's coordinates (a checkpoint's normalised frame); the ladder
is given in those units, and :func:`select_sigma` scales nothing else, so a field on
another domain only needs a ladder that covers its scales.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError

Field = Callable[[torch.Tensor], torch.Tensor]

__all__ = ["CURVATURE_SHIFT", "NORMALS_SHIFT", "SigmaChoice", "SigmaSearch", "cached_select_sigma",
           "parse_sigma", "select_sigma", "sigma_cache_dir"]

SELECTION_VERSION = 2
"""Bump when the criterion changes, so cached choices are recomputed."""
NORMALS_SHIFT = 1.72
"""``sigma* / argmin D`` for normals when the plug-in fit fails: the bunny's default field (oracle 0.0086
of a fine ground-truth sweep / argmin 0.0050 at the default settings)."""
CURVATURE_SHIFT = 0.63
"""``sigma* / argmin D`` for mean curvature: calibrated on the bunny alone (oracle 0.0083 / argmin 0.0131)."""
NEIGHBOURS = 16
"""Selection points whose criterion curves are averaged per point (adaptive)."""
SIGMA_MODES = ("auto", "adaptive")


def parse_sigma(text: str | float, name: str = "--sigma") -> float | str:
    """``"auto"`` / ``"adaptive"`` or a positive number; usage error otherwise.

    >>> parse_sigma("2e-3"), parse_sigma("AUTO")
    (0.002, 'auto')
    """
    if isinstance(text, str) and text.strip().lower() in SIGMA_MODES:
        return text.strip().lower()
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise HnfUsageError(f"{name} must be a positive number, auto or adaptive, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise HnfUsageError(f"{name} must be a positive number, auto or adaptive, got {text!r}")
    return value


@dataclass(frozen=True)
class SigmaSearch:
    """Settings of the search (lengths in the field's coordinates)."""

    target: str = "normals"
    """``normals`` (linear or quadratic fit's normals) or ``curvature`` (quadratic fit's mean curvature)."""
    low: float | None = None
    """Smallest ladder value (default 5e-4 for normals, 1e-3 for curvature)."""
    high: float | None = None
    """Largest ladder value (default 6.4e-2 normals, 1.28e-1 curvature)."""
    ratio: float = math.sqrt(2.0)
    """Ratio q of neighbouring ladder values."""
    points: int = 512
    """Zero-level-set points the criterion is averaged over."""
    k: int = 256
    sampler: str = "iid"
    degree: int = 1
    """Degree of the normals fit (curvature always fits degree 2)."""
    method: str = "polyfit"
    """The sigma operator whose normals are compared (polyfit or gad)."""
    seed: int = 0
    shift: float | None = None
    """``sigma* / argmin D`` (default :data:`NORMALS_SHIFT` / :data:`CURVATURE_SHIFT`)."""
    per_point: bool = False
    """Also keep each selection point's choice (for adaptive)."""
    rule: str | None = None
    """``plug-in`` (the error implied by D's fitted power laws; default for normals) or ``shift``
    (``shift * argmin D``; default for curvature)."""

    def resolved(self) -> SigmaSearch:
        """The settings with defaults filled in, checked."""
        if self.target not in ("normals", "curvature"):
            raise HnfUsageError(f"unknown sigma target {self.target!r}; choose normals or curvature")
        curv = self.target == "curvature"
        low = self.low if self.low is not None else (1e-3 if curv else 5e-4)
        high = self.high if self.high is not None else (1.28e-1 if curv else 6.4e-2)
        shift = self.shift if self.shift is not None else (CURVATURE_SHIFT if curv else NORMALS_SHIFT)
        if not (0 < low < high and math.isfinite(high)) or not self.ratio > 1 or high / low < self.ratio ** 2:
            raise HnfUsageError(f"the sigma ladder needs 0 < low < high with at least 3 values, got {low}..{high}")
        if self.points < 8:
            raise HnfUsageError(f"the sigma search needs at least 8 points, got {self.points}")
        rule = self.rule if self.rule is not None else ("shift" if curv else "plug-in")
        if rule not in ("plug-in", "shift"):
            raise HnfUsageError(f"unknown sigma rule {rule!r}; choose plug-in or shift")
        return SigmaSearch(self.target, low, high, self.ratio, self.points, self.k, self.sampler, self.degree,
                           self.method, self.seed, shift, self.per_point, rule)

    def ladder(self) -> list[float]:
        """The sigma values, geometric from ``low`` to at most ``high``."""
        s = self.resolved()
        count = int(math.floor(math.log(s.high / s.low) / math.log(s.ratio) + 1e-9)) + 1
        return [min(s.low * s.ratio**j, s.high) for j in range(count)]


@dataclass
class SigmaChoice:
    """What :func:`select_sigma` chose and why."""

    sigma: float
    """The chosen sigma (field coordinates)."""
    target: str
    ladder: list[float]
    """The sigma values fitted."""
    criterion: list[float]
    """``D`` at the geometric midpoints of neighbouring ladder values (len(ladder) - 1)."""
    midpoints: list[float]
    argmin: float
    """Minimiser of ``D`` (before the shift)."""
    shift: float
    at_bracket_end: bool = False
    warnings: list[str] = dc_field(default_factory=list)
    points: np.ndarray | None = None
    """``(M, m)`` selection points (adaptive)."""
    point_sigma: np.ndarray | None = None
    """``(M,)`` each selection point's choice (adaptive)."""
    seconds: float = 0.0
    cached: bool = False
    rule: str = "shift"
    """How sigma followed from the curve: ``plug-in`` or ``shift`` (see :class:`SigmaSearch`)."""

    def report(self) -> dict[str, Any]:
        """JSON-ready summary (no per-point arrays; ``seconds`` is the original search's, also when
        the choice came from the cache, so the same inputs give the same report)."""
        out = {"sigma": self.sigma, "target": self.target, "criterion_name": _criterion_name(self.target),
               "argmin": self.argmin, "rule": self.rule, "shift": self.shift, "at_bracket_end": self.at_bracket_end,
               "curve": [{"sigma": s, "criterion": d} for s, d in zip(self.midpoints, self.criterion)],
               "ladder": self.ladder, "warnings": self.warnings, "seconds": self.seconds}
        if self.point_sigma is not None:
            ps = self.point_sigma
            out["point_sigma"] = {"min": float(ps.min()), "median": float(np.median(ps)), "max": float(ps.max())}
        return out


def _criterion_name(target: str) -> str:
    return ("mean angle (deg) between normals at neighbouring sigma" if target == "normals"
            else "mean |H(sigma_j) - H(sigma_j+1)| (1 / length, field frame)")


def _selection_points(field: Field, count: int, dim: int, seed: int, device: torch.device) -> torch.Tensor:
    from hnf_cli.geometry.level_set import sample_zero_level_set

    try:
        return sample_zero_level_set(field, count, dim=dim, seed=seed, device=device)
    except HnfError as exc:
        raise HnfError(f"--sigma auto needs the field's zero level set, but {exc}") from None


def _ladder_values(field: Field, pts: torch.Tensor, s: SigmaSearch, ladder: list[float]) -> list[torch.Tensor]:
    """Per ladder value: unit normals (M, m) or mean curvature (M,)."""
    from hnf_cli.operators.dispatch import curvature, gradient

    out = []
    for sigma in ladder:
        if s.target == "normals":
            g = gradient(field, pts, s.method, sigma=sigma, k=s.k, sampler=s.sampler, seed=s.seed, degree=s.degree)
            out.append(torch.nn.functional.normalize(g.double(), dim=-1))
        else:
            h, _ = curvature(field, pts, "mean", "polyfit", sigma=sigma, k=s.k, sampler=s.sampler, seed=s.seed)
            out.append(h.double())
    return out


def _differences(values: list[torch.Tensor], target: str) -> np.ndarray:
    """``(L - 1, M)`` per-point change between neighbouring ladder values."""
    rows = []
    for a, b in zip(values[:-1], values[1:]):
        if target == "normals":
            cos = (a * b).sum(-1).clamp(-1, 1)
            rows.append(torch.rad2deg(torch.arccos(cos)))
        else:
            rows.append((a - b).abs())
    d = torch.stack(rows).cpu().numpy()
    return np.where(np.isfinite(d), d, np.nan)


def _search_range(curve: np.ndarray) -> tuple[int, int]:
    """``(peak, r)``: the criterion's noise peak and the start of its rising bias tail."""
    finite = np.isfinite(curve)
    low = np.where(finite, curve, np.inf)
    r = len(low) - 1
    while r > 0 and low[r - 1] < low[r]:
        r -= 1
    return int(np.argmax(np.where(finite, curve, -np.inf)[: r + 1])), r


def _plug_in(mid: np.ndarray, curve: np.ndarray, q: float) -> float | None:
    """The sigma minimising the error the criterion's shape implies (normals), or None.

    Right of the noise peak, ``D = a sigma^beta + c sigma^-p`` is fitted in log space
    (four parameters, least squares; beta in [0.5, 4], p in [0.05, 8]); the bias is then
    ``a sigma^beta / (q^beta - 1)`` and the noise ``c sigma^-p / (1 - q^-p)``, and their
    sum is minimised. The exponents come from the field itself, so no shift is calibrated.
    """
    from scipy.optimize import least_squares

    peak, end = _search_range(curve)
    keep = [i for i in range(peak, len(curve)) if np.isfinite(curve[i]) and curve[i] > 0]
    if len(keep) < 5 or end <= peak:
        return None
    x = np.log(mid[keep])
    x0 = x.mean()
    y = np.log(curve[keep])

    def model(theta: np.ndarray, xs: np.ndarray) -> np.ndarray:
        la, beta, lc, p = theta
        return np.logaddexp(la + beta * (xs - x0), lc - p * (xs - x0))

    try:
        fit = least_squares(lambda t: model(t, x) - y, x0=[y.min(), 2.0, y.min(), 1.0],
                            bounds=([-50, 0.5, -50, 0.05], [50, 4.0, 50, 8.0]))
    except (ValueError, np.linalg.LinAlgError):
        return None
    if not fit.success:
        return None
    la, beta, lc, p = fit.x
    grid = np.linspace(x[0], x[-1], 400)
    error = np.exp(la + beta * (grid - x0)) / (q**beta - 1) + np.exp(lc - p * (grid - x0)) / (1 - q**-p)
    return float(np.exp(grid[int(np.argmin(error))]))


def _search_index(high: np.ndarray, low: np.ndarray) -> int:
    """Index of the criterion's minimum between its noise peak and its bias tail.

    The bias tail is the run of increasing values at the large-sigma end; the noise peak
    is the largest value before it. Below a field's finest feature scale the field is
    locally smooth (trilinear cells, ReLU pieces), so ``D`` also falls towards sigma -> 0
    although the error there is the noisy autodiff one: the minimum is searched right of
    that peak only (on a field whose ``D`` falls from the ladder's start, it is the global
    minimum).
    """
    r = len(low) - 1
    while r > 0 and low[r - 1] < low[r]:
        r -= 1
    peak = int(np.argmax(high[: r + 1]))
    return peak + int(np.argmin(low[peak : r + 1]))


def _refined_argmin(mid: np.ndarray, curve: np.ndarray) -> tuple[float, bool]:
    """Minimiser of ``curve`` over ``mid`` (vertex of the parabola through the smallest value and
    its two neighbours in ``(log sigma, log D)``, kept within half a step), and whether it is at an end."""
    finite = np.isfinite(curve)
    if not finite.any():
        return float(mid[len(mid) // 2]), True
    c = np.where(finite, curve, np.inf)
    j = _search_index(np.where(finite, curve, -np.inf), c)
    if j == 0 or j == len(c) - 1:
        return float(mid[j]), True
    x = np.log(mid[j - 1 : j + 2])
    y = np.log(np.maximum(c[j - 1 : j + 2], 1e-300))
    denom = y[0] - 2 * y[1] + y[2]
    if not np.isfinite(denom) or denom <= 0:
        return float(mid[j]), False
    half = (x[2] - x[1]) / 2
    step = half * (y[0] - y[2]) / denom
    return float(np.exp(x[1] + np.clip(step, -half, half))), False


def _choose(mid: np.ndarray, curve: np.ndarray, ladder: list[float], s: SigmaSearch) -> tuple[float, float, bool]:
    """``(sigma, argmin D, at the bracket's end)`` by the rule of ``s`` (plug-in or shift)."""
    argmin, at_end = _refined_argmin(mid, curve)
    if at_end:
        return (ladder[0] if argmin <= mid[0] else ladder[-1]), argmin, True
    value = _plug_in(mid, curve, s.ratio) if s.rule == "plug-in" else None
    if value is None:
        value = s.shift * argmin
    return float(np.clip(value, ladder[0], ladder[-1])), argmin, False


def select_sigma(field: Field, points: torch.Tensor | None = None, options: SigmaSearch | None = None, *,
                 dim: int = 3, device: str | torch.device = "cpu") -> SigmaChoice:
    """Choose sigma for ``field`` by the quasi-optimality criterion (module docstring).

    Parameters
    ----------
    field
        Scalar field ``(M, m) -> (M,)``, a signed distance with noise.
    points
        ``(M, m)`` surface points to average over; None: ``options.points`` points of the
        zero level set (HnfError when the field has none in [-1, 1]^m).
    options
        :class:`SigmaSearch`.

    Returns
    -------
    SigmaChoice

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators.bandwidth import SigmaSearch, select_sigma
    >>> wobbly = lambda x: x.norm(dim=-1) - 0.5 + 1e-4 * torch.sin(400 * x).sum(-1)
    >>> choice = select_sigma(wobbly, options=SigmaSearch(points=64, k=64))
    >>> 1e-3 < choice.sigma < 6.4e-2
    True
    """
    import time

    started = time.perf_counter()
    s = (options or SigmaSearch()).resolved()
    if points is None:
        points = _selection_points(field, s.points, dim, s.seed, torch.device(device))
    ladder = s.ladder()
    diffs = _differences(_ladder_values(field, points, s, ladder), s.target)
    mid = np.sqrt(np.asarray(ladder[:-1]) * np.asarray(ladder[1:]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        curve = np.nanmean(diffs, axis=1)
    sigma, argmin, at_end = _choose(mid, curve, ladder, s)
    notes = []
    if at_end:
        notes.append(f"the sigma criterion has no minimum in [{ladder[0]:.3g}, {ladder[-1]:.3g}]; using the "
                     f"bracket's end {sigma:.3g}")
    choice = SigmaChoice(sigma=float(sigma), target=s.target, ladder=ladder, criterion=[float(c) for c in curve],
                         midpoints=[float(v) for v in mid], argmin=argmin, shift=float(s.shift),
                         at_bracket_end=at_end, warnings=notes, rule=s.rule)
    if s.per_point:
        choice.points = points.detach().double().cpu().numpy()
        choice.point_sigma = _per_point_choice(choice.points, diffs, mid, ladder, s, sigma)
    choice.seconds = time.perf_counter() - started
    return choice


def _per_point_choice(pts: np.ndarray, diffs: np.ndarray, mid: np.ndarray, ladder: list[float], s: SigmaSearch,
                      fallback: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    neighbours = min(NEIGHBOURS, len(pts))
    _, idx = cKDTree(pts).query(pts, k=neighbours)
    idx = idx.reshape(len(pts), -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        local = np.nanmean(diffs[:, idx], axis=2)  # (L - 1, M)
    out = np.empty(len(pts))
    for i in range(len(pts)):
        value = _choose(mid, local[:, i], ladder, s)[0]
        out[i] = value if np.isfinite(value) else fallback
    return out


def sigma_at(choice: SigmaChoice, points: torch.Tensor, neighbours: int = 8) -> torch.Tensor:
    """Per-query sigma ``(N,)``: geometric mean of the nearest selection points' choices."""
    from scipy.spatial import cKDTree

    if choice.points is None or choice.point_sigma is None:
        raise HnfUsageError("this sigma choice has no per-point values (search with per_point=True)")
    q = points.detach().double().cpu().numpy()
    nb = min(neighbours, len(choice.points))
    _, idx = cKDTree(choice.points).query(q, k=nb)
    idx = idx.reshape(len(q), -1)
    log_s = np.log(choice.point_sigma)[idx].mean(axis=1)
    return torch.from_numpy(np.exp(log_s)).to(points.device)


# --------------------------------------------------------------------------- cache


def sigma_cache_dir() -> Path:
    """Folder of cached choices: ``sigma`` under the hnf cache root
    (:func:`hnf_cli.io.cache.cache_root`), beside the ground-truth cache."""
    from hnf_cli.io.cache import cache_root

    return cache_root() / "sigma"


def _to_json(choice: SigmaChoice) -> dict[str, Any]:
    data = asdict(choice)
    for key in ("points", "point_sigma"):
        value = getattr(choice, key)
        data[key] = None if value is None else value.tolist()
    return data


def _from_json(data: dict[str, Any]) -> SigmaChoice:
    choice = SigmaChoice(**{k: v for k, v in data.items() if k not in ("points", "point_sigma")})
    for key in ("points", "point_sigma"):
        if data.get(key) is not None:
            setattr(choice, key, np.asarray(data[key], dtype=np.float64))
    choice.cached = True
    return choice


def cached_select_sigma(field: Field, sha256: str, options: SigmaSearch | None = None, *, dim: int = 3,
                        device: str | torch.device = "cpu", cache_dir: str | Path | None = None) -> SigmaChoice:
    """:func:`select_sigma` on the field's own zero level set, cached per checkpoint sha256 and settings.

    The cache file is JSON (never unpickled); an unreadable one is recomputed and a folder
    that cannot be written only warns.
    """
    from hnf_cli.io.atomic import atomic_output

    s = (options or SigmaSearch()).resolved()
    settings = {**asdict(s), "dim": dim, "version": SELECTION_VERSION}
    key = hashlib.sha256(json.dumps([sha256, settings], sort_keys=True).encode()).hexdigest()[:32]
    folder = Path(cache_dir).expanduser() if cache_dir is not None else sigma_cache_dir()
    path = folder / f"{key}.json"
    if path.is_file():
        try:
            data = json.loads(path.read_text())
            if data.get("settings") == settings and data.get("checkpoint_sha256") == sha256:
                return _from_json(data["choice"])
        except (OSError, ValueError, TypeError, KeyError):
            pass
    choice = select_sigma(field, None, s, dim=dim, device=device)
    try:
        os.makedirs(folder, exist_ok=True)
        with atomic_output(path, force=True) as tmp:
            Path(tmp).write_text(json.dumps({"checkpoint_sha256": sha256, "settings": settings,
                                             "choice": _to_json(choice)}))
    except OSError as exc:
        warnings.warn(f"could not cache the sigma choice in {folder}: {exc}", stacklevel=2)
    return choice
