"""``hnf render``: sphere-traced pictures of a field's surface, one panel per normal operator (work:
:func:`hnf_cli.jobs.render.render_field`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from hnf_cli.cli.options import (
    GAD_SIGMA_HELP,
    CompileOpt,
    ConfigOpt,
    DeviceOpt,
    FieldArg,
    FieldOpt,
    ForceOpt,
    FrameMeshOpt,
    FrameOpt,
    JsonOpt,
    KOpt,
    QuietOpt,
    SamplerOpt,
    SeedOpt,
    StepOpt,
    TrustCodeOpt,
    import_source,
)
from hnf_cli.cli.support import ConsoleReporter, emit_report, handle_errors
from hnf_cli.methods import METHODS, NORMAL_METHODS, length_default_help

POLYFIT, GAD, FD, SFD = (METHODS[name] for name in ("polyfit", "gad", "fd", "sfd"))


@handle_errors
def render(
    checkpoint: FieldArg = None,
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="PNG to write (default "
                                                   "CKPT-render.png).")] = None,
    methods: Annotated[str, typer.Option("--methods", help="Comma-separated normal operators, one panel each: "
                                         + ", ".join(NORMAL_METHODS) + ".")] = "ad,fd,polyfit",
    shade_mode: Annotated[str, typer.Option("--shade", help="normals (normal map of mesh-frame normals), diffuse "
                                            "(Lambertian light), specular (mirror reflection of a checkered sky: "
                                            "shows normal noise most plainly).")] = "specular",
    azimuth: Annotated[float, typer.Option("--azimuth", help="Camera direction around the up axis, degrees "
                                           "(up y: 0 looks from +z, 90 from +x).")] = 30.0,
    elevation: Annotated[float, typer.Option("--elevation", help="Camera height above the horizontal plane, "
                                             "degrees in [-90, 90].")] = 20.0,
    distance: Annotated[Optional[float], typer.Option("--distance", help="Camera distance to the surface's "
                                                      "centre, mesh units (default: fit the surface in view).")]
    = None,
    fov: Annotated[float, typer.Option("--fov", help="Vertical field of view, degrees in (0, 180).")] = 40.0,
    resolution: Annotated[str, typer.Option("--resolution", "-r", help="Panel size in pixels: N or WIDTHxHEIGHT "
                                            "(8 to 4096).")] = "512",
    up: Annotated[str, typer.Option("--up", help="Mesh-frame axis pointing up in the picture: x, y or z.")] = "y",
    reference: Annotated[Optional[Path], typer.Option("--reference", help="Mesh to render as a reference panel "
                                                      "(ray casting, interpolated vertex normals), adding a "
                                                      "per-pixel angle-error panel per method.")] = None,
    error_max: Annotated[float, typer.Option("--error-max", help="Top of the error colour scale, degrees.")]
    = 10.0,
    background: Annotated[str, typer.Option("--background", help="transparent, a colour name, #rrggbb or r,g,b.")]
    = "white",
    sigma: Annotated[Optional[str], typer.Option("--sigma", help="polyfit sigma (std of its Gaussian samples), "
                                                 "normalised frame, or auto (chosen from the field, cached). "
                                                 + length_default_help("polyfit"), show_default=False)] = None,
    gad_sigma: Annotated[Optional[float], typer.Option("--gad-sigma", help=GAD_SIGMA_HELP + " "
                                                       + length_default_help("gad"), show_default=False)] = None,
    h: Annotated[Optional[float], typer.Option("--h", help="FD step, normalised frame. " + length_default_help("fd"),
                                               show_default=False)] = None,
    sfd_h: Annotated[Optional[float], typer.Option("--sfd-h", help="SFD / SFD256 step, normalised frame. "
                                                   + length_default_help("sfd"), show_default=False)] = None,
    k: KOpt = None,
    sampler: SamplerOpt = None,
    degree: Annotated[int, typer.Option("--degree", help="Polynomial degree of the fit (1 or 2).")] = 1,
    chunk: Annotated[Optional[int], typer.Option("--chunk", help="Rays traced together (default 65536) and "
                                                 "points per operator chunk (default: from a 512 MB budget).")]
    = None,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    config: ConfigOpt = None,
    frame: FrameOpt = None,
    frame_from_mesh: FrameMeshOpt = None,
    field: FieldOpt = None,
    trust_file_code: TrustCodeOpt = False,
    step: StepOpt = None,
    compile_field: CompileOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Sphere-traced pictures of a field's surface shaded with each operator's normals, side by side.

    Example: `hnf render bunny.ckpt --methods ad,fd,polyfit --reference bunny.obj -o bunny.png`.
    """
    from hnf_cli.jobs.render import render_field

    checkpoint, source = import_source(checkpoint, config, frame, frame_from_mesh, field, trust_file_code, step)
    result = render_field(checkpoint, output, methods=methods, shade_mode=shade_mode, azimuth=azimuth,
                          elevation=elevation, distance=distance, fov=fov, resolution=resolution, up=up,
                          reference=reference, error_max=error_max, background=background, sigma=_sigma(sigma),
                          gad_sigma=gad_sigma, h=h, sfd_h=sfd_h, k=k, sampler=sampler, degree=degree, chunk=chunk,
                          seed=seed, device=device, compile_field=compile_field, force=force,
                          reporter=ConsoleReporter(quiet), source=source)
    emit_report(result.report, as_json=as_json, title="hnf render")


def _sigma(text: str | None) -> float | str | None:
    """--sigma: a number or auto (adaptive is for normals and curvature); None: the default."""
    from hnf_cli.errors import HnfUsageError
    from hnf_cli.operators.bandwidth import parse_sigma

    if text is None:
        return None
    value = parse_sigma(text)
    if value == "adaptive":
        raise HnfUsageError("hnf render takes --sigma as a number or auto; adaptive is for hnf normals and curvature")
    return value
