"""The one registry of derivative operators ("methods") and the checks of their settings.

Each :class:`Method` says what an operator is called on the command line, how it is
labelled in reports and pictures, which length parameter it takes (``sigma`` for the
sampling operators, ``h`` for finite differences, none for autodiff) with its default
in the normalised frame, and what it computes (normals, curvature). The dispatchers
(:func:`hnf_cli.operators.gradient`, :func:`hnf_cli.operators.curvature`), the CLI's
help texts, ``evaluate``, ``sweep-sigma`` and ``render`` all read it.

Lengths: operators accept any finite positive length (their fields may live at any
scale); jobs on a checkpoint's field, whose normalised frame is [-1, 1]^m, check them
with :func:`check_length` (at least :data:`MIN_LENGTH`, at most the domain's half-width).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from hnf_cli.errors import HnfUsageError

__all__ = [
    "CURVATURE_METHODS",
    "DEGREES",
    "GRADIENT_METHODS",
    "MESH_CURVATURE_METHODS",
    "METHODS",
    "MIN_LENGTH",
    "NORMAL_METHODS",
    "OperatorOptions",
    "SWEPT_NORMAL_METHODS",
    "Method",
    "check_degree",
    "check_fit_k",
    "check_length",
    "FIT_SAMPLES",
    "PAPER_SAMPLES",
    "fit_samples",
    "method_help",
    "parse_methods",
]


@dataclass(frozen=True)
class Method:
    """One derivative operator as the CLI and the reports name it."""

    name: str
    """Command-line name, e.g. ``"sfd256"``."""
    label: str
    """Label in pictures and tables, e.g. ``"SFD256"``."""
    description: str
    """What it is, for help texts, e.g. ``"stochastic FD"``."""
    parameter: str | None
    """Its length parameter, ``"sigma"`` or ``"h"`` (normalised frame), or None (autodiff)."""
    default: float | None
    """Default length for normals (None without a parameter)."""
    operator: str = ""
    """The :func:`~hnf_cli.operators.gradient` method it runs (default: ``name``)."""
    samples: int = 1
    """Random directions averaged (``sfd`` variants)."""
    curvature: bool = False
    """Whether :func:`~hnf_cli.operators.curvature` computes curvature with it."""
    curvature_default: float | None = None
    """Default length for curvature (methods compared on a mesh's mean curvature)."""

    @property
    def base(self) -> str:
        """The gradient operator behind this method."""
        return self.operator or self.name


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("ad", "AD", "autodiff", None, None, curvature=True),
    Method("fd", "FD", "central differences", "h", 2 / 128, curvature=True, curvature_default=2 / 64),
    Method("gad", "GAD", "Gaussian-averaged AD", "sigma", 5e-3),
    Method("sfd", "SFD", "stochastic FD", "h", 2 / 128),
    Method("sfd256", "SFD256", "SFD averaged over 256 directions", "h", 2 / 128, operator="sfd", samples=256),
    Method("polyfit", "polyfit", "local polynomial fit", "sigma", 1e-2, curvature=True, curvature_default=1e-2),
)}
"""Every operator, in the order reports list them."""

NORMAL_METHODS: tuple[str, ...] = tuple(METHODS)
"""Normal operators of ``evaluate`` and ``render``; ``sfd256`` is SFD averaged over 256 directions."""
GRADIENT_METHODS: frozenset[str] = frozenset(m.name for m in METHODS.values() if m.base == m.name)
"""Methods accepted by :func:`~hnf_cli.operators.gradient` (and ``hnf normals``)."""
CURVATURE_METHODS: tuple[str, ...] = ("polyfit", "fd", "ad")
"""Methods accepted by :func:`~hnf_cli.operators.curvature` (AD only makes sense on smooth fields)."""
MESH_CURVATURE_METHODS: tuple[str, ...] = tuple(m.name for m in METHODS.values() if m.curvature_default is not None)
"""Mean-curvature operators compared against a mesh (AD curvature is ~0 on ReLU hybrid fields)."""
SWEPT_NORMAL_METHODS: tuple[str, ...] = ("polyfit", "fd", "gad", "sfd256")
"""Normal operators whose length ``sweep-sigma`` searches."""
DEGREES: tuple[int, ...] = (1, 2)
"""Polynomial degrees of the fit (1 linear as in the paper, 2 quadratic)."""

assert set(CURVATURE_METHODS) == {m.name for m in METHODS.values() if m.curvature}
assert all(METHODS[m].parameter for m in SWEPT_NORMAL_METHODS)

PAPER_SAMPLES: tuple[str, int] = ("iid", 256)
"""The paper's samples: i.i.d. Gaussian offsets, k = 256 (``--sampler iid --k 256``; hnf's
default before 2026-12-19, and still that of ``--sigma auto``'s search)."""

FIT_SAMPLES: dict[str, tuple[str, int]] = {"linear": ("sobol-antithetic", 128), "quadratic": ("sobol", 256),
                                           "gad": ("sobol", 256)}
"""Default (sampler, k) of each sampling operator: the linear fit (normals), the quadratic fit
(curvature, ``--degree 2`` normals) and GAD. Chosen by ``benchmarks/bench_frontier.py`` on four
calibration shapes that hnf's reports do not use (box, capsule, thin torus, bumpy sphere;
seed-1 points): the linear fit's error with antithetic Sobol pairs at k = 128 is 0.88x that of
i.i.d. samples at k = 256 (geometric mean; worst shape 0.96x) for half the evaluations; the
quadratic fit needs its k = 256 (at 128 every sampler is worse than i.i.d. 256) and Sobol
samples give 0.92x (worst 0.94x); GAD's error is the autodiff noise it averages, which no
design reduces faster than 1 / sqrt(k): Sobol at k = 256 gives 0.98x (worst 0.99x), every
sampler at 128 1.24-1.27x. Figures in docs/benchmarks.md (``make bench-frontier``)."""


def fit_samples(operator: str, sampler: str | None = None, k: int | None = None) -> tuple[str, int]:
    """``(sampler, k)`` of a sampling operator (``linear``, ``quadratic`` or ``gad``): the given
    ones, else :data:`FIT_SAMPLES`'s (``sobol`` instead of ``sobol-antithetic`` for an odd k).

    >>> fit_samples("linear")
    ('sobol-antithetic', 128)
    >>> fit_samples("quadratic", k=512)
    ('sobol', 512)
    """
    default_sampler, default_k = FIT_SAMPLES[operator]
    if sampler is None and k is not None and k % 2 and default_sampler.endswith("antithetic"):
        default_sampler = "sobol"  # pairs need an even k: an odd one given alone gets plain Sobol samples
    return (default_sampler if sampler is None else sampler), (default_k if k is None else k)


@dataclass(frozen=True)
class OperatorOptions:
    """How to differentiate: method and its parameters (lengths in the normalised frame)."""

    method: str = "polyfit"
    """polyfit | ad | fd | gad | sfd (normals); polyfit | fd | ad (curvature)."""
    sigma: float = METHODS["polyfit"].default
    """Std of the Gaussian samples (polyfit, gad), normalised units."""
    h: float = METHODS["fd"].default
    """Finite-difference step (fd, sfd), normalised units."""
    k: int | None = None
    """Samples per query (polyfit, gad); None: the operator's default (:data:`FIT_SAMPLES`)."""
    sampler: str | None = None
    """iid | sobol | shared | antithetic | sobol-antithetic | spherical; None: the operator's default."""
    degree: int = 1
    """Polynomial degree of the normals fit (1 linear, 2 quadratic)."""
    samples: int = 1
    """Random directions averaged by sfd (256 gives SFD_256)."""
    seed: int = 0
    chunk: int | None = None
    max_memory_mb: float | None = None
    sigma_mode: str = "fixed"
    """fixed (``sigma`` as given), auto (one sigma chosen per field and target) or adaptive (one per
    point); see :mod:`hnf_cli.operators.bandwidth`. The jobs replace ``sigma`` by the choice."""
    reference: str | None = None
    """With ``sigma_mode`` auto: choose sigma against this reference (a point cloud or mesh file,
    or ``source``: the training mesh; :mod:`hnf_cli.operators.reference_sigma`)."""

    def resolved(self, operator: str | None = None) -> OperatorOptions:
        """These options with ``sampler`` and ``k`` filled in for ``operator`` (``linear``,
        ``quadratic`` or ``gad``; default: the fit of ``method`` and ``degree``), as reports and
        files record them."""
        from dataclasses import replace

        if operator is None:
            operator = "gad" if self.method == "gad" else ("quadratic" if self.degree == 2 else "linear")
        sampler, k = fit_samples(operator, self.sampler, self.k)
        return replace(self, sampler=sampler, k=k)

    def to_attrs(self) -> dict[str, Any]:
        return {k: ("none" if v is None else v) for k, v in asdict(self).items()}

    def gradient_options(self) -> dict[str, Any]:
        """Keywords of :func:`~hnf_cli.operators.gradient` (it ignores what ``method`` does not use)."""
        return {"method": self.method, "sigma": self.sigma, "h": self.h, "k": self.k, "sampler": self.sampler,
                "seed": self.seed, "degree": self.degree, "samples": self.samples, "chunk": self.chunk,
                "max_memory_mb": self.max_memory_mb}

    def curvature_options(self) -> dict[str, Any]:
        """Keywords of :func:`~hnf_cli.operators.curvature` (no degree: its fit is quadratic)."""
        return {"method": self.method, "sigma": self.sigma, "h": self.h, "k": self.k, "sampler": self.sampler,
                "seed": self.seed, "chunk": self.chunk, "max_memory_mb": self.max_memory_mb}



MIN_LENGTH = 1e-6
"""Smallest accepted sigma / h (normalised frame): below it the field's float32 coordinates
no longer resolve the samples (measured: FD and the fit return zero gradients at 1e-8)."""


def method_help(names: tuple[str, ...] | list[str]) -> str:
    """``"polyfit (local polynomial fit), ad (autodiff), ..."`` for a help text."""
    return ", ".join(f"{name} ({METHODS[name].description})" for name in names)


def parse_methods(text: str, allowed: tuple[str, ...] = NORMAL_METHODS) -> list[str]:
    """``"ad,fd,polyfit"`` -> ``["ad", "fd", "polyfit"]``; refuses unknown names."""
    methods = [m.strip().lower() for m in text.split(",") if m.strip()]
    unknown = [m for m in methods if m not in allowed]
    if unknown or not methods:
        raise HnfUsageError(f"unknown method(s) {', '.join(unknown) or '(none given)'}; "
                            f"choose from {', '.join(allowed)}")
    return list(dict.fromkeys(methods))


def check_length(name: str, value: float, upper: float = 1.0) -> float:
    """A sigma or h in the normalised frame: finite, in [MIN_LENGTH, upper] (usage error otherwise).

    ``upper`` is 1 (the domain's half-width) for `normals`, `curvature` and `render`;
    `evaluate` allows the largest value `sweep-sigma` can choose, so a sweep's result always
    feeds it.
    """
    if not (value > 0 and math.isfinite(value)):
        raise HnfUsageError(f"{name} must be a positive number, got {value}")
    if value > upper:
        raise HnfUsageError(f"{name} {value} is wider than {upper:g} (the field's domain is [-1, 1]); it is a "
                            "length in the normalised frame (try 1e-3 to 3e-2)")
    if value < MIN_LENGTH:
        raise HnfUsageError(f"{name} {value} is below {MIN_LENGTH:g}, where the field's float32 coordinates no "
                            "longer resolve the samples; use at least 1e-5 (typically 1e-3 to 3e-2)")
    return value


def check_degree(degree: int, name: str = "--degree") -> int:
    """Refuse a polynomial degree other than 1 or 2."""
    if degree not in DEGREES:
        raise HnfUsageError(f"{name} must be 1 or 2, got {degree}")
    return degree


def check_fit_k(k: int, degree: int, m: int = 3, *, option: str | None = None) -> int:
    """Refuse a ``k`` that does not exceed the number of coefficients of an ``m``-D fit.

    ``option`` names the command-line option in the message (``"--k"``); without it the
    message speaks of the operator's ``k`` argument.
    """
    from hnf_cli.operators.polyfit import n_coefficients

    if isinstance(k, bool) or int(k) != k:
        raise HnfUsageError(f"{option or 'k'} must be an integer, got {k!r}")
    need = n_coefficients(m, degree)
    if k <= need:
        if option is not None:
            raise HnfUsageError(f"{option} {k} is too small: the fit has {need} coefficients, so k must exceed it")
        kind = "linear" if degree == 1 else "quadratic"
        raise HnfUsageError(f"k={k} samples cannot determine a {kind} fit in {m}D: k must exceed the {need} "
                            "coefficients")
    return k
