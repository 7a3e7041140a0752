"""nerfstudio and sdfstudio SDF runs (``outputs/DATA/METHOD/TIMESTAMP/``) read without nerfstudio.

A run folder holds ``config.yml`` (the trainer's config, ``yaml.dump`` of Python dataclasses:
``!!python/object:...`` tags) and ``nerfstudio_models/step-NNNNNNNNN.ckpt`` (sdfstudio:
``sdfstudio_models/``), a ``torch.save`` dict whose ``pipeline`` holds the model's weights,
the SDF network's under ``_model.field.``. hnf takes the run folder, its ``config.yml`` or a
checkpoint in it, and:

- parses ``config.yml`` with a YAML loader that builds no Python objects: every
  ``!!python/...`` tag becomes a plain mapping, list or string (never ``yaml.Loader``);
- takes the SDF field's settings from ``pipeline.model.sdf_field`` (a model without one, a
  NeRF, is refused) and checks ``--step N``'s checkpoint (default: the latest) with
  ``torch.load(weights_only=True)`` after the archive checks every reader makes;
- rebuilds the network with hnf's own code (:class:`~hnf_cli.fields.nerfstudio_sdf.NerfstudioSdf`,
  its grid in tiny-cuda-nn's layout), SDF channel only;
- takes the frame from ``dataparser_transforms.json`` when the run has one that is not the
  identity (points in the data's original frame: ``x_scene = scale (R x + t)``), else the
  run's scene frame (what nerfstudio renders); ``--frame`` overrides both.
"""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint, weights_mismatch
from hnf_cli.fields.nerfstudio_sdf import NerfstudioSdf, NerfstudioSdfConfig, nerfstudio_parameter_shapes
from hnf_cli.io.limits import check_allocation, check_torch_archive, memory_budget_bytes
from hnf_cli.io.safe_json import parse_json

__all__ = ["find_run", "is_run", "load_run_config", "read_nerfstudio_run", "sdf_field_config"]

CONFIG_NAMES = ("config.yml", "config.yaml")
MODEL_DIRS = ("nerfstudio_models", "sdfstudio_models")
FIELD_PREFIX = "_model.field."
MAX_CONFIG_BYTES = 4 * 2**20
STEP = re.compile(r"step-(\d+)\.ckpt\Z")
FIX = "pass the run folder nerfstudio / sdfstudio wrote (config.yml and nerfstudio_models/step-*.ckpt)"


def find_run(path: Path) -> tuple[Path, Path | None] | None:
    """(config.yml, checkpoint given or None) when ``path`` is a run folder, its config or one
    of its checkpoints; else None."""
    path = Path(path)
    if path.is_dir():
        for name in CONFIG_NAMES:
            if (path / name).is_file():
                return path / name, None
        return None
    if path.suffix.lower() in (".yml", ".yaml") and path.is_file():
        return path, None
    if path.suffix == ".ckpt" and path.parent.name in MODEL_DIRS:
        for name in CONFIG_NAMES:
            if (path.parent.parent / name).is_file():
                return path.parent.parent / name, path
    return None


def is_run(path: Path) -> bool:
    """Whether :func:`find_run` recognises ``path``."""
    return find_run(path) is not None


def _loader() -> type:
    import yaml

    class PlainLoader(yaml.SafeLoader):
        """SafeLoader that reads Python tags as data: objects become mappings (with their class
        name under ``__class__``), applications their arguments, names their dotted name."""

    def construct(loader: Any, node: Any) -> Any:
        if isinstance(node, yaml.MappingNode):
            return loader.construct_mapping(node, deep=True)
        if isinstance(node, yaml.SequenceNode):
            return loader.construct_sequence(node, deep=True)
        return loader.construct_scalar(node)

    def python_object(loader: Any, suffix: str, node: Any) -> Any:
        value = construct(loader, node)
        if isinstance(value, dict):
            return {**value, "__class__": suffix}
        return value

    def python_apply(loader: Any, suffix: str, node: Any) -> Any:
        value = construct(loader, node)
        args = value.get("args", []) if isinstance(value, dict) else value
        if suffix.split(".")[-1].endswith("Path"):  # pathlib.PosixPath (3.11: parts; 3.13: one string)
            parts = args if isinstance(args, list) else [args]
            return "/".join(str(p) for p in parts) if parts else "."
        return {"__apply__": suffix, "args": args}

    def python_name(loader: Any, suffix: str, node: Any) -> Any:
        return suffix

    def python_scalar(loader: Any, suffix: str, node: Any) -> Any:
        return construct(loader, node)  # !!python/tuple, /str, /bool, ...: the plain value

    prefix = "tag:yaml.org,2002:python/"
    PlainLoader.add_multi_constructor(prefix + "object/apply:", python_apply)
    PlainLoader.add_multi_constructor(prefix + "object/new:", python_apply)
    PlainLoader.add_multi_constructor(prefix + "object:", python_object)
    PlainLoader.add_multi_constructor(prefix + "name:", python_name)
    PlainLoader.add_multi_constructor(prefix + "module:", python_name)
    PlainLoader.add_multi_constructor(prefix, python_scalar)
    return PlainLoader


def load_run_config(path: Path) -> dict[str, Any]:
    """``config.yml`` as plain data (no Python object is constructed)."""
    import yaml

    size = path.stat().st_size
    if size > MAX_CONFIG_BYTES:
        raise HnfError(f"{path} is {size} bytes, far larger than a nerfstudio config; {FIX}")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_loader())  # noqa: S506 - builds plain data only
    except (yaml.YAMLError, UnicodeDecodeError, RecursionError, ValueError, TypeError) as exc:
        reason = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise HnfError(f"{path} is not a readable nerfstudio config ({reason}); {FIX}") from None
    if not isinstance(data, dict):
        raise HnfError(f"{path} is not a nerfstudio config (not a mapping); {FIX}")
    return data


def _table(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def sdf_field_config(config: dict[str, Any], what: str) -> tuple[NerfstudioSdfConfig, dict[str, Any]]:
    """The network settings of a run's ``pipeline.model.sdf_field`` and a summary of the run."""
    model = _table(_table(config.get("pipeline")).get("model"))
    model_class = str(model.get("__class__", "?")).split(".")[-1]
    field = model.get("sdf_field")
    if not isinstance(field, dict):
        raise HnfError(f"{what} is a {config.get('method_name', model_class)} run ({model_class}) without an SDF "
                       "field (a NeRF's density is not a signed distance); hnf reads nerfstudio / sdfstudio SDF "
                       "models (neus-facto, bakedangelo, monosdf, volsdf, neuralangelo, ...)")
    field_class = str(field.get("__class__", "SDFFieldConfig")).split(".")[-1]
    if field_class != "SDFFieldConfig":
        raise HnfError(f"{what}: the SDF field is a {field_class}, which hnf does not know (it reads SDFFieldConfig)")
    sdfstudio = "hash_features_per_level" in field or "position_encoding_max_degree" in field \
        or str(config.get("__class__", "")).endswith("base_config.Config")
    encoding = field.get("encoding_type", "hash")
    if encoding != "hash":
        raise HnfError(f"{what}: the SDF field's encoding_type is {encoding!r}; hnf reads the hash (tiny-cuda-nn "
                       "grid) encoding")
    if field.get("off_axis"):
        raise HnfError(f"{what}: the SDF field uses off_axis positional encoding, which hnf does not read")

    def get(key: str, default: Any) -> Any:
        return field.get(key, default)

    values = {
        "flavour": "sdfstudio" if sdfstudio else "nerfstudio",
        "num_layers": get("num_layers", 8), "hidden_dim": get("hidden_dim", 256),
        "geo_feat_dim": get("geo_feat_dim", 256), "use_grid_feature": bool(get("use_grid_feature", not sdfstudio)),
        "grid_type": "Hash" if (sdfstudio or get("use_hash", True)) else "Dense",
        "num_levels": get("num_levels", 16), "log2_hashmap_size": get("log2_hashmap_size", 19),
        "base_res": get("base_res", 16), "max_res": get("max_res", 2048),
        "features_per_level": get("hash_features_per_level" if sdfstudio else "features_per_level", 2),
        "smoothstep": bool(get("hash_smoothstep" if sdfstudio else "smoothstep", True)),
        "pe_frequencies": get("position_encoding_max_degree", 6) if sdfstudio else 6,
        "use_position_encoding": bool(get("use_position_encoding", True)),
        "weight_norm": bool(get("weight_norm", True)),
        "contraction": {"inf": "inf", "l2": "l2", "none": "none"}.get(
            str(model.get("scene_contraction_norm", "inf")), "inf") if sdfstudio else "inf",
    }
    try:
        settings = NerfstudioSdfConfig(**values).validated()
    except (HnfUsageError, TypeError) as exc:
        raise HnfError(f"{what}: the SDF field's settings are not usable ({exc})") from None
    summary = {"method": config.get("method_name"), "model": model_class, "flavour": values["flavour"]}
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
    check_torch_archive(path, budget, "nerfstudio checkpoint", fix)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - unsafe (pickled objects) or damaged: either way not loaded
        reason = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise HnfError(f"cannot load nerfstudio checkpoint {path} safely ({reason}); {fix}") from None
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


def dataparser_frame(run: Path) -> tuple[tuple[float, ...], list[float], float] | None:
    """(rotation R row-major, centre -R^T t, scale s) of ``dataparser_transforms.json``
    (``x_scene = s (R x + t)``), or None without the file or for the identity."""
    path = run / "dataparser_transforms.json"
    if not path.is_file():
        return None
    data = parse_json(path.read_bytes()[: 2**20], f"{path}", fix="re-run nerfstudio's dataparser or delete it")
    transform, scale = (data.get("transform"), data.get("scale")) if isinstance(data, dict) else (None, None)
    try:
        matrix = torch.tensor(transform, dtype=torch.float64)
        scale = float(scale)
    except (TypeError, ValueError, RuntimeError):
        raise HnfError(f"{path} has no 3x4 transform and scale") from None
    if matrix.shape != (3, 4) or not bool(torch.isfinite(matrix).all()) or not (scale > 0 and math.isfinite(scale)):
        raise HnfError(f"{path}: the transform must be 3x4 finite numbers and the scale positive")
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
