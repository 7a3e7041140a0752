"""nerfstudio and sdfstudio SDF runs (``outputs/DATA/METHOD/TIMESTAMP/``) read without nerfstudio.

A run folder holds ``config.yml`` (the trainer's config, ``yaml.dump`` of Python dataclasses:
``!!python/object:...`` tags) and ``nerfstudio_models/step-NNNNNNNNN.ckpt`` (sdfstudio:
``sdfstudio_models/``), a ``torch.save`` dict whose ``pipeline`` holds the model's weights,
the SDF network's under ``_model.field.``. hnf takes the run folder, its ``config.yml`` or a
checkpoint in it, and:

- parses ``config.yml`` with :func:`~hnf_cli.io.safe_yaml.load_plain_yaml`, which builds no
  Python objects (every ``!!python/...`` tag becomes a plain mapping, list or string; never
  ``yaml.Loader``) and bounds its size, depth and expanded aliases;
- takes the SDF field's settings from ``pipeline.model.sdf_field`` (a model without one, a
  NeRF, is refused; so is a field whose ``__class__`` / ``_target`` is not nerfstudio's or
  sdfstudio's SDFField), each key declared in a :class:`~hnf_cli.interop.config_schema.Setting`
  table and checked (strict types, ranges) before it is used, and checks ``--step N``'s
  checkpoint (default: the latest) with ``torch.load(weights_only=True)`` after the archive
  checks every reader makes;
- rebuilds the network with hnf's own code (:class:`~hnf_cli.fields.nerfstudio_sdf.NerfstudioSdf`,
  its grid in tiny-cuda-nn's layout), SDF channel only;
- takes the frame from ``dataparser_transforms.json`` when the run has one that is not the
  identity (points in the data's original frame: ``x_scene = scale (R x + t)``), else the
  run's scene frame (what nerfstudio renders); ``--frame`` overrides both.
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint, weights_mismatch
from hnf_cli.fields.nerfstudio_sdf import NerfstudioSdf, NerfstudioSdfConfig, nerfstudio_parameter_shapes
from hnf_cli.interop.config_schema import Setting, read_settings, short
from hnf_cli.interop.runs import load_trainer_checkpoint
from hnf_cli.io.limits import check_allocation, check_regular_file, memory_budget_bytes
from hnf_cli.io.safe_json import parse_json
from hnf_cli.io.safe_yaml import load_plain_yaml

__all__ = ["find_run", "is_run", "load_run_config", "read_nerfstudio_run", "sdf_field_config"]

CONFIG_NAMES = ("config.yml", "config.yaml")
MODEL_DIRS = ("nerfstudio_models", "sdfstudio_models")
FIELD_PREFIX = "_model.field."
MAX_CONFIG_BYTES = 4 * 2**20
STEP = re.compile(r"step-([0-9]+)\.ckpt\Z")
CONFIG_MARK = b"!!python/object:nerfstudio."
"""What a nerfstudio / sdfstudio ``config.yml`` holds in its first line (sdfstudio's package is
also named ``nerfstudio``)."""
FIX = "pass the run folder nerfstudio / sdfstudio wrote (config.yml and nerfstudio_models/step-*.ckpt)"


def _has_model_dir(run: Path) -> bool:
    return any((run / name).is_dir() for name in MODEL_DIRS)


def _names_nerfstudio(config: Path) -> bool:
    """Whether a regular file's first 4 kB hold nerfstudio's tags (``yaml.dump`` writes its root's first)."""
    try:
        if not config.is_file():
            return False
        with config.open("rb") as handle:
            return CONFIG_MARK in handle.read(4096)
    except OSError:
        return False


def find_run(path: Path) -> tuple[Path, Path | None] | None:
    """(config.yml, checkpoint given or None) when ``path`` is a run folder, its config or one
    of its checkpoints; else None.

    A config counts when its folder holds ``nerfstudio_models/`` (or ``sdfstudio_models/``) or it
    names nerfstudio's classes; one that is not a regular file is recognised too (the reader then
    says what it is), so that other frameworks' ``config.yaml`` are left to their readers.
    """
    path = Path(path)
    if path.suffix.lower() in (".yml", ".yaml"):
        if path.exists() and (_has_model_dir(path.parent) or _names_nerfstudio(path)):
            return path, None
        return None
    if path.is_dir():
        for name in CONFIG_NAMES:
            if (path / name).exists() and (_has_model_dir(path) or _names_nerfstudio(path / name)):
                return path / name, None
        return None
    if path.suffix == ".ckpt" and path.parent.name in MODEL_DIRS:
        for name in CONFIG_NAMES:
            if (path.parent.parent / name).exists():
                return path.parent.parent / name, path
    return None


def is_run(path: Path) -> bool:
    """Whether :func:`find_run` recognises ``path``."""
    return find_run(path) is not None


def load_run_config(path: Path) -> dict[str, Any]:
    """``config.yml`` as plain data (no Python object is constructed; bounded, see
    :func:`~hnf_cli.io.safe_yaml.load_plain_yaml`)."""
    data = load_plain_yaml(path, "nerfstudio config", FIX, max_bytes=MAX_CONFIG_BYTES)
    if not isinstance(data, dict):
        raise HnfError(f"nerfstudio config {path} is not a nerfstudio config (it holds {short(data)}, not a "
                       f"mapping); {FIX}")
    return data


def _table(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


SDF_FIELD_CLASSES = {"nerfstudio.fields.sdf_field.SDFFieldConfig": "nerfstudio.fields.sdf_field.SDFField"}
"""The field configs hnf reads (``__class__`` tag -> its ``_target``): nerfstudio's and sdfstudio's
(whose package is also named ``nerfstudio``) SDFField."""

COMMON_SETTINGS = (
    Setting("num_layers", int, 8, low=1, high=32), Setting("hidden_dim", int, 256, low=1, high=4096),
    Setting("geo_feat_dim", int, 256, low=0, high=4096), Setting("num_levels", int, 16, low=1, high=64),
    Setting("log2_hashmap_size", int, 19, low=4, high=30), Setting("base_res", int, 16, low=1, high=2**16),
    Setting("max_res", int, 2048, low=1, high=2**20), Setting("use_position_encoding", bool, True),
    Setting("weight_norm", bool, True), Setting("encoding_type", str, "hash"), Setting("off_axis", bool, False))
"""``sdf_field`` keys both flavours use (ranges: those :class:`NerfstudioSdfConfig` accepts)."""
NERFSTUDIO_SETTINGS = COMMON_SETTINGS + (
    Setting("use_grid_feature", bool, True), Setting("use_hash", bool, True),
    Setting("features_per_level", int, 2, low=1, high=64), Setting("smoothstep", bool, True))
"""nerfstudio's ``SDFFieldConfig`` keys (``yaml.dump`` writes them all; the defaults serve
hand-written configs)."""
SDFSTUDIO_SETTINGS = COMMON_SETTINGS + (
    Setting("use_grid_feature", bool, False),
    Setting("hash_features_per_level", int, 2, low=1, high=64, name="features_per_level"),
    Setting("hash_smoothstep", bool, True, name="smoothstep"),
    Setting("position_encoding_max_degree", int, 6, low=0, high=32, name="pe_frequencies"))
"""sdfstudio's ``SDFFieldConfig`` keys."""
SDFSTUDIO_MODEL_SETTINGS = (
    Setting("scene_contraction_norm", str, "inf", choices=("inf", "l2", "none"), name="contraction"),)
"""sdfstudio's ``pipeline.model`` keys (nerfstudio's SurfaceModel always contracts with the inf norm)."""
SETTINGS_FIX = "is it the config.yml nerfstudio / sdfstudio's trainer wrote?"


def _dotted(value: Any) -> str:
    """A class name from a config for a message: itself when it is a short dotted name, else :func:`short`."""
    if isinstance(value, str) and re.fullmatch(r"[\w.+-]{1,100}", value):
        return value
    return short(value)


def _run_description(config: dict[str, Any], model: dict[str, Any]) -> str:
    method, model_class = config.get("method_name"), model.get("__class__")
    model_name = _dotted(model_class).split(".")[-1] if isinstance(model_class, str) else None
    if method is not None:
        return f"a {_dotted(method)} run" + (f" ({model_name})" if model_name else "")
    return f"a run of {model_name}" if model_name else "a run whose config names no method"


def _check_field_class(field: dict[str, Any], what: str) -> None:
    """Refuse a field whose ``__class__`` tag or ``_target`` is not an SDF field hnf reads."""
    known = ", ".join(SDF_FIELD_CLASSES)
    tag, target = field.get("__class__"), field.get("_target")
    if tag is not None and tag not in SDF_FIELD_CLASSES:
        raise HnfError(f"{what}: the SDF field is a {_dotted(tag)}, which hnf does not know (it reads {known})")
    targets = [SDF_FIELD_CLASSES[tag]] if tag is not None else list(SDF_FIELD_CLASSES.values())
    if "_target" in field and target not in targets:
        raise HnfError(f"{what}: the SDF field's _target is {_dotted(target)}, not a field hnf reads (it reads "
                       f"{', '.join(targets)})")


def sdf_field_config(config: dict[str, Any], what: str) -> tuple[NerfstudioSdfConfig, dict[str, Any]]:
    """The network settings of a run's ``pipeline.model.sdf_field`` and a summary of the run.

    Every key used is declared in :data:`NERFSTUDIO_SETTINGS` / :data:`SDFSTUDIO_SETTINGS` and checked
    (strict types, ranges) by :func:`~hnf_cli.interop.config_schema.read_settings` before it is used.
    """
    model = _table(_table(config.get("pipeline")).get("model"))
    field = model.get("sdf_field")
    if not isinstance(field, dict):
        raise HnfError(f"{what} is {_run_description(config, model)}, without an SDF field (a NeRF's density is not "
                       "a signed distance); hnf reads nerfstudio / sdfstudio SDF models (neus-facto, bakedangelo, "
                       "monosdf, volsdf, neuralangelo, ...)")
    _check_field_class(field, what)
    root_class = config.get("__class__")
    sdfstudio = "hash_features_per_level" in field or "position_encoding_max_degree" in field \
        or (isinstance(root_class, str) and root_class.endswith("base_config.Config"))
    read = read_settings(field, SDFSTUDIO_SETTINGS if sdfstudio else NERFSTUDIO_SETTINGS,
                         f"{what}: the SDF field's settings", SETTINGS_FIX)
    if read["encoding_type"] != "hash":
        raise HnfError(f"{what}: the SDF field's encoding_type is {short(read['encoding_type'])}; hnf reads the "
                       "hash (tiny-cuda-nn grid) encoding")
    if read["off_axis"]:
        raise HnfError(f"{what}: the SDF field uses off_axis positional encoding, which hnf does not read")
    contraction = read_settings(model, SDFSTUDIO_MODEL_SETTINGS, f"{what}: the model's settings",
                                SETTINGS_FIX)["contraction"] if sdfstudio else "inf"
    values = {
        "flavour": "sdfstudio" if sdfstudio else "nerfstudio",
        **{key: read[key] for key in ("num_layers", "hidden_dim", "geo_feat_dim", "use_grid_feature", "num_levels",
                                      "log2_hashmap_size", "base_res", "max_res", "features_per_level", "smoothstep",
                                      "use_position_encoding", "weight_norm")},
        "grid_type": "Hash" if (sdfstudio or read["use_hash"]) else "Dense",
        "pe_frequencies": read["pe_frequencies"] if sdfstudio else 6,
        "contraction": contraction,
    }
    try:
        settings = NerfstudioSdfConfig(**values).validated()
    except HnfUsageError as exc:
        raise HnfError(f"{what}: the SDF field's settings are not usable ({exc})") from None
    method, model_class = config.get("method_name"), model.get("__class__")
    summary = {"method": method[:200] if isinstance(method, str) else None,
               "model": model_class.split(".")[-1][:200] if isinstance(model_class, str) else "?",
               "flavour": values["flavour"]}
    return settings, summary


def _model_dir(config_path: Path, config: dict[str, Any]) -> Path:
    run = config_path.parent
    for relative in (config.get("relative_model_dir"), _table(config.get("trainer")).get("relative_model_dir")):
        if isinstance(relative, str) and relative not in ("", ".") and (run / relative).is_dir():
            return run / relative
    for name in MODEL_DIRS:
        if (run / name).is_dir():
            return run / name
    raise HnfError(f"{run} has no checkpoint folder ({' or '.join(MODEL_DIRS)}); was the run saved? {FIX}")


def checkpoint_of(config_path: Path, config: dict[str, Any], step: int | None) -> tuple[Path, int]:
    """The checkpoint of ``step`` (default: the latest) and its step number."""
    folder = _model_dir(config_path, config)
    steps = {int(m.group(1)): p for p in folder.iterdir() if (m := STEP.match(p.name))}
    if not steps:
        raise HnfError(f"{folder} holds no step-*.ckpt checkpoint; {FIX}")
    if step is None:
        step = max(steps)
    elif step not in steps:
        shown = ", ".join(str(s) for s in sorted(steps)[-5:])
        raise HnfUsageError(f"--step {step}: {folder} has no checkpoint of that step (it has {shown})")
    return steps[step], step


def _field_weights(path: Path, budget: int) -> dict[str, torch.Tensor]:
    fix = "pass a checkpoint nerfstudio's trainer wrote"
    data = load_trainer_checkpoint(path, budget, "nerfstudio checkpoint", fix)
    pipeline = data.get("pipeline") if isinstance(data, dict) else None
    if not isinstance(pipeline, dict):
        raise HnfError(f"{path} is not a nerfstudio checkpoint (no 'pipeline' weights); {fix}")
    weights = {}
    for key, value in pipeline.items():
        name = str(key).replace("module.", "")  # DDP wrappers, as nerfstudio's load_pipeline strips them
        if name.startswith(FIELD_PREFIX):
            weights[name[len(FIELD_PREFIX):]] = value
    if not weights:
        raise HnfError(f"{path} holds no {FIELD_PREFIX}* weights; is it the checkpoint of an SDF model? {fix}")
    return weights


DATAPARSER_SCALE = (Setting("scale", float, low=1e-6, high=1e6),)
"""``scale`` of ``dataparser_transforms.json`` (nerfstudio's ``scale_factor``, near 1)."""
MAX_DATAPARSER_ENTRY = 1e8
"""Largest magnitude of a transform entry (a rotation's are at most 1; the translation is in the
data's units)."""


def dataparser_frame(run: Path) -> tuple[tuple[float, ...], list[float], float] | None:
    """(rotation R row-major, centre -R^T t, scale s) of ``dataparser_transforms.json``
    (``x_scene = s (R x + t)``), or None without the file or for the identity."""
    path = run / "dataparser_transforms.json"
    if not path.exists():
        return None
    fix = "re-run nerfstudio's dataparser or delete it"
    if check_regular_file(path, "dataparser transforms") > 2**20:
        raise HnfError(f"{path} is larger than 1 MB, far larger than nerfstudio writes; {fix}")
    data = parse_json(path.read_bytes(), f"{path}", fix=fix)
    if not isinstance(data, dict):
        raise HnfError(f"{path}: must be a mapping with a 3x4 transform and a scale, got {short(data)}; {fix}")
    scale = read_settings(data, DATAPARSER_SCALE, str(path), fix)["scale"]
    transform = data.get("transform")
    if not isinstance(transform, list) or len(transform) != 3 or \
            not all(isinstance(row, list) and len(row) == 4 for row in transform):
        raise HnfError(f"{path}: transform must be 3 rows of 4 numbers, got {short(transform)}; {fix}")
    entries = {f"transform[{i}][{j}]": value for i, row in enumerate(transform) for j, value in enumerate(row)}
    checked = read_settings(entries, [Setting(key, float, low=-MAX_DATAPARSER_ENTRY, high=MAX_DATAPARSER_ENTRY)
                                      for key in entries], str(path), fix)  # strict finite numbers, bounded
    matrix = torch.tensor(list(checked.values()), dtype=torch.float64).reshape(3, 4)
    rotation, translation = matrix[:, :3], matrix[:, 3]
    if not torch.allclose(rotation @ rotation.T, torch.eye(3, dtype=torch.float64), atol=1e-5):
        raise HnfError(f"{path}: the transform's 3x3 part is not a rotation; hnf reads rigid transforms")
    if torch.allclose(rotation, torch.eye(3, dtype=torch.float64)) and float(translation.abs().max()) == 0 \
            and scale == 1.0:
        return None
    center = (-rotation.T @ translation).tolist()
    return tuple(float(v) for v in rotation.reshape(-1)), center, scale


def read_nerfstudio_run(path: Path, *, step: int | None = None, scene_frame: bool = False,
                        max_memory_mb: float | None = None) -> Checkpoint:
    """The SDF of a nerfstudio / sdfstudio run as a :class:`Checkpoint` (see the module doc).

    ``scene_frame`` ignores ``dataparser_transforms.json`` (``--frame`` was given).
    """
    found = find_run(path)
    if found is None:
        raise HnfError(f"{path} is not a nerfstudio / sdfstudio run; {FIX}")
    config_path, given = found
    what = f"nerfstudio run {config_path.parent}"
    config = load_run_config(config_path)
    settings, summary = sdf_field_config(config, what)
    if given is not None:
        if step is not None:
            raise HnfUsageError(f"give either the checkpoint {given.name} or --step {step}, not both")
        ckpt_path, step = given, int(STEP.match(given.name).group(1)) if STEP.match(given.name) else -1
    else:
        ckpt_path, step = checkpoint_of(config_path, config, step)
    frame = None if scene_frame else dataparser_frame(config_path.parent)
    if frame is not None:
        settings = replace(settings, frame_rotation=frame[0]).validated()
    budget = memory_budget_bytes(max_memory_mb)
    shapes = nerfstudio_parameter_shapes(settings)
    check_allocation(f"{what}: its SDF network", 4 * sum(s.numel() for s in shapes.values()), budget,
                     "a corrupt or crafted config? raise HNF_MAX_MEMORY_MB if it is real")
    weights = _field_weights(ckpt_path, budget)
    state = {name: weights.get(name) for name in shapes}
    if state["encoding.params"] is None and not settings.use_grid_feature:
        state["encoding.params"] = torch.zeros(shapes["encoding.params"])  # unused without grid features
    mismatch = weights_mismatch({k: v for k, v in state.items() if v is not None}, shapes)
    if mismatch:
        raise HnfError(f"{what}: the weights of {ckpt_path.name} do not match its config.yml ({mismatch}); were "
                       "they saved by another run?")
    module = NerfstudioSdf(settings)
    module.load_state_dict({k: v.to(torch.float32) for k, v in state.items()})
    bad = [k for k, v in module.state_dict().items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise HnfError(f"{what}: {ckpt_path.name} holds NaN or infinite weights ({', '.join(bad[:3])})")
    center, scale = ([0.0, 0.0, 0.0], 1.0) if frame is None else (frame[1], frame[2])
    frame_text = ("the run's scene frame (what nerfstudio renders)" if frame is None else
                  "the data's original frame (dataparser_transforms.json: x_scene = scale (R x + t))")
    if scene_frame:
        frame_text = "as --frame gives it, in the run's scene coordinates"
    source = {"kind": "import", "run": str(config_path.parent), "config": str(config_path),
              "checkpoint": str(ckpt_path), "step": step, **summary, "frame": frame_text}
    return Checkpoint(field=module, center=center, scale=scale, source=source)
