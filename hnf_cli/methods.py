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
    "FRAMEWORK_METHODS",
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
    "default_length",
    "length_default_help",
    "with_default_lengths",
    "DEFAULT_FIELD_CELL",
    "FIT_SAMPLES",
    "PAPER_SAMPLES",
    "fit_samples",
    "fit_default_help",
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
    cells: float | None = None
    """On a field with a grid (:func:`~hnf_cli.length_scales.finest_cell`), the default
    length for normals is at least this many finest cells: ``max(default, cells x cell)``
    (:func:`default_length`; None: ``default`` on every field)."""
    curvature_cells: float | None = None
    """The same for curvature (None: ``curvature_default`` on every field)."""

    @property
    def base(self) -> str:
        """The gradient operator behind this method."""
        return self.operator or self.name


DEFAULT_FIELD_CELL = 2 / 2048
"""Finest cell edge of hnf's default field (``FieldConfig()``: 2048 cells across [-1, 1]), on
which the fixed defaults below were tuned (1e-2 is 10.24 of its cells)."""

METHODS: dict[str, Method] = {m.name: m for m in (
    Method("ad", "AD", "autodiff", None, None, curvature=True),
    Method("fd", "FD", "central differences", "h", 2 / 128, curvature=True, curvature_default=2 / 64),
    Method("gad", "GAD", "Gaussian-averaged AD", "sigma", 5e-3, cells=0.5),
    Method("sfd", "SFD", "stochastic FD", "h", 2 / 128),
    Method("sfd256", "SFD256", "SFD averaged over 256 directions", "h", 2 / 128, operator="sfd", samples=256),
    Method("polyfit", "polyfit", "local polynomial fit", "sigma", 1e-2, curvature=True, curvature_default=1e-2),
    Method("native", "native", "the field framework's own numerical gradient (Neuralangelo's 4 / 6 taps, ...)",
           None, None),
)}
"""Every operator, in the order reports list them.

Lengths and the finest cell, measured (docs/benchmarks.md, "sigma from the field's resolution";
calibrated on spheres, checked on tori, the bunny and the nerfstudio SDFField test field):
polyfit's sigma and FD's h do not follow the cell, so they set no ``cells``: on hnf's hash grids
of finest resolution 64 to 2048 the best sigma stayed 1e-2 (0.32 to 10.24 cells) and the best
FD step at or near 2/128 (0.5 to 16 cells), and 10.24 cells (the multiple that keeps the default field's
1e-2) was up to 9x worse on the coarser grids, while the nerfstudio field (cell 1.6e-2) wanted 4
cells: what decides is the field's noise, which ``--sigma auto`` measures. GAD averages autodiff
gradients, constant within a cell: below half a cell it averages little, and at least half a
cell was 1.4-2.1x better than its 5e-3 on hash grids of 64 and 128 (no change from 512 up, nor
on the dense 256 grid, where the floor is below 5e-3)."""

FRAMEWORK_METHODS: tuple[str, ...] = ("native",)
"""Normal operators only fields imported from a framework with its own numerical gradient have
(:func:`hnf_cli.length_scales.native_gradient`): ``hnf normals -m native`` and ``hnf mesh``
take them; the default lists of ``evaluate`` and ``render`` leave them out."""
NORMAL_METHODS: tuple[str, ...] = tuple(m for m in METHODS if m not in FRAMEWORK_METHODS)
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
sampler at 128 1.24-1.27x. Per-shape tables: ``make bench-frontier``; summary in docs/benchmarks.md."""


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
    sigma: float | None = None
    """Std of the Gaussian samples (polyfit, gad), normalised units; None: the default on the
    field (:func:`with_default_lengths`, or the fixed default where it was not applied)."""
    h: float | None = None
    """Finite-difference step (fd, sfd), normalised units; None: the default, as for ``sigma``."""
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
    sigma_from: str | None = None
    """How ``sigma`` was chosen, for reports: ``given``, ``fixed default``, ``finest cell x N
    (cell c)`` (:func:`default_length`), ``auto`` or ``adaptive``; None before it was resolved."""
    h_from: str | None = None
    """How ``h`` was chosen, as ``sigma_from``."""

    def lengths(self, curvature: bool = False) -> tuple[float, float]:
        """``(sigma, h)``, each None replaced by its fixed default (for callers that did not
        apply :func:`with_default_lengths`)."""
        sigma = self.sigma if self.sigma is not None else default_length(length_method(self.method, "sigma"),
                                                                         curvature=curvature)[0]
        h = self.h if self.h is not None else default_length(length_method(self.method, "h"),
                                                             curvature=curvature)[0]
        return sigma, h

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
        sigma, h = self.lengths()
        return {"method": self.method, "sigma": sigma, "h": h, "k": self.k, "sampler": self.sampler,
                "seed": self.seed, "degree": self.degree, "samples": self.samples, "chunk": self.chunk,
                "max_memory_mb": self.max_memory_mb}

    def curvature_options(self) -> dict[str, Any]:
        """Keywords of :func:`~hnf_cli.operators.curvature` (no degree: its fit is quadratic)."""
        sigma, h = self.lengths(curvature=True)
        return {"method": self.method, "sigma": sigma, "h": h, "k": self.k, "sampler": self.sampler,
                "seed": self.seed, "chunk": self.chunk, "max_memory_mb": self.max_memory_mb}



def length_method(method: str, parameter: str) -> str:
    """The method whose default ``parameter`` (``sigma`` or ``h``) applies to ``method``: its own
    where it takes that parameter, else polyfit's sigma and FD's h (recorded for every method).

    >>> length_method("gad", "sigma"), length_method("ad", "h")
    ('gad', 'fd')
    """
    entry = METHODS.get(method)
    if entry is not None and entry.parameter == parameter:
        return method
    return "polyfit" if parameter == "sigma" else "fd"


def default_length(method: str, field: Any = None, curvature: bool = False) -> tuple[float, str]:
    """The default sigma / h of ``method`` on ``field`` (normalised frame), and how it was chosen:
    the fixed ``default`` (``curvature_default``), raised to ``cells`` (``curvature_cells``) x the
    field's finest active cell (:func:`hnf_cli.length_scales.finest_cell`) where the method has
    such a floor, the field a grid, and the floor is the larger (at most :data:`MAX_DEFAULT_LENGTH`).

    >>> default_length("polyfit")
    (0.01, 'fixed default')
    >>> from types import SimpleNamespace
    >>> default_length("polyfit", SimpleNamespace(finest_cell=lambda: 2 / 64))
    (0.01, 'fixed default (finest cell 0.03125)')
    """
    from hnf_cli.length_scales import finest_cell

    entry = METHODS[method]
    fixed = entry.curvature_default if curvature else entry.default
    cells = entry.curvature_cells if curvature else entry.cells
    if fixed is None:
        raise ValueError(f"{method} has no default {'curvature ' if curvature else ''}length")
    cell = finest_cell(field) if field is not None else None
    if cell is None:
        return fixed, "fixed default"
    if cells is None:
        return fixed, f"fixed default (finest cell {cell:.6g})"
    floor = cells * cell
    if floor <= fixed:
        return fixed, f"fixed default (above finest cell x {cells:g} = {floor:.3g})"
    value = min(floor, MAX_DEFAULT_LENGTH)
    capped = f", capped at {MAX_DEFAULT_LENGTH:g}" if value < floor else ""
    return value, f"finest cell x {cells:g} (cell {cell:.6g}{capped})"


def with_default_lengths(opts: OperatorOptions, field: Any, target: str = "normals") -> OperatorOptions:
    """``opts`` with a sigma / h left at None replaced by :func:`default_length` on ``field`` for
    ``target`` (``normals`` or ``curvature``), and ``sigma_from`` / ``h_from`` saying how each was
    chosen (``given`` where the caller set it; ``--sigma auto`` records its own)."""
    from dataclasses import replace

    changes: dict[str, Any] = {}
    for parameter in ("sigma", "h"):
        given = getattr(opts, parameter)
        if given is None:
            value, how = default_length(length_method(opts.method, parameter), field, target == "curvature")
            changes[parameter], changes[f"{parameter}_from"] = value, how
        elif getattr(opts, f"{parameter}_from") is None:
            changes[f"{parameter}_from"] = "given"
    return replace(opts, **changes)


def length_default_help(method: str, curvature: bool = False) -> str:
    """``"Not given: 0.01 on every field."`` (or, for a method with ``cells``, ``"Not given: 0.01,
    or N x the field's finest grid cell where that is larger."``) for ``method``'s length, read
    from the registry (:func:`default_length`).

    >>> length_default_help("sfd")
    'Not given: 0.015625 on every field.'
    """
    entry = METHODS[method]
    fixed = entry.curvature_default if curvature else entry.default
    cells = entry.curvature_cells if curvature else entry.cells
    if cells is None:
        return f"Not given: {fixed:g} on every field."
    return f"Not given: {fixed:g}, or {cells:g} x the field's finest grid cell where that is larger."


MAX_DEFAULT_LENGTH = 0.25
"""Largest default sigma / h a coarse grid gets (normalised frame: an eighth of the domain);
beyond it the samples span the shape rather than the grid's noise."""

MIN_LENGTH = 1e-6
"""Smallest accepted sigma / h (normalised frame): below it the field's float32 coordinates
no longer resolve the samples (measured: FD and the fit return zero gradients at 1e-8)."""


def method_help(names: tuple[str, ...] | list[str]) -> str:
    """``"polyfit (local polynomial fit), ad (autodiff), ..."`` for a help text."""
    return ", ".join(f"{name} ({METHODS[name].description})" for name in names)


FIT_LABELS: dict[str, str] = {"linear": "linear fit: normals", "quadratic": "quadratic fit: curvature, --degree 2",
                              "gad": "GAD"}
"""How help texts name each operator of :data:`FIT_SAMPLES`."""


def fit_default_help(what: str) -> str:
    """``"Default: 128 (linear fit: normals), 256 (quadratic fit: ...), 256 (GAD)."`` for ``what``
    ``"k"`` or ``"sampler"``, read from :data:`FIT_SAMPLES` (``tests/test_help_defaults.py`` checks it)."""
    index = {"sampler": 0, "k": 1}[what]
    return "Default: " + ", ".join(f"{FIT_SAMPLES[op][index]} ({label})" for op, label in FIT_LABELS.items()) + "."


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
