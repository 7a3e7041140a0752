"""``hnf import`` and ``hnf export``: fields in and out of tiny-cuda-nn, instant-ngp and PyTorch
exports (work: :mod:`hnf_cli.jobs.interop`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hnf_cli.cli.options import (
    ConfigOpt,
    FieldArg,
    FieldOpt,
    ForceOpt,
    FrameMeshOpt,
    FrameOpt,
    JsonOpt,
    MemOpt,
    QuietOpt,
    StepOpt,
    TrustCodeOpt,
    import_source,
)
from hnf_cli.cli.support import ConsoleReporter, emit_report, handle_errors


@handle_errors
def import_(
    output: Annotated[Path, typer.Option("--output", "-o", help="hnf checkpoint to write.")],
    source_file: FieldArg = None,
    config: ConfigOpt = None,
    frame: FrameOpt = None,
    frame_from_mesh: FrameMeshOpt = None,
    field: FieldOpt = None,
    trust_file_code: TrustCodeOpt = False,
    step: StepOpt = None,
    max_memory: MemOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Convert an instant-ngp snapshot, tiny-cuda-nn weights or an hnf-derivatives checkpoint into
    an hnf checkpoint with identical values (source path, sha256 and format recorded).

    Example: `hnf import bunny.ingp --frame-from-mesh bunny.obj -o bunny-ngp.ckpt`.
    """
    from hnf_cli.jobs.interop import import_field

    label, source = import_source(source_file, config, frame, frame_from_mesh, field, trust_file_code, step)
    result = import_field(None if field else label, output, source=source, force=force, max_memory_mb=max_memory,
                          reporter=ConsoleReporter(quiet))
    emit_report(result.report, as_json=as_json, title=f"imported {result.report['format']} -> {output}")


@handle_errors
def export(
    checkpoint: Annotated[Path, typer.Argument(help="A tcnn-layout field (`hnf train --layout tcnn`, or any "
                                               "imported tcnn field).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder to write config.json, model.pt and "
                                         "field.msgpack into.")],
    fmt: Annotated[str, typer.Option("--format", help="tcnn: tiny-cuda-nn JSON config + parameters "
                                     "(tcnn.NetworkWithInputEncoding state) and an instant-ngp .msgpack "
                                     "snapshot.")] = "tcnn",
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Write a tcnn-layout field back for tiny-cuda-nn and instant-ngp.

    Example: `hnf export tuned.ckpt --format tcnn -o tuned-tcnn/`.
    """
    from hnf_cli.jobs.interop import export_field

    result = export_field(checkpoint, output, fmt=fmt, force=force, reporter=ConsoleReporter(quiet))
    emit_report(result.report, as_json=as_json, title=f"exported {checkpoint} -> {output}")
