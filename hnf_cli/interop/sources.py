"""One loader for every field source, detected from the file's content, and their frames.

:func:`load_source` is what every command calls: an hnf checkpoint loads as before; any
other source (instant-ngp ``.ingp`` / ``.msgpack``, tiny-cuda-nn module states with their
JSON config, ``hnf-derivatives`` checkpoints, ``torch.export`` ``.pt2``, TorchScript, or
``--field module:function``) becomes a :class:`~hnf_cli.fields.checkpoint.Checkpoint`
whose ``source`` and ``parent`` record the format, path and sha256.

Frames: without a frame option, points are in the source's own coordinates u ([0, 1]^3 for
instant-ngp and tiny-cuda-nn encodings fed x); ``--frame SCALE,OX,OY,OZ`` declares
``u = (x - O) * SCALE`` for mesh points x, and ``--frame-from-mesh MESH`` computes
instant-ngp's unit-cube normalisation of MESH (its bounding box inflated by 0.5 % of its
diagonal, scaled by the longest side). A field on [0, 1]^3 is then placed on hnf's
normalised cube [-1, 1]^3 (:func:`to_signed_cube`), so that sigma, h, meshing and rendering
mean what they mean for native fields: lengths in [-1, 1] units are twice the [0, 1] ones.
"""

from __future__ import annotations

import math
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint, file_sha256, load_checkpoint
from hnf_cli.io.limits import check_regular_file, check_torch_archive, check_zip_directory, memory_budget_bytes

FORMATS = ("hnf", "instant-ngp", "tcnn-state", "hnf-derivatives", "torch.export", "torchscript", "nerfstudio",
           "neuralangelo", "instant-nsr-pl", "neus", "python")
"""Every ``source.format`` a field can carry (the run-folder ones are :mod:`hnf_cli.interop.runs`' layouts)."""
INSTANT_NGP_INFLATION = 0.005


@dataclass(frozen=True)
class SourceOptions:
    """How to read a field that is not an hnf checkpoint (all optional)."""

    config: Path | None = None
    """tiny-cuda-nn JSON config (``--config``) of a tcnn module state."""
    frame: tuple[float, float, float, float] | None = None
    """``--frame SCALE,OX,OY,OZ``: field coordinates u = (x - O) * SCALE."""
    frame_from_mesh: Path | None = None
    """``--frame-from-mesh MESH``: instant-ngp's unit-cube normalisation of MESH."""
    field: str | None = None
    """``--field module:function``: a Python callable (runs the user's code)."""
    trust_code: bool = False
    """``--trust-file-code``: load a ``.pt2`` / TorchScript file with torch's own loader even
    where hnf's audit refuses it (that loader can run code from the file)."""
    step: int | None = None
    """``--step N``: the checkpoint of a nerfstudio / sdfstudio run (default: the latest)."""

    @property
    def any(self) -> bool:
        """Whether an import option is given (``trust_code`` is not one: it changes no field)."""
        return any(v is not None for v in (self.config, self.frame, self.frame_from_mesh, self.field, self.step))


def parse_frame(text: str | None) -> tuple[float, float, float, float] | None:
    """``"SCALE,OX,OY,OZ"`` -> (scale, ox, oy, oz); a usage error when malformed.

    >>> parse_frame("2,0.5,0.5,0.5")
    (2.0, 0.5, 0.5, 0.5)
    """
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[0] <= 0:
        raise HnfUsageError(f"--frame must be SCALE,OX,OY,OZ with SCALE > 0 (field coordinates u = (x - O) * SCALE), "
                            f"got {text!r}")
    return values  # type: ignore[return-value]


def instant_ngp_frame(vertices: np.ndarray) -> tuple[list[float], float]:
    """(O, SCALE) of instant-ngp's normalisation u = (x - aabb_centre) / s + 0.5 of a mesh:
    the vertices' box inflated by 0.5 % of its diagonal on every side, s its longest side."""
    low, high = vertices.min(axis=0).astype(np.float64), vertices.max(axis=0).astype(np.float64)
    pad = np.linalg.norm(high - low) * INSTANT_NGP_INFLATION
    low, high = low - pad, high + pad
    side = float(np.max(high - low))
    origin = low + 0.5 * (high - low) - 0.5 * side
    return [float(o) for o in origin], 1.0 / side


def detect_format(path: Path) -> str:
    """The format of ``path`` from its content: one of :data:`FORMATS` (``python`` excluded)."""
    from hnf_cli.interop.instant_ngp import snapshot_kind
    from hnf_cli.interop.runs import find_layout

    layout = find_layout(path)
    if layout is not None:
        return layout.format
    check_regular_file(path, "field file")  # before opening: a FIFO would block, a device read forever
    with open(path, "rb") as handle:
        head = handle.read(4)
    if snapshot_kind(head) is not None:
        return "instant-ngp"
    if not zipfile.is_zipfile(path):
        return "hnf"  # load_checkpoint says what is wrong with it
    check_zip_directory(path, "field file", "pass a checkpoint or a field file of a format hnf reads (docs/interop.md)")
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
    if any(n.endswith("archive_format") or "serialized_exported_program" in n or n.startswith("models/")
           for n in names):
        return "torch.export"
    if any("/code/" in n or n.endswith("constants.pkl") for n in names):
        return "torchscript"
    return "torch.save"


def _torch_dict(path: Path, max_memory_mb: float | None) -> Any:
    fix = "re-save it with torch.save(module.state_dict(), path)"
    check_torch_archive(path, memory_budget_bytes(max_memory_mb), "torch file", fix)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise HnfError(f"cannot load {path} safely: it holds pickled Python objects besides tensors and plain "
                       f"values (loading it could run code), so it was not loaded; {fix}") from None
    except Exception as exc:
        raise HnfError(f"cannot load {path} ({type(exc).__name__}); is it corrupt or truncated?") from None


def load_source(path: str | Path | None, device: str | torch.device = "cpu", *,
                options: SourceOptions | None = None, max_memory_mb: float | None = None) -> Checkpoint:
    """Load any field source as a :class:`Checkpoint` (see the module doc).

    With ``options.field``, ``path`` is only the label the command names its outputs by
    (None is fine). Native checkpoints refuse the import options (they carry their own
    frame and config).
    """
    options = options or SourceOptions()
    if options.field is not None:
        from hnf_cli.interop.exported import read_python_field

        ckpt = Checkpoint(field=read_python_field(options.field), center=[0.0] * 3, scale=1.0,
                          source={"kind": "import", "format": "python", "callable": options.field})
        return _finish(ckpt, None, "python", options, device)
    if path is None:
        raise HnfUsageError("no field given: pass a checkpoint or field file, or --field MODULE:FUNCTION")
    path = Path(path)
    if path.exists() and not path.is_dir():
        check_regular_file(path, "field file")  # before any reader below opens it: a FIFO would block
    from hnf_cli.interop.runs import find_layout, layout_of, unrecognised_folder

    layout = find_layout(path)
    if layout is None and path.is_dir():
        raise unrecognised_folder(path)
    if layout is None and (not path.exists() or path.stat().st_size == 0):
        return load_checkpoint(path, device, max_memory_mb=max_memory_mb)  # its messages say what is wrong
    fmt = layout.format if layout is not None else detect_format(path)
    if options.step is not None and layout_of(fmt) is None:
        raise HnfUsageError(f"--step picks the checkpoint of a training run (nerfstudio, sdfstudio, ...); {path} "
                            "is not one")
    if fmt == "torch.save":
        try:
            data = _torch_dict(path, max_memory_mb)
        except HnfError:  # unreadable or unsafe: say it as for a checkpoint (what most such files are)
            return load_checkpoint(path, device, max_memory_mb=max_memory_mb)
        if isinstance(data, dict) and data.get("format") == "hnf-field":
            fmt = "hnf"
        elif isinstance(data, dict) and "net" in data:
            fmt = "hnf-derivatives"
        elif isinstance(data, dict) and any(k == "params" or str(k).endswith(".params") for k in data):
            fmt = "tcnn-state"
        else:
            raise HnfError(f"{path} is not an hnf field checkpoint (format tag missing) nor a field hnf imports "
                           "(a tiny-cuda-nn state with 'params', an hnf-derivatives checkpoint with 'net'); was it "
                           "written by `hnf train`?")
    if fmt == "hnf":
        if options.any:
            raise HnfUsageError(f"{path} is an hnf checkpoint; it carries its own config and frame, so --config, "
                                "--frame and --frame-from-mesh apply to imported fields only")
        return load_checkpoint(path, device, max_memory_mb=max_memory_mb)
    try:
        ckpt = _read(fmt, path, data if fmt in ("tcnn-state", "hnf-derivatives") else None, options, max_memory_mb)
    except (HnfError, MemoryError):
        raise
    except (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError, RecursionError,
            RuntimeError, UnicodeError, zipfile.BadZipFile) as exc:
        # a malformed file the specific checks did not foresee: still the input's fault, named as such
        reason = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else ""
        raise HnfError(f"{path} is a malformed {fmt} file ({type(exc).__name__}: {reason}); hnf could not read "
                       "it") from None
    return _finish(ckpt, path, fmt, options, device)


def load_field(path: str | Path, device: str | torch.device = "cpu", **source: Any) -> Any:
    """Load a checkpoint, or any field source hnf imports (an instant-ngp snapshot, a
    torch.export program, a nerfstudio run, ...: :func:`load_source`, whose
    :class:`SourceOptions` are the keywords), and return the field in the original mesh
    frame and units, as a torch module ``(N, 3) -> (N,)``.

    >>> field = load_field("bunny.ckpt")          # doctest: +SKIP
    >>> sdf = field(torch.tensor([[0.0, 0.1, 0.0]]))  # signed distance, mesh units
    >>> ngp = load_field("bunny.ingp", frame=(0.5, -1.0, -1.0, -1.0))  # doctest: +SKIP
    """
    ckpt = load_source(path, device, options=SourceOptions(**source))
    return ckpt.normalized_field().to(device).eval()


def _read(fmt: str, path: Path, data: Any, options: SourceOptions, max_memory_mb: float | None) -> Checkpoint:
    from hnf_cli.interop import exported, instant_ngp, runs, torch_state

    if options.config is not None and fmt not in ("tcnn-state", "hnf-derivatives", "neus"):
        raise HnfUsageError(f"--config applies to tiny-cuda-nn module states (and NeuS runs' .conf); {path} is "
                            f"{fmt} and carries its own architecture")
    layout = runs.layout_of(fmt)
    if layout is not None:
        return layout.read(path, options, max_memory_mb)
    if fmt == "instant-ngp":
        return instant_ngp.read_instant_ngp(path, max_memory_mb)
    if fmt in ("torch.export", "torchscript"):
        reader = exported.read_exported_program if fmt == "torch.export" else exported.read_torchscript
        field = reader(path, memory_budget_bytes(max_memory_mb), options.trust_code)
        return Checkpoint(field=field, center=[0.0] * 3, scale=1.0, source={"kind": "import", "format": fmt})
    config = torch_state.read_json_config(options.config, str(path))
    if fmt == "tcnn-state":
        return torch_state.read_tcnn_state(data, path, config, max_memory_mb)
    return torch_state.read_authors_checkpoint(data, path, config, max_memory_mb)


def to_signed_cube(ckpt: Checkpoint) -> Checkpoint:
    """Re-express a tcnn field on [0, 1]^m (``input_map="unit"``) on [-1, 1]^m.

    x_n = 2u - 1 is fed as (x_n + 1) / 2 = u (``input_map="signed"``), the output matrix is
    doubled so that distances are in [-1, 1] units (exact in floating point), and the frame
    u = (x - O) S becomes x_n = (x - (O + 1 / (2S))) 2S. Values at mesh points are unchanged
    (to the rounding of the coordinate change, below 1e-7 of the cube). Needs output
    activation None, as every SDF network has.
    """
    from hnf_cli.interop.tcnn_config import with_input_map

    config = ckpt.field.config
    if getattr(config, "layout", None) != "tcnn" or config.input_map != "unit":
        return ckpt
    ckpt.field = with_input_map(ckpt.field, "signed", 2.0)
    ckpt.center = [c + 0.5 / ckpt.scale for c in ckpt.center]
    ckpt.scale = 2.0 * ckpt.scale
    ckpt.source = {**ckpt.source, "domain": "[0, 1]^3 of the source, placed on [-1, 1]^3"}
    return ckpt


def _finish(ckpt: Checkpoint, path: Path | None, fmt: str, options: SourceOptions,
            device: str | torch.device) -> Checkpoint:
    """Apply the frame options, record where the field came from, move it to ``device``."""
    from hnf_cli.interop import runs

    if options.frame is not None and options.frame_from_mesh is not None:
        raise HnfUsageError("give --frame or --frame-from-mesh, not both")
    if options.frame is not None:
        ckpt.scale, ckpt.center = options.frame[0], list(options.frame[1:])
    elif options.frame_from_mesh is not None:
        from hnf_cli.geometry.mesh import load_mesh

        ckpt.center, ckpt.scale = instant_ngp_frame(np.asarray(load_mesh(options.frame_from_mesh).vertices))
    if len(ckpt.center) != ckpt.config.dim:
        raise HnfUsageError(f"the frame has {len(ckpt.center)} offsets but the field is {ckpt.config.dim}D")
    ckpt = to_signed_cube(ckpt)
    hashed = ckpt.source.get("checkpoint", path) if runs.layout_of(fmt) else path  # a run: its weights file
    sha = file_sha256(hashed) if hashed is not None else None
    origin = {"format": fmt, "path": None if path is None else str(path), "sha256": sha}
    ckpt.source = {**ckpt.source, **origin}
    ckpt.parent = dict(origin)
    ckpt.sha256 = sha
    ckpt.field = ckpt.field.to(device).eval()
    return ckpt
