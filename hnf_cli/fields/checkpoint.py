"""The hnf checkpoint format: one ``torch.save`` file of plain data, loaded safely.

Layout (a dict; every value is a tensor, str, int, float, bool, None, list or dict,
so ``torch.load(weights_only=True)`` loads it without unpickling arbitrary objects)::

    format          "hnf-field"
    version         1 for native fields, 2 for tcnn-layout fields (FORMAT_VERSION, the newest
                    this hnf reads); newer files are refused with a hint to upgrade
    hnf_version     version of hnf that wrote the file
    config          FieldConfig as a dict
    state_dict      the field's weights (normalised frame)
    normalization   {"center": [m floats], "scale": float}: x_n = (x - center) * scale
    source          {"kind": "mesh", "path", "sha256", "vertices", "faces"} or
                    {"kind": "analytic", "shape", "params": {...}}
    training        summary dict (steps, loss, timings, settings, ...)
    parent          None, or {"sha256", ...} for fine-tuned fields
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import pickle
import zipfile
from dataclasses import asdict, dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path
from typing import Any

import torch

from hnf_cli import __version__
from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.field import HybridField, NormalizedField, field_memory_bytes, parameter_shapes
from hnf_cli.io.atomic import atomic_output
from hnf_cli.io.limits import check_allocation, check_regular_file, check_torch_archive, memory_budget_bytes

FORMAT_NAME = "hnf-field"
FORMAT_VERSION = 4
"""Newest checkpoint format read and written: version 2 added the tcnn layout (config keys of
:data:`~hnf_cli.fields.config.TCNN_KEYS`), version 3 nerfstudio / sdfstudio SDF networks
(``config["layout"] == "nerfstudio"``, :class:`~hnf_cli.fields.nerfstudio_sdf.NerfstudioSdfConfig`),
version 4 the Neuralangelo, instant-nsr-pl and NeuS SDF networks (layouts ``neuralangelo``,
``instant-nsr-pl``, ``neus``).
Each file is written with the oldest version that holds its layout (native 1, tcnn 2), so
older hnf versions keep reading them."""
LAYOUT_VERSIONS = {"native": 1, "tcnn": 2, "nerfstudio": 3, "neuralangelo": 4, "instant-nsr-pl": 4, "neus": 4}

FOREIGN_LAYOUTS: dict[str, str] = {"nerfstudio": "hnf_cli.fields.nerfstudio_sdf",
                                   "neuralangelo": "hnf_cli.fields.neuralangelo_sdf",
                                   "instant-nsr-pl": "hnf_cli.fields.instant_nsr_sdf",
                                   "neus": "hnf_cli.fields.neus_sdf"}
"""Layouts of networks rebuilt from other frameworks (``config["layout"]``) -> the module that
defines them. Each such module has ``LAYOUT``: a :class:`ForeignLayout`. A new layout adds its
module here and its checkpoint version to :data:`LAYOUT_VERSIONS` (and raises FORMAT_VERSION)."""


@dataclass(frozen=True)
class ForeignLayout:
    """How a checkpoint holds a network of another framework's architecture."""

    config_class: Any
    """Typed settings dataclass with ``from_dict(dict)`` (validated) and ``to_dict()``: for the
    network modules, :func:`settings_from_dict` and :func:`settings_to_dict`."""
    module_class: Any
    """``module_class(settings)``: the nn.Module (its ``config`` attribute is the settings)."""
    parameter_shapes: Any
    """``settings -> {name: torch.Size}`` of every weight, from the settings alone."""
    describe: Any
    """``settings -> str``: one line for ``hnf info`` and reports."""


MAX_LIST_SETTING = 64
"""Entries a list-valued network setting (skip layers, a frame rotation) may have in a file."""


def settings_to_dict(settings: Any) -> dict[str, Any]:
    """A foreign network's settings dataclass as checkpoint data (its tuples as lists)."""
    return {name: list(value) if isinstance(value, tuple) else value for name, value in asdict(settings).items()}


def settings_from_dict(settings_class: Any, data: Any) -> Any:
    """``settings_class`` from checkpoint data, validated (``.validated()``): a table of its own
    keys only, each tuple setting given as a list of at most :data:`MAX_LIST_SETTING` entries.

    >>> from hnf_cli.fields.neus_sdf import NeusSdfConfig
    >>> settings_from_dict(NeusSdfConfig, {"skip_in": [4]}).skip_in
    (4,)
    """
    if not isinstance(data, dict):
        raise HnfUsageError("the field config is not a table")
    known = {f.name: f for f in dataclass_fields(settings_class)}
    unknown = sorted(map(str, set(data) - set(known)))
    if unknown:
        raise HnfUsageError(f"unknown field settings {unknown[:3]}")
    values = dict(data)
    for name, value in data.items():
        if str(known[name].type).startswith("tuple"):
            if not isinstance(value, (list, tuple)) or len(value) > MAX_LIST_SETTING:
                raise HnfUsageError(f"the field setting {name} must be a list of at most {MAX_LIST_SETTING} entries")
            values[name] = tuple(value)
    try:
        return settings_class(**values).validated()
    except TypeError as exc:  # a value of the wrong type that a check compared or did arithmetic with
        raise HnfUsageError(f"the field settings are not usable ({exc})") from None


def foreign_layout(name: str) -> ForeignLayout | None:
    """The :class:`ForeignLayout` of ``config["layout"] == name``, or None (a hybrid field)."""
    import importlib

    module = FOREIGN_LAYOUTS.get(name) if isinstance(name, str) else None
    return importlib.import_module(module).LAYOUT if module else None


@dataclass
class Checkpoint:
    """An in-memory checkpoint: the field plus everything needed to use it."""

    field: HybridField
    center: list[float]
    scale: float
    source: dict[str, Any]
    training: dict[str, Any] = field(default_factory=dict)
    parent: dict[str, Any] | None = None
    sha256: str | None = None  # of the file it was loaded from

    @property
    def config(self) -> FieldConfig:
        return self.field.config

    def normalized_field(self) -> NormalizedField:
        """The field in the original frame (see :class:`NormalizedField`)."""
        return NormalizedField(self.field, torch.tensor(self.center), self.scale)

    def to_dict(self) -> dict[str, Any]:
        state = {k: v.detach().cpu().contiguous() for k, v in self.field.state_dict().items()}
        return {
            "format": FORMAT_NAME,
            "version": LAYOUT_VERSIONS[self.config.layout],
            "hnf_version": __version__,
            "config": self.config.to_dict(),
            "state_dict": state,
            "normalization": {"center": [float(c) for c in self.center], "scale": float(self.scale)},
            "source": self.source,
            "training": self.training,
            "parent": self.parent,
        }


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_checkpoint(checkpoint: Checkpoint, path: str | Path, *, force: bool = False) -> str:
    """Write ``checkpoint`` to ``path`` atomically (temp file + rename); return its sha256.

    An existing file is refused unless ``force``.
    """
    buffer = io.BytesIO()
    torch.save(checkpoint.to_dict(), buffer)
    data = buffer.getvalue()
    with atomic_output(path, force=force) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
    return hashlib.sha256(data).hexdigest()


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu", *,
                    max_memory_mb: float | None = None) -> Checkpoint:
    """Load and validate an hnf checkpoint; raise :class:`HnfError` with a clear reason.

    Nothing the file declares is allocated before it is checked: the archive's members
    (stored, not compressed, within the file's size), the config's sizes
    (:meth:`FieldConfig.validated`), the field's memory against the budget
    (``max_memory_mb``, else :func:`hnf_cli.io.limits.memory_budget_bytes`'s default) and
    every weight's shape against the config.
    """
    path = Path(path)
    recreate = "re-create it with `hnf train` (or `hnf finetune`)"
    if not path.exists():
        raise HnfFileNotFoundError(f"checkpoint {path} does not exist; check the path (`hnf train` writes "
                                   "checkpoints)")
    if path.is_dir():
        raise HnfError(f"checkpoint {path} is a folder, not a file; pass the .ckpt file inside it")
    # a device, FIFO or socket is refused unopened: /dev/zero would read until out of memory, a FIFO block
    if check_regular_file(path, "checkpoint") == 0:
        raise HnfError(f"checkpoint {path} is empty (0 bytes); {recreate}")
    if not zipfile.is_zipfile(path):
        raise HnfError(f"{path} is not an hnf checkpoint (not a torch zip archive; corrupt or truncated?); "
                       f"{recreate}")
    budget = memory_budget_bytes(max_memory_mb)
    check_torch_archive(path, budget, "checkpoint", recreate)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # weights_only refused a pickled object other than tensors and plain values: the file
        # could run code if loaded unsafely, so it is not loaded at all
        raise HnfError(f"cannot load checkpoint {path} safely: it holds pickled Python objects besides tensors "
                       f"and plain values (loading it could run code), so it was not loaded; {recreate}") from None
    except Exception as exc:  # torch raises many types here; all mean "not loadable safely"
        raise HnfError(f"cannot load checkpoint {path} safely ({_reason(exc)}); is it corrupt or truncated? "
                       f"{recreate}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        raise HnfError(f"{path} is not an hnf field checkpoint (format tag missing); was it written by `hnf train`?")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise HnfError(f"checkpoint {path} has no valid format version; {recreate}")
    if version > FORMAT_VERSION:
        raise HnfError(f"checkpoint {path} has format version {version}, newer than this hnf supports "
                       f"({FORMAT_VERSION}); upgrade hnf")
    try:
        config, memory, shapes, build = _field_kind(data["config"])
        check_allocation(f"checkpoint {path}: field {_describe(config)}", memory, budget, "a corrupt or crafted "
                         f"config? {recreate}, or raise the budget (HNF_MAX_MEMORY_MB, or --max-memory where a command "
                         "has it)")
        mismatch = weights_mismatch(data["state_dict"], shapes(config))
        if mismatch:
            raise HnfError(f"checkpoint {path} is damaged: its weights do not match its field config "
                           f"({config.arch}: {mismatch}); {recreate}")
        module = build(config)
        try:
            module.load_state_dict(data["state_dict"])
        except (RuntimeError, TypeError, AttributeError):
            raise HnfError(f"checkpoint {path} is damaged: its weights do not match its field config "
                           f"({config.arch}); {recreate}") from None
        norm = data["normalization"]
        center = [float(c) for c in norm["center"]]
        scale = float(norm["scale"])
    except HnfUsageError as exc:  # a bad config inside the file is the file's fault: exit 1, not 2
        raise HnfError(f"checkpoint {path} has an invalid field config ({exc}); {recreate}") from None
    except HnfError:
        raise
    except Exception as exc:
        raise HnfError(f"checkpoint {path} is damaged ({type(exc).__name__}: {_reason(exc)}); {recreate}") from None
    if len(center) != config.dim or not all(math.isfinite(c) for c in center) or not (
            scale > 0 and math.isfinite(scale)):
        raise HnfError(f"checkpoint {path} has an invalid normalisation transform (centre {center}, scale {scale}); "
                       f"{recreate}")
    bad = [name for name, value in module.state_dict().items()
           if value.is_floating_point() and not bool(torch.isfinite(value).all())]
    if bad:
        raise HnfError(f"checkpoint {path} holds NaN or infinite weights ({', '.join(bad[:3])}), so training "
                       f"diverged; {recreate} and a lower --lr")
    if not isinstance(data.get("source") or {}, dict):
        raise HnfError(f"checkpoint {path} is damaged: its source record is a {type(data['source']).__name__}, not a "
                       f"table; {recreate}")
    module.to(device).eval()
    return Checkpoint(field=module, center=center, scale=scale, source=data.get("source") or {},
                      training=data.get("training") or {}, parent=data.get("parent"),
                      sha256=file_sha256(path))


def _field_kind(config: Any) -> tuple[Any, int, Any, Any]:
    """(config, bytes of its weights, its weight shapes (a function of the config), module
    class) of a checkpoint's config dict: a hybrid field, or a nerfstudio SDF network (layout
    ``nerfstudio``). The bytes come from the config alone, before anything is built."""
    foreign = foreign_layout(config.get("layout")) if isinstance(config, dict) else None
    if foreign is not None:
        settings = foreign.config_class.from_dict(config)
        shapes = foreign.parameter_shapes(settings)
        return settings, 4 * sum(s.numel() for s in shapes.values()), foreign.parameter_shapes, foreign.module_class
    settings = FieldConfig.from_dict(config)
    return settings, field_memory_bytes(settings), parameter_shapes, HybridField


def _describe(config: Any) -> str:
    foreign = foreign_layout(config.layout)
    if foreign is not None:
        return foreign.describe(config)
    if config.arch == "triplane":
        return f"triplane {config.max_res}^2 x {config.features}"
    size = f", 2^{config.log2_table_size} rows" if config.arch == "ngp" else ""
    return (f"{config.arch} {config.levels} levels x {config.features} features, resolution "
            f"{config.min_res}..{config.max_res}{size}, MLP {config.layers} x {config.hidden}")


def weights_mismatch(state: Any, expected: dict[str, torch.Size]) -> str | None:
    """What differs between a file's state dict and the config's weight shapes, or None."""
    if not isinstance(state, dict):
        return "the weights are not a name -> tensor table"
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    if missing or extra:
        return f"missing {missing[:3]}, unexpected {extra[:3]}"
    for name, shape in expected.items():
        value = state[name]
        if not isinstance(value, torch.Tensor):
            return f"{name} is not a tensor"
        if value.layout != torch.strided:
            return f"{name} is a {str(value.layout).removeprefix('torch.')} tensor, not a dense (strided) one"
        if value.device.type != "cpu":
            return f"{name} is a {value.device.type} tensor, not one on the CPU (a meta tensor holds no values)"
        if value.shape != shape:
            return f"{name} has shape {tuple(value.shape)}, the config needs {tuple(shape)}"
        if not value.is_floating_point():
            return f"{name} holds {value.dtype}, not floats"
        if value.dtype not in WEIGHT_DTYPES:
            return (f"{name} holds {str(value.dtype).removeprefix('torch.')}, not one of "
                    f"{', '.join(str(d).removeprefix('torch.') for d in WEIGHT_DTYPES)}")
    return None


WEIGHT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
"""Float types a checkpoint's weights may hold (float8 and complex are refused: no field trains in them)."""


def _reason(exc: BaseException) -> str:
    """The first line of an exception's message (at most 160 characters), or its type."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    return lines[0][:160] if lines else type(exc).__name__
