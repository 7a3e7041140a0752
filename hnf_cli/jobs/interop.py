"""The ``hnf import`` and ``hnf export`` jobs: fields in and out of other frameworks."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hnf_cli.errors import HnfUsageError
from hnf_cli.jobs.common import SILENT, Reporter

EXPORT_FILES = ("config.json", "model.pt", "field.msgpack")
"""What ``hnf export --format tcnn`` writes into its folder."""
CHECK_POINTS = 4096
"""Random points at which an import compares the saved checkpoint with the source."""


@dataclass
class ImportReport:
    output: Path
    sha256: str
    report: dict[str, Any]
    """output, sha256, format, source path and sha256, field summary, max_abs_difference."""


@dataclass
class ExportReport:
    output: Path
    files: list[Path]
    report: dict[str, Any]


def _domain_points(ckpt: Any, n: int) -> Any:
    """n random points of the field's own domain ([0, 1]^m or [-1, 1]^m), in the mesh frame."""
    import torch

    dim = ckpt.config.dim
    u = torch.rand(n, dim, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    if getattr(ckpt.config, "input_map", "signed") == "signed" and ckpt.config.layout != "external":
        u = u * 2 - 1
    return (u / ckpt.scale + torch.tensor(ckpt.center, dtype=torch.float64)).float()


def import_field(source_path: str | Path | None, output: str | Path, *, source: Any = None, force: bool = False,
                 max_memory_mb: float | None = None, reporter: Reporter = SILENT) -> ImportReport:
    """Convert a field of another framework into an hnf checkpoint with identical values.

    ``source`` is the :class:`~hnf_cli.interop.sources.SourceOptions` (``--config``,
    ``--frame``, ...). The checkpoint records the source's format, path and sha256 (as
    ``source`` and ``parent``); the report's ``max_abs_difference`` compares the written
    checkpoint with the source at :data:`CHECK_POINTS` random points of its domain.
    """
    import torch

    from hnf_cli.fields.checkpoint import load_checkpoint, save_checkpoint
    from hnf_cli.interop.sources import load_source
    from hnf_cli.io.atomic import check_output_path

    output = Path(output)
    check_output_path(output, force)
    with reporter.status("reading the source field"):
        ckpt = load_source(source_path, "cpu", options=source, max_memory_mb=max_memory_mb)
    fmt = ckpt.source.get("format")
    if fmt is None:
        raise HnfUsageError(f"{source_path} is already an hnf checkpoint; nothing to import")
    if ckpt.config.layout == "external":
        raise HnfUsageError(f"{source_path} is a {fmt} field: it has no grid weights to convert into an hnf "
                            "checkpoint; pass it directly to any command (hnf normals, mesh, render, ...)")
    ckpt.training = {"imported": {"format": fmt, "path": ckpt.source.get("path"),
                                  "sha256": ckpt.source.get("sha256")}}
    sha = save_checkpoint(ckpt, output, force=force)
    points = _domain_points(ckpt, CHECK_POINTS)
    back = load_checkpoint(output)
    with torch.no_grad():
        diff = float((back.normalized_field()(points) - ckpt.normalized_field()(points)).abs().max())
    report = {"output": str(output), "sha256": sha, "format": fmt, "source": ckpt.source.get("path"),
              "source_sha256": ckpt.source.get("sha256"), "layout": ckpt.config.layout,
              "grid": ckpt.config.grid_type, "levels": getattr(ckpt.config, "levels", None) or
              getattr(ckpt.config, "num_levels", None), "input_map": getattr(ckpt.config, "input_map", "scene"),
              "frame": {"center": ckpt.center, "scale": ckpt.scale}, "max_abs_difference": diff,
              "checked_points": CHECK_POINTS}
    return ImportReport(output=output, sha256=sha, report=report)


def export_field(checkpoint: str | Path, output: str | Path, *, fmt: str = "tcnn", source: Any = None,
                 force: bool = False, reporter: Reporter = SILENT) -> ExportReport:
    """Write a tcnn-layout field for tiny-cuda-nn and instant-ngp into the folder ``output``.

    Files (:data:`EXPORT_FILES`): ``config.json`` (tiny-cuda-nn ``encoding`` and ``network``
    blocks, ``n_input_dims``, ``n_output_dims``, and an ``hnf`` block with the input map and
    mesh frame), ``model.pt`` (``{"params": float32 tensor}``, the state of a
    ``tcnn.NetworkWithInputEncoding``: network first, then the encoding) and
    ``field.msgpack`` (an instant-ngp SDF snapshot on [0, 1]^3). Every file is checked before
    any is written; each appears whole or not at all.
    """
    import torch

    from hnf_cli.interop.instant_ngp import write_snapshot_bytes
    from hnf_cli.interop.sources import load_source
    from hnf_cli.interop.tcnn_config import pack_params, tcnn_config_blocks
    from hnf_cli.io.atomic import atomic_output, check_output_path

    if fmt != "tcnn":
        raise HnfUsageError(f"unknown --format {fmt!r}; hnf exports tcnn (tiny-cuda-nn config + params and an "
                            "instant-ngp snapshot)")
    out = Path(output)
    if out.exists() and not out.is_dir():
        raise HnfUsageError(f"--output {out} is a file; hnf export writes a folder")
    ckpt = load_source(checkpoint, "cpu", options=source)
    if ckpt.config.layout != "tcnn":
        raise HnfUsageError(f"{checkpoint} is a {ckpt.config.layout} field; only tcnn-layout fields export to "
                            "tiny-cuda-nn (train one with `hnf train --layout tcnn`, or import a tcnn field)")
    config = ckpt.config
    paths = [out / name for name in EXPORT_FILES]
    if out.is_dir():
        for path in paths:
            check_output_path(path, force)
    else:
        check_output_path(out, force=False)  # its parent exists and is writable
    snapshot = write_snapshot_bytes(ckpt)  # refuses what instant-ngp cannot represent, before any write
    params = torch.from_numpy(pack_params(ckpt.field))
    blocks = tcnn_config_blocks(config)
    meta = {**blocks, "n_input_dims": config.dim, "n_output_dims": config.out_dim,
            "hnf": {"input_map": config.input_map, "center": list(ckpt.center), "scale": ckpt.scale,
                    "source_sha256": ckpt.sha256}}
    buffer = io.BytesIO()
    torch.save({"params": params}, buffer)
    out.mkdir(parents=True, exist_ok=True)
    for path, data in zip(paths, (json.dumps(meta, indent=2).encode(), buffer.getvalue(), snapshot)):
        with atomic_output(path, force=force) as tmp:
            tmp.write_bytes(data)
    report = {"output": str(out), "files": [str(p) for p in paths], "format": fmt, "n_params": int(params.numel()),
              "encoding": blocks["encoding"]["type"], "input_map": config.input_map}
    return ExportReport(output=out, files=paths, report=report)
