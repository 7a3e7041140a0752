"""What the jobs share: progress reporting, argument checks, devices, mesh ground truth, resume states.

A job reports progress through a :class:`Reporter`; the base class shows nothing and turns
warnings into :func:`warnings.warn`, the CLI passes one that draws progress bars on stderr.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path
from typing import Any

from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError
from hnf_cli.io.limits import physical_memory_bytes

MAX_SEED = 2**63 - 1
"""Largest accepted ``--seed`` (torch, numpy and HDF5 attributes all hold 63-bit integers)."""

BYTES_PER_NORMALS_POINT = 256
"""Rough memory of one query point in `normals` (float32 work arrays, float64 outputs, a copy to write)."""
BYTES_PER_CURVATURE_POINT = 512
BYTES_PER_TRUTH_POINT = 512
"""Rough memory of one ground-truth point (surface sample, normals, curvature, each operator's output)."""
BYTES_PER_VOXEL = 40
"""Marching cubes: grid coordinates (float32 x 3, built by meshgrid and stack) and the values."""


class Reporter:
    """How a job shows what it does; this base shows nothing (warnings go to :func:`warnings.warn`)."""

    def bar(self, description: str, total: int, *, extra: str | None = None
            ) -> AbstractContextManager[Callable[..., None]]:
        """A progress bar over ``total`` units; yields ``update(completed, **fields)``."""
        return _silent_bar()

    def status(self, message: str) -> AbstractContextManager[Any]:
        """A spinner with ``message`` while the block runs."""
        return nullcontext()

    def note(self, message: str) -> None:
        """A side remark (resuming from a state, a fine-tuning member's result)."""

    def warn(self, message: str) -> None:
        """A result that may not mean what the caller expects."""
        warnings.warn(message, stacklevel=3)


@contextmanager
def _silent_bar() -> Iterator[Callable[..., None]]:
    yield lambda completed, **fields: None


SILENT = Reporter()


# --------------------------------------------------------------------------- checks

def source_frame(ckpt: Any) -> dict[str, str]:
    """``{"source_frame": ...}``: which frame an imported field's points are in, where its reader
    says (a nerfstudio run: its scene frame or the data's original one), else ``{}``."""
    frame = (getattr(ckpt, "source", None) or {}).get("frame")
    return {"source_frame": str(frame)} if frame else {}


NON_FINITE_REFUSED = 0.5
"""Share of points with NaN or infinite outputs above which a job refuses to write them."""


def non_finite_rows(columns: dict[str, Any], n: int) -> int:
    """How many of ``n`` rows hold a NaN or infinity in any float column of ``columns``."""
    import numpy as np

    bad = np.zeros(n, dtype=bool)
    for values in columns.values():
        values = np.asarray(values)
        if values.dtype.kind == "f" and values.ndim >= 1 and len(values) == n:
            bad |= ~np.isfinite(values.reshape(n, -1)).all(axis=1)
    return int(bad.sum())


def check_non_finite(count: int, n: int, what: str, reporter: Reporter) -> int:
    """Refuse (:class:`HnfError`, nothing written) when over :data:`NON_FINITE_REFUSED` of
    ``n`` outputs are NaN or infinite; warn with the count when any are. Returns ``count``.

    >>> check_non_finite(0, 10, "normals", SILENT)
    0
    """
    if count and (count == n or count > NON_FINITE_REFUSED * n):
        raise HnfError(f"{what}: the field gave NaN or infinite results at {count} of {n} points, so nothing was "
                       "written; check that the points lie in the field's domain and that its output is finite "
                       "there")
    if count:
        reporter.warn(f"{what}: {count} of {n} points got NaN or infinite results (outside the field's domain?); "
                      "they are written as such and counted in the report (non_finite_points)")
    return count


def require_positive(name: str, value: float | int | None, *, allow_none: bool = False) -> None:
    """Refuse a non-positive or non-finite option value with a usage error."""
    if value is None and allow_none:
        return
    if value is None or not (value > 0 and math.isfinite(value)):
        raise HnfUsageError(f"{name} must be a positive number, got {value}")


def check_seed(seed: int) -> int:
    """Refuse a seed that torch, numpy or an HDF5 attribute cannot hold (usage error)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise HnfUsageError(f"--seed must be an integer from 0 to 2^63-1, got {seed}")
    return seed


def check_memory(what: str, need_bytes: float, fix: str) -> None:
    """Refuse, before any work, a job whose arrays alone would not fit in this machine's RAM.

    ``what`` names the option (``"--n 10000000000"``), ``fix`` says what to do instead.
    """
    total = physical_memory_bytes()
    if total is not None and need_bytes > total:
        raise HnfUsageError(f"{what} needs about {need_bytes / 2**30:,.0f} GiB of memory, more than this "
                            f"machine's {total / 2**30:,.0f} GiB; {fix}")


def resolve_device(name: str) -> Any:
    """A torch device from ``cpu``, ``cuda`` or ``cuda:N``; refuse an absent GPU clearly."""
    import torch

    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise HnfUsageError(f"--device {name} requested but CUDA is not available on this machine; "
                                "use --device cpu")
        try:
            device = torch.device(name)
        except RuntimeError:
            raise HnfUsageError(f"--device {name!r} is not a valid device; use cpu, cuda or cuda:N") from None
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise HnfUsageError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) present")
        return device
    raise HnfUsageError(f"--device {name!r} is not a valid device; use cpu, cuda or cuda:N")


def evaluations_per_point(method: str, *, k: int, samples: int = 1, dim: int = 3,
                          curvature: bool = False) -> int:
    """Field evaluations per query point of an operator, for the automatic ``--compile``
    (gradient-free evaluations and the compiled closed-form gradient of ad / gad)."""
    if method in ("polyfit", "gad"):
        return k
    if method == "fd":
        return 2 * dim * dim if curvature else 2 * dim
    if method == "sfd":
        return 2 * samples
    return 1


def operator_work(method: str, points: int, *, k: int, samples: int = 1, dim: int = 3,
                  curvature: bool = False) -> dict[str, int]:
    """Field evaluations of an operator at ``points`` points, per compiled graph: ``forward``
    (gradient-free: polyfit, fd, sfd) and ``gradient`` (the closed-form gradient: ad, gad)."""
    per_point = evaluations_per_point(method, k=k, samples=samples, dim=dim, curvature=curvature)
    graph = "gradient" if method in ("ad", "gad") and not curvature else "forward"
    return {graph: points * per_point}


def add_work(*works: dict[str, int]) -> dict[str, int]:
    """The sum of per-graph evaluation counts."""
    total: dict[str, int] = {}
    for work in works:
        for graph, count in work.items():
            total[graph] = total.get(graph, 0) + int(count)
    return total


def is_compiled(field) -> bool:
    """Whether ``field`` evaluates any graph through torch.compile (and compilation has not failed)."""
    return bool(getattr(field, "graphs", None)) and getattr(field, "fallback_reason", None) is None


def compile_report(field) -> dict[str, Any]:
    """Per graph: compiled or not, why, the compilation's measured seconds (empty for a plain field)."""
    return field.compile_report() if hasattr(field, "compile_report") else {}


def maybe_compiled(field, enabled: bool | tuple[str, ...] | None, evaluations: int | dict[str, int] = 0,
                   device: Any = "cpu"):
    """``field`` wrapped by :func:`~hnf_cli.fields.compiled.compile_field` with the graphs that
    pay for their compilation (:func:`~hnf_cli.fields.compile_policy.plan_graphs`, from
    ``evaluations``: a count of gradient-free evaluations or ``{graph: count}``); ``enabled``
    True (``--compile``) compiles every graph, a tuple those graphs, False none."""
    from hnf_cli.fields.compile_policy import GRAPHS, GraphPlan, plan_graphs
    from hnf_cli.fields.compiled import compile_field

    work = evaluations if isinstance(evaluations, dict) else {"forward": int(evaluations)}
    if enabled is False or enabled == ():
        return field
    if enabled is True or isinstance(enabled, tuple):
        graphs = GRAPHS if enabled is True else enabled
        plans = {g: GraphPlan(g, work.get(g, 0), g in graphs, "--compile" if enabled is True else "chosen by the run")
                 for g in GRAPHS}
        return compile_field(field, graphs=graphs, plans=plans, device=device)
    plans = plan_graphs(field, work, device)
    return compile_field(field, graphs=tuple(g for g, p in plans.items() if p.compile), plans=plans, device=device)


# --------------------------------------------------------------------------- reference meshes


def check_reference_mesh(mesh: Path) -> None:
    """Refuse a reference mesh that cannot give ground truth: missing, empty, unreadable, not a
    closed (watertight) triangle mesh, or degenerate: the same checks as `hnf train`."""
    from hnf_cli.geometry.mesh import load_mesh

    load_mesh(mesh)


def warn_if_other_mesh(ckpt: Any, mesh: Path, reporter: Reporter) -> None:
    """Warn when ``mesh`` is not the mesh the checkpoint's field was trained on."""
    from hnf_cli.fields.checkpoint import file_sha256

    recorded = ckpt.source.get("sha256") if ckpt.source.get("kind") == "mesh" else None
    if recorded is not None and recorded != file_sha256(mesh):
        reporter.warn(f"{mesh} is not the mesh this field was trained on ({ckpt.source.get('path')}); metrics "
                      "compare different shapes")
    elif ckpt.source.get("kind") == "analytic":
        reporter.warn(f"this field was trained on an analytic {ckpt.source.get('shape')}, not on {mesh}")


def load_truth(ckpt: Any, mesh: Path, n_points: int, seed: int, device: Any, reporter: Reporter,
               show_status: bool = True) -> Any:
    """Cached mesh ground truth at ``n_points`` surface samples, mapped to the field's frame
    (:class:`~hnf_cli.evaluation.evaluate.GroundTruthInField`)."""
    from hnf_cli.evaluation.evaluate import ground_truth_in_field
    from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth

    if n_points < 1:
        raise HnfUsageError(f"--eval-points must be positive, got {n_points}")
    check_memory(f"--eval-points {n_points}", n_points * BYTES_PER_TRUTH_POINT, "use fewer --eval-points")
    check_reference_mesh(mesh)
    warn_if_other_mesh(ckpt, mesh, reporter)
    with reporter.status("mesh ground truth") if show_status else nullcontext():
        truth = cached_mesh_ground_truth(mesh, n_samples=n_points, seed=seed)
    return ground_truth_in_field(ckpt, truth, device)


def prepare_mesh_job(checkpoint: Path, mesh: Path, outputs: tuple[Path, ...], force: bool, device: str,
                     eval_points: int, seed: int, reporter: Reporter, show_status: bool,
                     compile_field: bool | None = None, evaluations: int | dict[str, int] = 0,
                     source: Any = None) -> tuple[Any, Any, Any]:
    """Checks and loading shared by evaluate and sweep-sigma: (checkpoint, truth, device);
    ``evaluations`` is the job's rough count of field evaluations (for the automatic --compile);
    ``source`` the :class:`~hnf_cli.interop.sources.SourceOptions` of an imported field."""
    from hnf_cli.interop.sources import load_source
    from hnf_cli.io.atomic import check_output_path

    for path in outputs:
        check_output_path(path, force)
    if not mesh.exists():
        raise HnfFileNotFoundError(f"mesh {mesh} does not exist; check the path")
    torch_device = resolve_device(device)
    ckpt = load_source(checkpoint, torch_device, options=source)
    ckpt.field = maybe_compiled(ckpt.field, compile_field, evaluations, torch_device)
    truth = load_truth(ckpt, mesh, eval_points, seed, torch_device, reporter, show_status)
    return ckpt, truth, torch_device


# --------------------------------------------------------------------------- resume states


def resume_state_path(output: Path, resume: bool, save_every: int, reporter: Reporter) -> Path | None:
    """OUTPUT.resume when the job saves or resumes states, else None."""
    from hnf_cli.training.resume import resume_path

    if save_every < 0:
        raise HnfUsageError(f"--save-every must be >= 0, got {save_every}")
    path = resume_path(output)
    if resume and not path.exists():
        raise HnfError(f"--resume: no resume state {path} (the run finished, or never saved one); "
                       "run without --resume")
    if not resume and path.exists():
        path.unlink()  # a stale state of an earlier run must not be resumed by accident later
    if resume:
        reporter.note(f"resuming from {path}")
    return path if (resume or save_every > 0) else None


def finish_resume_state(path: Path | None) -> None:
    """Remove the resume state of a finished job."""
    from hnf_cli.training.resume import remove_resume_state

    if path is not None:
        remove_resume_state(path)


# --------------------------------------------------------------------------- sigma selection


def choose_sigma(ckpt: Any, opts: Any, target: str, reporter: Reporter, device: Any = "cpu") -> tuple[Any, Any]:
    """Resolve the lengths of ``opts`` (:class:`~hnf_cli.methods.OperatorOptions`) for ``target`` (normals
    or curvature) on a checkpoint's field: sigma / h not given get their default on the field
    (:func:`hnf_cli.methods.with_default_lengths`: a multiple of its finest cell, or the fixed default),
    and ``--sigma auto`` / ``adaptive`` its choice: ``(opts with the lengths, SigmaChoice)``; ``(opts,
    None)`` when sigma is fixed or the method takes none. The choice is cached per checkpoint sha256 and
    settings (:func:`hnf_cli.operators.bandwidth.cached_select_sigma`)."""
    from dataclasses import replace

    from hnf_cli.methods import METHODS, with_default_lengths
    from hnf_cli.operators.bandwidth import SigmaSearch, cached_select_sigma

    opts = with_default_lengths(opts, ckpt.field, target)
    if opts.sigma_mode == "fixed" or METHODS[opts.method].parameter != "sigma":
        return opts, None
    opts = replace(opts, sigma_from=opts.sigma_mode)  # the choice below replaces sigma
    if getattr(opts, "reference", None) is not None:
        return _reference_sigma(ckpt, opts, target, reporter, device)
    adaptive = opts.sigma_mode == "adaptive"
    low, high = field_ladder(ckpt.config, target)
    # the search's samples: the user's, else its own (the paper's, as it was calibrated with)
    samples = {name: value for name, value in (("k", opts.k), ("sampler", opts.sampler)) if value is not None}
    search = SigmaSearch(target=target, low=low, high=high, points=1024 if adaptive else 512, **samples,
                         degree=opts.degree if target == "normals" else 2, method=opts.method,
                         seed=opts.seed, per_point=adaptive)
    with reporter.status(f"choosing sigma ({opts.sigma_mode}, {target})"):
        choice = cached_select_sigma(ckpt.field, ckpt.sha256, search, dim=ckpt.config.dim, device=device)
    if choice.cached:
        reporter.note(f"sigma {choice.sigma:.4g} ({opts.sigma_mode}, {target}) from the cache")
    for note in choice.warnings:
        reporter.warn(note)
    return replace(opts, sigma=choice.sigma), choice


def _reference_sigma(ckpt: Any, opts: Any, target: str, reporter: Reporter, device: Any) -> tuple[Any, Any]:
    """``--sigma auto --reference``: sigma by agreement with the reference (the training mesh for
    ``source``; a warning and the fixed default where it is missing or changed)."""
    from dataclasses import replace

    import torch

    from hnf_cli.evaluation.reference import read_reference
    from hnf_cli.methods import default_length
    from hnf_cli.operators.reference_sigma import ReferenceSearch, cached_select_sigma_from_reference

    reference = read_reference(opts.reference, ckpt, seed=opts.seed)
    default, default_from = default_length("polyfit", ckpt.field, curvature=target == "curvature")
    if reference is None:
        recorded = (ckpt.source or {}).get("path")
        reporter.warn(f"--reference source: the training mesh this checkpoint records ({recorded}) is missing or has "
                      f"changed (sha256), so sigma stays at the default {default:g} ({default_from})")
        return replace(opts, sigma=default, sigma_from=default_from, sigma_mode="fixed", reference=None), None
    if reference.normals is None and reference.mean_curvature is None:
        # measured (docs/choosing-sigma.md#against-a-reference): normals estimated from a noisy cloud pull the
        # choice to sigma several times too large, worse than the fixed default on every shared mesh
        reporter.warn(f"--reference {opts.reference}: a point cloud without normals cannot choose sigma reliably "
                      f"(PCA normals of noisy points favour too large a sigma), so sigma stays at the default "
                      f"{default:g} ({default_from}); pass a mesh or a point cloud with normals")
        return replace(opts, sigma=default, sigma_from=default_from, sigma_mode="fixed", reference=None), None
    search = ReferenceSearch(target=target, k=opts.k, sampler=opts.sampler, seed=opts.seed,
                             degree=opts.degree if target == "normals" else 2)
    points = torch.from_numpy(reference.points).float().to(device)
    with reporter.status(f"choosing sigma against the reference ({target})"):
        choice = cached_select_sigma_from_reference(ckpt.field, ckpt.sha256, points, reference.normals,
                                                    reference.mean_curvature, search=search,
                                                    reference=reference.description)
    if choice.cached:
        reporter.note(f"sigma {choice.sigma:.4g} (auto against the reference, {target}) from the cache")
    for note in choice.warnings:
        reporter.warn(note)
    return replace(opts, sigma=choice.sigma), choice


def field_ladder(config: Any, target: str) -> tuple[float | None, float | None]:
    """The sigma ladder's ends for a checkpoint's field: the defaults of
    :class:`~hnf_cli.operators.bandwidth.SigmaSearch`, raised so that the ladder starts at half the
    finest grid cell (below it a grid field is locally smooth and the criterion cannot see its
    noise), with at least 9 values; ``(None, None)`` (the defaults) when that changes nothing."""
    from hnf_cli.operators.bandwidth import SigmaSearch

    default = SigmaSearch(target=target).resolved()
    finest = max(getattr(config, "resolutions", lambda: [0])() or [0])
    if finest <= 0 or 1.0 / finest <= default.low:
        return None, None
    low = 1.0 / finest  # half a cell of the [-1, 1] domain
    # not much wider than the default top: at a sigma near the shape's size the normals of all
    # scales converge to the global fit's, and the criterion falls again
    return low, min(4 * default.high, max(default.high, low * 16))
