"""Typer option types shared by the ``hnf`` subcommands (one declaration each), and option parsing."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from hnf_cli.errors import HnfUsageError
from hnf_cli.methods import METHODS, fit_default_help, length_default_help, method_help

SeedOpt = Annotated[int, typer.Option("--seed", help="Seed for every random choice (weights, samples).")]
DeviceOpt = Annotated[str, typer.Option("--device", help="cpu, cuda or cuda:N.")]
ForceOpt = Annotated[bool, typer.Option("--force", "-f", help="Overwrite an existing output file.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the report as JSON on stdout.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]
MethodOpt = Annotated[str, typer.Option("--method", "-m", help=method_help(("polyfit", "ad", "fd", "gad", "sfd"))
                                         + ".")]
SigmaOpt = Annotated[float, typer.Option("--sigma", help="Std of the Gaussian samples (polyfit, gad), in the "
                                         "field's normalised [-1, 1]^3 frame.")]
SigmaChoiceOpt = Annotated[Optional[str], typer.Option("--sigma", help="Std of the Gaussian samples (polyfit, gad), in "
                                               "the field's normalised [-1, 1]^3 frame: a number, auto (chosen "
                                               "from the field per target, cached) or adaptive (one per point, "
                                               "polyfit). auto is opt-in: on the eight shared meshes it was not "
                                               "closer to the best sigma than the fixed default. "
                                               + length_default_help("polyfit") + " With -m gad: "
                                               + length_default_help("gad"), show_default=False)]
# GAD's own sigma in evaluate / render (METHODS["gad"].default); `hnf normals -m gad` takes --sigma instead
GAD_SIGMA_HELP = ("GAD's sigma, normalised frame (GAD's own default; `hnf normals -m gad` takes its sigma from "
                  "--sigma instead).")
# the fixed default of --sigma where the option also takes auto / adaptive (a string option)
SIGMA_DEFAULT_TEXT = f"{METHODS['polyfit'].default:g}"
ReferenceOpt = Annotated[Optional[str], typer.Option("--reference", help="With --sigma auto: choose sigma by agreement "
                                                     "with the data the field was fitted to: a point cloud "
                                                     "(PLY/XYZ/NPY/HDF5, with or without normals) or a mesh, in the "
                                                     "mesh frame, or `source` (the training mesh the checkpoint "
                                                     "records, checked by sha256).")]
HOpt = Annotated[Optional[float], typer.Option("--h", help="Finite-difference step (fd, sfd), normalised frame. "
                                               + length_default_help("fd"), show_default=False)]
KOpt = Annotated[Optional[int], typer.Option("--k", help="Samples per query point (polyfit, gad). "
                                              + fit_default_help("k") + " The paper's: --sampler iid --k 256.",
                                              show_default=False)]
SAMPLER_CHOICES_HELP = ("sobol-antithetic (Sobol pairs z, -z), sobol (scrambled Sobol), iid (the paper's), shared (one "
                        "Sobol stencil for all queries), antithetic (iid pairs) or spherical (a rotated antipodal "
                        "design).")
SamplerOpt = Annotated[Optional[str], typer.Option("--sampler", help=SAMPLER_CHOICES_HELP + " "
                                                   + fit_default_help("sampler"), show_default=False)]
PointsOpt = Annotated[Optional[str], typer.Option("--points", "-p", help="Query points in the mesh's frame: "
                                                  "PLY/OBJ vertices, NPY, HDF5, CSV/XYZ text, or - for stdin.")]
QueryPointsOpt = Annotated[Optional[str], typer.Option(
    "--points", "-p", help="Query points in the mesh's frame: HDF5 (.h5), Zarr store (.zarr) or .npy, read block by "
    "block when the file holds more than one block (--chunk, default 65536) and the output is .h5/.zarr/.npy: memory "
    "does not grow with N; PLY/OBJ vertices, CSV/XYZ text or - (stdin) are read whole.")]
ShardOpt = Annotated[Optional[str], typer.Option("--shard", help="Only the I-th of N contiguous slices of the query "
                                                 "points, e.g. 2/8 (join the outputs with `hnf merge`).")]
WorkersOpt = Annotated[Optional[int], typer.Option("--workers", help="Run blocks of queries on a local Dask cluster "
                                                   "of this many processes (one thread each, 127.0.0.1 only).")]
SchedulerOpt = Annotated[Optional[str], typer.Option("--scheduler", help="Run blocks of queries on the Dask cluster "
                                                     "at tcp://HOST:PORT (workers must see the checkpoint's path).")]
NOpt = Annotated[int, typer.Option("--n", help="Without --points: this many points on the field's zero level "
                                   "set.")]
ChunkOpt = Annotated[Optional[int], typer.Option("--chunk", help="Query points per chunk (default: from "
                                                 "--max-memory).")]
MemOpt = Annotated[Optional[float], typer.Option("--max-memory", help="Memory budget per chunk in MB "
                                                 "(default 512); also caps what the checkpoint may make hnf "
                                                 "allocate (default: half the RAM, at most 16 GiB).")]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its periodic "
                                          "state OUTPUT.resume (same options and seed: same result).")]
SaveEveryOpt = Annotated[int, typer.Option("--save-every", help="Steps between resume states (0: none).")]
CompileOpt = Annotated[Optional[bool], typer.Option("--compile/--no-compile", help="Evaluate the field through "
                                                    "torch.compile (faster field evaluations on a CPU after a "
                                                    "one-off compilation per graph, then seconds from the disk "
                                                    "cache; measured in docs/benchmarks.md). Default: each graph "
                                                    "where its own work repays the compilation ahead (the report's "
                                                    "`compile` says why).")]
MeshOpt = Annotated[Optional[Path], typer.Option("--mesh", help="Reference mesh: add accuracy metrics against "
                                                 "its ground truth (closest mesh point) to the report.")]
EvalPointsOpt = Annotated[int, typer.Option("--eval-points", help="Ground-truth surface samples (the paper: "
                                            "2^18).")]

FieldArg = Annotated[Optional[Path], typer.Argument(
    help="The field: an hnf checkpoint, or (imported on the fly, see `hnf import`) an instant-ngp .ingp/.msgpack "
         "snapshot, a tiny-cuda-nn module state (with --config), an hnf-derivatives checkpoint, a torch.export "
         ".pt2 or a TorchScript file, or a nerfstudio / sdfstudio SDF run (its folder, config.yml or a checkpoint "
         "in it). Omit it with --field.", show_default=False)]
ConfigOpt = Annotated[Optional[Path], typer.Option("--config", help="Imported fields: the tiny-cuda-nn JSON config "
                                                   "(encoding and network blocks) of a module state or "
                                                   "hnf-derivatives checkpoint; for a NeuS run, its .conf "
                                                   "(default: the run's recording/config.conf).")]
FrameOpt = Annotated[Optional[str], typer.Option("--frame", help="Imported fields: SCALE,OX,OY,OZ, the field's "
                                                 "coordinates of a mesh point x are (x - O) * SCALE (default: the "
                                                 "source's own frame, [0, 1]^3 for instant-ngp).")]
FrameMeshOpt = Annotated[Optional[Path], typer.Option("--frame-from-mesh", help="Imported fields: the frame "
                                                      "instant-ngp normalises this mesh into the unit cube with.")]
FieldOpt = Annotated[Optional[str], typer.Option("--field", help="MODULE:FUNCTION: use the field FUNCTION() "
                                                 "returns instead of a file. This imports and runs your own "
                                                 "Python code (the current folder is searched first).")]

TrustCodeOpt = Annotated[bool, typer.Option("--trust-file-code", help="Load a .pt2 / TorchScript field file with "
                                            "torch's own loader even where hnf's check refuses it (pickled "
                                            "members, compiled code, operators that touch files). This RUNS CODE "
                                            "FROM THE FILE: only for files you made or trust.")]

StepOpt = Annotated[Optional[int], typer.Option("--step", "--iteration", help="Training runs (nerfstudio, sdfstudio, "
                                                "Neuralangelo, instant-nsr-pl, NeuS): the checkpoint of this training "
                                                "step / iteration (default: the latest).")]


def import_source(checkpoint: Path | None, config: Path | None, frame: str | None, frame_from_mesh: Path | None,
                  field: str | None, trust_file_code: bool = False, step: int | None = None) -> tuple[Path, object]:
    """The field argument (a label named after the function with --field) and the
    :class:`~hnf_cli.interop.sources.SourceOptions` of the import options (None if none given)."""
    from hnf_cli.interop.sources import SourceOptions, parse_frame

    if field is not None and checkpoint is not None:
        raise HnfUsageError(f"give either a field file ({checkpoint}) or --field {field}, not both")
    if field is None and checkpoint is None:
        raise HnfUsageError("missing the field: pass a checkpoint or field file, or --field MODULE:FUNCTION")
    if step is not None and (isinstance(step, bool) or step < 0):
        raise HnfUsageError(f"--step must be a training step (0 or more), got {step}")
    options = SourceOptions(config=config, frame=parse_frame(frame), frame_from_mesh=frame_from_mesh, field=field,
                            trust_code=trust_file_code, step=step)
    label = checkpoint if checkpoint is not None else Path(str(field).replace(":", "."))
    return label, (options if options.any or trust_file_code else None)


class Arch(str, Enum):
    ngp = "ngp"
    dense = "dense"
    triplane = "triplane"


class Shape(str, Enum):
    sphere = "sphere"
    torus = "torus"


def parse_floats(text: str, name: str) -> tuple[float, ...]:
    """``"1e-3,6e-3"`` -> ``(0.001, 0.006)``; usage error naming option ``name`` otherwise."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise HnfUsageError(f"{name} must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise HnfUsageError(f"{name} is empty")
    return values


def sigma_settings(text: str | None) -> dict[str, float | str]:
    """``--sigma`` text -> keywords of OperatorOptions: ``{"sigma": 0.002, "sigma_mode": "fixed"}`` or
    ``{"sigma_mode": "auto"}`` (usage error, exit 2, for anything else); ``{}`` without one (the
    default on the field, :func:`hnf_cli.methods.default_length`)."""
    from hnf_cli.operators.bandwidth import parse_sigma

    if text is None:
        return {}
    value = parse_sigma(text)
    return {"sigma_mode": value} if isinstance(value, str) else {"sigma": value, "sigma_mode": "fixed"}
