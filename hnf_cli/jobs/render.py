"""The ``hnf render`` job: sphere-traced pictures of a field's surface, one panel per normal operator,
beside an optional mesh reference with per-pixel angle-error panels (built from :mod:`hnf_cli.rendering`)."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError
from hnf_cli.jobs.common import (
    SILENT,
    Reporter,
    add_work,
    check_non_finite,
    compile_report,
    maybe_compiled,
    non_finite_rows,
    operator_work,
    require_positive,
    resolve_device,
    warn_if_other_mesh,
)
from hnf_cli.methods import METHODS, fit_samples

DEPTH_TOLERANCE = 0.02
"""Largest depth difference (normalised frame) between the field's and the mesh's hit for
a pixel to be compared: beyond it they show different parts (silhouettes, missing parts)."""

TRACE_EVALUATIONS_PER_RAY = 24
"""Field evaluations of sphere tracing per ray, roughly (shrinking ray sets; the bunny at 512^2)."""
TRACE_CHUNK = 2**16
"""Rays traced together by default."""


@dataclass
class RenderReport:
    """What :func:`render_field` drew and measured."""

    output: Path
    """The PNG written."""
    pixels_hit: int
    """Pixels whose ray meets the field's zero level set."""
    methods: dict[str, dict[str, Any]]
    """Per method: its length parameter and value, seconds, and (with a reference) error statistics."""
    report: dict[str, Any]
    """The JSON-able report the CLI prints: camera, trace statistics, methods, reference."""


def method_title(method: str, settings: Any) -> str:
    """Panel label of a method with its length parameter, e.g. ``FD (h = 0.0156)``."""
    value, entry = settings.value(method), METHODS[method]
    if entry.parameter is None:
        return f"{entry.label} (autodiff)"
    if entry.parameter == "sigma":
        return f"{entry.label} \u03c3={value:.3g} k={settings.samples(method).get('k')}"
    return f"{entry.label} h={value:.3g}"


def _fit_camera(field: Any, ckpt: Any, *, azimuth: float, elevation: float, distance: float | None, up: str,
                fov: float, width: int, height: int, device: Any) -> tuple[Any, float, np.ndarray, float]:
    """The orbit camera (mesh frame) that frames the field's surface, its distance (mesh units),
    the surface's centre and radius; refuses a camera inside the surface."""
    import torch

    from hnf_cli import rendering as R

    target, radius, samples = R.fit_view(field, ckpt.center, ckpt.scale, device=device)
    camera = R.orbit_camera(target, 1.0, azimuth, elevation, up=up, fov_deg=fov, width=width, height=height)
    dist = distance if distance is not None else R.fit_distance_to_points(samples, camera)
    camera = R.orbit_camera(target, dist, azimuth, elevation, up=up, fov_deg=fov, width=width, height=height)
    eye_n = (np.asarray(camera.eye) - np.asarray(ckpt.center)) * ckpt.scale
    if np.all(np.abs(eye_n) < 1):
        with torch.no_grad():
            inside = float(field(torch.tensor(eye_n[None], dtype=torch.float32, device=device))) < 0
        if inside:
            raise HnfError(f"the camera (distance {dist:.4g} mesh units) is inside the surface; use a larger "
                           "--distance")
    return camera, dist, target, radius


def render_field(checkpoint: str | Path, output: str | Path | None = None, *,
                 methods: str | Sequence[str] = "ad,fd,polyfit", shade_mode: str = "specular", azimuth: float = 30.0,
                 elevation: float = 20.0, distance: float | None = None, fov: float = 40.0,
                 resolution: str | int = "512", up: str = "y", reference: Path | None = None,
                 error_max: float = 10.0, background: str = "white", sigma: float | str | None = None,
                 gad_sigma: float | None = None, h: float | None = None,
                 sfd_h: float | None = None, k: int | None = None, sampler: str | None = None,
                 degree: int = 1, chunk: int | None = None, seed: int = 0, device: str = "cpu",
                 compile_field: bool | None = None, force: bool = False, reporter: Reporter = SILENT,
                 source: Any = None) -> RenderReport:
    """Render a checkpoint's field shaded with each method's normals, side by side, to a PNG.

    The camera orbits the surface in the mesh frame (angles in degrees, ``distance`` in mesh
    units, default: fit the surface in view); lengths are in the normalised frame (None: the
    default on the field, :func:`hnf_cli.methods.default_length`). With a
    ``reference`` mesh, a panel of the mesh and a per-pixel angle-error panel per method.
    """

    from hnf_cli import rendering as R
    from hnf_cli.evaluation.evaluate import MethodSettings, settings_dict
    from hnf_cli.interop.sources import load_source
    from hnf_cli.io.atomic import atomic_output, check_output_path
    from hnf_cli.io.encode import to_jsonable
    from hnf_cli.methods import METHODS, check_degree, check_fit_k, check_length, parse_methods
    from hnf_cli.operators.sampling import check_sampler

    # ---- every check before any work
    checkpoint = Path(checkpoint)
    reference = Path(reference) if reference is not None else None
    method_list = parse_methods(methods if isinstance(methods, str) else ",".join(methods))
    R.check_shade(shade_mode)
    width, height = R.parse_resolution(resolution)
    R.check_fov(fov)
    R.up_vector(up)
    bg = R.parse_background(background)
    for name, value in (("--sigma", sigma), ("--gad-sigma", gad_sigma), ("--h", h), ("--sfd-h", sfd_h)):
        if value is not None and value != "auto":
            check_length(name, value)
    require_positive("--error-max", error_max)
    require_positive("--distance", distance, allow_none=True)
    if not (math.isfinite(elevation) and -90 <= elevation <= 90):
        raise HnfUsageError(f"--elevation must be between -90 and 90 degrees, got {elevation}")
    if not math.isfinite(azimuth):
        raise HnfUsageError(f"--azimuth must be a finite angle, got {azimuth}")
    if sampler is not None:
        check_sampler(sampler)
    check_degree(degree)
    if k is not None and (k < 1 or "polyfit" in method_list):
        check_fit_k(k, degree, option="--k")
    if chunk is not None and chunk < 1:
        raise HnfUsageError(f"--chunk must be positive, got {chunk}")
    out = Path(output) if output is not None else Path(f"{checkpoint.stem}-render.png")
    if out.suffix.lower() != ".png":
        raise HnfUsageError(f"cannot write {out}: hnf render writes PNG pictures; name the output *.png")
    check_output_path(out, force)
    if reference is not None and not reference.is_file():
        raise HnfFileNotFoundError(f"mesh {reference} does not exist")

    started = time.perf_counter()
    torch_device = resolve_device(device)
    ckpt = load_source(checkpoint, torch_device, options=source)
    if ckpt.config.dim != 3:
        raise HnfUsageError(f"hnf render needs a 3D field; {checkpoint} is {ckpt.config.dim}D")
    # sphere tracing: about TRACE_EVALUATIONS_PER_RAY evaluations a ray; a quarter of the pixels
    # show the surface, where each method runs once
    hits = width * height // 4
    work = add_work({"forward": width * height * TRACE_EVALUATIONS_PER_RAY},
                    *(operator_work(m, hits, k=fit_samples("gad" if m == "gad" else "quadratic" if degree == 2
                                                           else "linear", sampler, k)[1],
                                    samples=METHODS[m].samples) for m in method_list))
    field = maybe_compiled(ckpt.field, compile_field, work, torch_device)
    if reference is not None:  # read the mesh before the long work, so a bad file fails at once
        from hnf_cli.evaluation.ground_truth import load_mesh_arrays

        vertices, faces = load_mesh_arrays(reference)
        warn_if_other_mesh(ckpt, reference, reporter)

    # ---- camera
    camera, dist, target, radius = _fit_camera(field, ckpt, azimuth=azimuth, elevation=elevation, distance=distance,
                                               up=up, fov=fov, width=width, height=height, device=torch_device)

    # ---- sphere tracing
    origins, directions = camera.rays()
    ray_o, ray_d = R.to_field_frame(origins, directions, ckpt.center, ckpt.scale, device=torch_device)
    t0 = time.perf_counter()
    with reporter.bar("tracing", len(origins)) as update:
        trace = R.sphere_trace(field, ray_o, ray_d, chunk=chunk or TRACE_CHUNK, progress=update)
    trace_seconds = time.perf_counter() - t0
    hit = trace.hit.cpu().numpy()
    if not hit.any():
        raise HnfError(f"the camera sees no surface: none of the {width}x{height} rays meets the field's zero "
                       f"level set; check --azimuth, --elevation, --distance and --fov (the surface lies within "
                       f"{radius:.3g} mesh units of ({', '.join(f'{v:.3g}' for v in target)}))")
    points = trace.points[trace.hit]
    view = directions[hit]
    choice = None
    if sigma == "auto":  # the field's own choice for normals (cached per checkpoint and settings)
        from hnf_cli.jobs.common import choose_sigma
        from hnf_cli.methods import OperatorOptions

        # with a reference mesh, --sigma auto chooses against it (issue 34); without, from the field alone
        auto = OperatorOptions(method="polyfit", k=k, sampler=sampler, degree=degree, seed=seed, sigma_mode="auto",
                               reference=None if reference is None else str(reference))
        if "polyfit" in method_list:
            auto, choice = choose_sigma(ckpt, auto, "normals", reporter, torch_device)
        sigma = auto.sigma if choice is not None else None
    settings = MethodSettings.on_field(ckpt.field, {"polyfit_sigma": sigma, "gad_sigma": gad_sigma, "fd_h": h,
                                                    "sfd_h": sfd_h}, k=k, sampler=sampler, degree=degree, seed=seed,
                                       chunk=chunk)
    if choice is not None:
        settings = replace(settings, lengths_from={**settings.lengths_from, "polyfit_sigma": "auto"})

    # ---- normals and pictures per method
    rows_report: dict[str, dict[str, Any]] = {}
    normals_full: dict[str, np.ndarray] = {}
    shaded: dict[str, Any] = {}
    for method in method_list:
        t0 = time.perf_counter()
        with reporter.bar(f"normals {method}", len(points)) as update:
            normals = R.field_normals(field, points, method, settings, progress=update)
        seconds = time.perf_counter() - t0
        non_finite = check_non_finite(non_finite_rows({"normals": normals}, len(normals)), len(normals),
                                      f"hnf render ({method} normals at the surface pixels)", reporter)
        full = np.full((len(hit), 3), np.nan)
        full[hit] = normals
        normals_full[method] = full
        shaded[method] = R.to_image(R.shade(normals, shade_mode, view=view, camera=camera, up=up), hit, width,
                                    height, bg)
        rows_report[method] = {"parameter": METHODS[method].parameter, "value": settings.value(method),
                               **settings.samples(method), "seconds": seconds, "non_finite_pixels": non_finite}

    # ---- mesh reference and errors
    ref_report: dict[str, Any] | None = None
    rows: list[list[R.Panel | None]]
    if reference is not None:
        t0 = time.perf_counter()
        with reporter.status("mesh reference"):
            mesh_hits = R.cast_mesh_rays(vertices, faces, origins, directions)
        if not mesh_hits.hit.any():
            raise HnfError(f"the camera sees no part of mesh {reference}; is it the mesh this field was trained "
                           "on, in the same frame?")
        ref_image = R.to_image(R.shade(mesh_hits.normals[mesh_hits.hit], shade_mode,
                                       view=directions[mesh_hits.hit], camera=camera, up=up),
                               mesh_hits.hit, width, height, bg)
        field_t = trace.t.cpu().double().numpy() / ckpt.scale
        valid = R.compared_pixels(hit, field_t, mesh_hits, DEPTH_TOLERANCE / ckpt.scale)
        error_panels: list[R.Panel | None] = []
        for method in method_list:
            errors = R.pixel_angle_errors(normals_full[method], mesh_hits.normals, valid)
            stats = R.error_stats(errors)
            rows_report[method].update(stats)
            label = METHODS[method].label
            error_panels.append(R.Panel(title=f"{label}: {stats['mean_error_deg']:.2f}\u00b0 mean error",
                                        errors=errors.reshape(height, width), mask=hit.reshape(height, width),
                                        vmax=error_max))
        ref_report = {"mesh": str(reference), "backend": mesh_hits.backend, "pixels_hit": int(mesh_hits.hit.sum()),
                      "pixels_compared": int(valid.sum()), "depth_tolerance_normalised": DEPTH_TOLERANCE,
                      "seconds": time.perf_counter() - t0}
        info = (f"{checkpoint.name}\n{width}x{height}, fov {fov:g}\u00b0\nazimuth {azimuth:g}\u00b0\n"
                f"elevation {elevation:g}\u00b0\nshade: {shade_mode}\n\nerror: angle to the\nmesh's vertex "
                f"normals\nat {int(valid.sum())} pixels;\ngrey: not compared\n(depths differ)")
        rows = [[R.Panel(title=f"mesh {reference.name}", image=ref_image),
                 *[R.Panel(title=method_title(m, settings), image=shaded[m]) for m in method_list]],
                [R.Panel(text=info), *error_panels]]
    else:
        rows = [[R.Panel(title=method_title(m, settings), image=shaded[m]) for m in method_list]]

    with atomic_output(out, force=force) as tmp:
        R.compose_figure(rows, tmp, background=bg)
    report: dict[str, Any] = {
        "output": str(out), "checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256,
        "resolution": f"{width}x{height}", "shade": shade_mode,
        "camera": {"azimuth_deg": azimuth, "elevation_deg": elevation, "distance": dist,
                   "distance_from": "--distance" if distance is not None else "fit to the surface", "up": up,
                   **camera.describe()},
        "pixels_hit": int(hit.sum()), "trace": {**trace.stats(), "seconds": trace_seconds},
        "methods": rows_report, "settings": settings_dict(settings), "device": str(torch_device),
        "compile": compile_report(field),
    }
    if choice is not None:
        report["sigma_selection"] = choice.report()
    if ref_report is not None:
        report["reference"] = ref_report
    report["seconds"] = time.perf_counter() - started
    return RenderReport(output=out, pixels_hit=int(hit.sum()), methods=rows_report, report=to_jsonable(report))
