"""Neuralangelo log folders (``logs/GROUP/NAME/``) read without Neuralangelo, tinycudann or CUDA.

Neuralangelo's trainer (NVlabs/neuralangelo, imaginaire) writes into its log folder
``config.yaml`` (``yaml.safe_dump`` of the whole config), checkpoints
``epoch_EEEEE_iteration_IIIIIIIII_checkpoint.pt`` and ``latest_checkpoint.txt`` (the name of
the newest). A checkpoint is ``torch.save({"model", "optim", "sched", "epoch", "iteration"})``
with the model's weights under ``module.`` (DDP or imaginaire's WrappedModel;
``module.module.`` with the EMA wrapper), the SDF network's under ``module.neural_sdf.``.
hnf takes the folder, its ``config.yaml`` or a checkpoint in it, and:

- parses ``config.yaml`` as plain data (:func:`~hnf_cli.io.safe_yaml.load_plain_yaml`) and
  checks every setting it uses against :data:`SDF_SETTINGS` & co.;
- picks the checkpoint ``latest_checkpoint.txt`` names (without it, the highest iteration),
  or that of ``--step`` / ``--iteration N``;
- maps the checkpoint with ``torch.load(weights_only=True, mmap=True)`` after the archive
  checks every reader makes and takes only the ``neural_sdf`` tensors: the optimizer state
  and the colour and background networks (most of a 4 GB file) are never read into memory,
  and the grid is used in place (its pages are read as the field touches them);
- rebuilds the SDF with hnf's own code (:class:`~hnf_cli.fields.neuralangelo_sdf.NeuralangeloSdf`),
  with the coarse-to-fine mask of the checkpoint's iteration, as Neuralangelo's
  ``extract_mesh.py`` sets it;
- frames: the field is evaluated in the model's frame. Points are in the data's frame when
  ``transforms.json`` is found (``data.root`` of the config: absolute, or relative to the
  working folder or to one of the log folder's parents), as the dataloader maps the cameras:
  ``x_model = (x - c) / r`` with ``c = sphere_center + readjust.center`` and
  ``r = sphere_radius * readjust.scale``; else in the model frame. ``--frame`` (no
  transforms.json applied) gives any other.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint, weights_mismatch
from hnf_cli.fields.neuralangelo_sdf import (
    ACTIVATIONS,
    NeuralangeloSdf,
    NeuralangeloSdfConfig,
    coarse_to_fine,
    neuralangelo_parameter_shapes,
)
from hnf_cli.interop.config_schema import Setting, read_settings, short
from hnf_cli.interop.runs import load_trainer_checkpoint, names_a_file
from hnf_cli.io.limits import check_allocation, check_regular_file, memory_budget_bytes

__all__ = ["CHECKPOINT", "find_run", "read_neuralangelo_run", "sdf_settings"]

CONFIG_NAME = "config.yaml"
LATEST_POINTER = "latest_checkpoint.txt"
LATEST_CHECKPOINT = "latest_checkpoint.pt"
CHECKPOINT = re.compile(r"epoch_([0-9]+)_iteration_([0-9]+)_checkpoint\.pt\Z")
"""Checkpoint names: ``f"epoch_{epoch:05}_iteration_{iteration:09}_checkpoint.pt"``."""
MAX_TRANSFORMS_BYTES = 256 * 2**20
FIX = "pass the log folder Neuralangelo's trainer wrote (config.yaml and epoch_*_iteration_*_checkpoint.pt)"
LOOKS_FOR = "Neuralangelo (config.yaml + epoch_*_iteration_*_checkpoint.pt, latest_checkpoint.txt)"

MLP_SETTINGS = (Setting("num_layers", int, low=0, high=32), Setting("hidden_dim", int, low=1, high=4096),
                Setting("activ", str, choices=tuple(a + s for a in ACTIVATIONS for s in ("", "_"))),
                Setting("weight_norm", bool), Setting("inside_out", bool, False))
"""``model.object.sdf.mlp`` (the keys Neuralangelo's code reads without a default are required)."""
ENCODING_SETTINGS = (Setting("type", str, choices=("hashgrid", "fourier")), Setting("levels", int, low=2, high=32))
HASHGRID_SETTINGS = (Setting("min_logres", int, low=0, high=16), Setting("max_logres", int, low=0, high=16),
                     Setting("dict_size", int, low=4, high=30), Setting("dim", int, choices=(1, 2, 4, 8)))
COARSE2FINE_SETTINGS = (Setting("enabled", bool),)
SCHEDULE_SETTINGS = (Setting("init_active_level", int, low=1, high=32), Setting("step", int, low=1))
GRADIENT_SETTINGS = (Setting("mode", str, choices=("numerical", "analytical")),)
TAPS_SETTINGS = (Setting("taps", int, choices=(4, 6)),)
SOFTPLUS_SETTINGS = (Setting("beta", float, 1.0, low=1e-6, high=1e6), Setting("threshold", float, 20.0, low=1e-6))
RANGE_SETTINGS = (Setting("low", float), Setting("high", float))
SCHED_SETTINGS = (Setting("warm_up_end", int, low=0),)
EMA_SETTINGS = (Setting("enabled", bool, False),)
READJUST_SETTINGS = (Setting("scale", float, 1.0, low=1e-12),)
TRANSFORMS_SETTINGS = (Setting("sphere_radius", float, low=1e-12),)
MODEL_RADIUS_RANGE = (1e-6, 1e6)
"""Bounds of ``sphere_radius * readjust.scale`` (data units per model unit): a scene is not
smaller than a micrometre in metres nor larger than 1000 km; past them float32 points lose
every digit or overflow."""
MAX_CENTER = 1e6
"""Bound of ``|sphere_center + readjust.center|`` per axis (data units)."""
MAX_RANGE_SPAN = 1e4
"""Bound of the hash grid's ``range`` high - low (model units; Neuralangelo's is [-2, 2])."""


def _has_checkpoints(folder: Path) -> bool:
    try:
        if (folder / LATEST_POINTER).is_file() or (folder / LATEST_CHECKPOINT).is_file():
            return True
        with os.scandir(folder) as entries:
            return any(CHECKPOINT.match(entry.name) for entry in entries)
    except OSError:
        return False


def find_run(path: Path) -> tuple[Path, Path | None] | None:
    """(config.yaml, checkpoint given or None) when ``path`` is a Neuralangelo log folder, its
    ``config.yaml`` or one of its checkpoints (from names only); else None."""
    path = Path(path)
    # config.yaml by name (lstat): a FIFO or device there is named by the reader's
    # check_regular_file, not taken for "not a log folder"
    if path.is_dir():
        return (path / CONFIG_NAME, None) if names_a_file(path / CONFIG_NAME) and _has_checkpoints(path) else None
    if path.name == CONFIG_NAME and names_a_file(path) and _has_checkpoints(path.parent):
        return path, None
    if (CHECKPOINT.match(path.name) or path.name == LATEST_CHECKPOINT) and names_a_file(path.parent / CONFIG_NAME):
        return path.parent / CONFIG_NAME, path
    return None



def _table(parent: Any, key: str, what: str, required: bool = True) -> dict[str, Any]:
    value = parent.get(key) if isinstance(parent, dict) else None
    if value is None and not required:
        return {}
    if not isinstance(value, dict):
        raise HnfError(f"{what}: {key} must be a mapping, got {short(value)}; {FIX}")
    return value


def sdf_settings(config: dict[str, Any], what: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The SDF's settings from ``config.yaml`` (:class:`NeuralangeloSdfConfig` keywords, before
    the coarse-to-fine levels) and the schedule ``(warm_up_end, step, init_active_level)``."""
    sdf = _table(_table(_table(config, "model", what), "object", f"{what}: model"), "sdf", f"{what}: model.object")
    where = f"{what}: model.object.sdf"
    mlp = read_settings(_table(sdf, "mlp", where), MLP_SETTINGS, f"{where}.mlp", FIX)
    encoding_table = _table(sdf, "encoding", where)
    encoding = read_settings(encoding_table, ENCODING_SETTINGS, f"{where}.encoding", FIX)
    if encoding["type"] != "hashgrid":
        raise HnfError(f"{where}.encoding: the SDF uses a {encoding['type']} encoding; hnf reads Neuralangelo's "
                       "hash-grid SDF (encoding.type: hashgrid)")
    grid_table = _table(encoding_table, "hashgrid", f"{where}.encoding")
    grid = read_settings(grid_table, HASHGRID_SETTINGS, f"{where}.encoding.hashgrid", FIX)
    bounds = grid_table.get("range")
    if not isinstance(bounds, list) or len(bounds) != 2:
        raise HnfError(f"{where}.encoding.hashgrid: range must be [low, high], got {short(bounds)}; {FIX}")
    bounds = read_settings({"low": bounds[0], "high": bounds[1]}, RANGE_SETTINGS, f"{where}.encoding.hashgrid.range",
                           FIX)
    if not 0 < bounds["high"] - bounds["low"] <= MAX_RANGE_SPAN:
        raise HnfError(f"{where}.encoding.hashgrid: range must be [low, high] with low < high and high - low at most "
                       f"{MAX_RANGE_SPAN:g}, got [{bounds['low']:g}, {bounds['high']:g}]; {FIX}")
    c2f_table = _table(encoding_table, "coarse2fine", f"{where}.encoding")
    c2f = read_settings(c2f_table, COARSE2FINE_SETTINGS, f"{where}.encoding.coarse2fine", FIX)
    gradient_table = _table(sdf, "gradient", where)
    gradient = read_settings(gradient_table, GRADIENT_SETTINGS, f"{where}.gradient", FIX)
    taps = read_settings(gradient_table, TAPS_SETTINGS, f"{where}.gradient", FIX)["taps"] \
        if gradient["mode"] == "numerical" else 4
    skip = _table(sdf, "mlp", where).get("skip")
    if not isinstance(skip, list) or len(skip) > 64 or any(isinstance(s, bool) or not isinstance(s, int) for s in skip):
        raise HnfError(f"{where}.mlp: skip must be a list of layer numbers, got {short(skip)}; {FIX}")
    params = _table(sdf, "mlp", where).get("activ_params")
    if not isinstance(params, dict):
        raise HnfError(f"{where}.mlp: activ_params must be a mapping, got {short(params)}; {FIX}")
    activation = mlp["activ"].rstrip("_")
    allowed = {"beta", "threshold"} if activation == "softplus" else set()
    if set(params) - allowed:
        raise HnfError(f"{where}.mlp: activ_params {short(sorted(map(str, set(params) - allowed))[0])} is not one "
                       f"hnf knows for {activation}; it reads {', '.join(sorted(allowed)) or 'none'}")
    softplus = read_settings(params, SOFTPLUS_SETTINGS, f"{where}.mlp.activ_params", FIX)
    values = {"num_layers": mlp["num_layers"], "hidden_dim": mlp["hidden_dim"], "skip": tuple(skip),
              "activation": activation, "softplus_beta": softplus["beta"], "softplus_threshold": softplus["threshold"],
              "weight_norm": mlp["weight_norm"], "inside_out": mlp["inside_out"], "levels": encoding["levels"],
              "features": grid["dim"], "dict_size": grid["dict_size"], "min_logres": grid["min_logres"],
              "max_logres": grid["max_logres"], "range_low": bounds["low"], "range_high": bounds["high"],
              "coarse2fine": c2f["enabled"], "gradient_mode": gradient["mode"], "taps": taps}
    schedule: dict[str, Any] = {}
    if c2f["enabled"]:
        schedule.update(read_settings(c2f_table, SCHEDULE_SETTINGS, f"{where}.encoding.coarse2fine", FIX))
        sched = _table(_table(config, "optim", what), "sched", f"{what}: optim")
        schedule.update(read_settings(sched, SCHED_SETTINGS, f"{what}: optim.sched", FIX))
    return values, schedule


def _iteration_of(path: Path) -> int | None:
    match = CHECKPOINT.match(path.name)
    return int(match.group(2)) if match else None


def checkpoint_of(run: Path, step: int | None) -> Path:
    """The checkpoint of iteration ``step``, else the one ``latest_checkpoint.txt`` names, else
    the highest iteration's."""
    with os.scandir(run) as entries:
        found = {int(m.group(2)): run / e.name for e in entries if (m := CHECKPOINT.match(e.name))}
    if step is not None:
        if step not in found:
            shown = ", ".join(str(s) for s in sorted(found)[-5:]) or "none"
            raise HnfUsageError(f"--step {step}: {run} has no checkpoint of that iteration (it has {shown})")
        return found[step]
    pointer = run / LATEST_POINTER
    if pointer.exists():
        size = check_regular_file(pointer, "Neuralangelo checkpoint pointer")
        if size > 4096:
            raise HnfError(f"{pointer} is {size} bytes, not the name of a checkpoint; {FIX}")
        try:
            name = pointer.read_bytes().decode("utf-8").strip()
        except UnicodeDecodeError:
            raise HnfError(f"{pointer} is not text naming a checkpoint; {FIX}") from None
        if name.startswith("latest_checkpoint:"):  # the older form imaginaire still reads
            name = name.split(" ")[-1]
        if not (CHECKPOINT.match(name) or name == LATEST_CHECKPOINT):
            raise HnfError(f"{pointer} names {short(name)}, not a checkpoint of this folder; {FIX}")
        if not (run / name).exists():
            raise HnfError(f"{pointer} names {name}, which is not in {run}; pass a checkpoint or --step")
        return run / name
    if not found:
        if (run / LATEST_CHECKPOINT).is_file():
            return run / LATEST_CHECKPOINT
        raise HnfError(f"{run} holds no epoch_*_iteration_*_checkpoint.pt; was the run saved? {FIX}")
    return found[max(found)]


def _sdf_weights(path: Path, prefix: str, budget: int) -> tuple[dict[str, torch.Tensor], int, int | None]:
    """The ``prefix*`` tensors of a checkpoint (mapped, not read), its iteration and epoch."""
    fix = "pass a checkpoint Neuralangelo's trainer wrote"
    size = check_regular_file(path, "Neuralangelo checkpoint")
    # mapped, not loaded: the file's own size bounds what it may declare; the SDF's share is
    # checked against the budget by the caller
    data = load_trainer_checkpoint(path, max(budget, size), "Neuralangelo checkpoint", fix, mmap=True)
    model = data.get("model") if isinstance(data, dict) else None
    if not isinstance(model, dict):
        raise HnfError(f"{path} is not a Neuralangelo checkpoint (no 'model' weights); {fix}")
    iteration, epoch = data.get("iteration"), data.get("epoch")
    if isinstance(iteration, bool) or not isinstance(iteration, int) or not 0 <= iteration < 2**62:
        raise HnfError(f"{path}: its iteration must be a non-negative integer, got {short(iteration)}; {fix}")
    epoch = epoch if isinstance(epoch, int) and not isinstance(epoch, bool) else None
    weights = {str(k)[len(prefix):]: v for k, v in model.items() if str(k).startswith(prefix)}
    if not weights:
        raise HnfError(f"{path} holds no {prefix}* weights; is it a Neuralangelo checkpoint? {fix}")
    return weights, iteration, epoch


def _finite(tensor: torch.Tensor, block: int = 2**22) -> bool:
    flat = tensor.reshape(-1)
    return all(bool(torch.isfinite(flat[i:i + block]).all()) for i in range(0, len(flat), block))


def _folded_weight(state: dict[str, torch.Tensor], name: str) -> torch.Tensor:
    """The weight ``g v / |v|`` (row norms) of the weight-normed layer ``name`` (``name_g``, ``name_v``)."""
    v = state[name + "_v"].to(torch.float32)
    return state[name + "_g"].to(torch.float32) * v / v.norm(dim=1, keepdim=True)


def _numbers(value: Any, count: tuple[int, ...], what: str) -> list[float]:
    if not isinstance(value, list) or len(value) not in count:
        raise HnfError(f"{what} must be a list of {' or '.join(map(str, count))} numbers, got {short(value)}")
    table = read_settings({str(i): v for i, v in enumerate(value)},
                          [Setting(str(i), float) for i in range(len(value))], what)
    return [table[str(i)] for i in range(len(value))]


def transforms_path(config: dict[str, Any], run: Path) -> Path | None:
    """``data.root/transforms.json`` of the config: absolute, or relative to the working folder
    or to one of the log folder's four nearest parents (where ``logs/`` usually sits); else None."""
    root = _table(config, "data", "config", required=False).get("root")
    if not isinstance(root, str) or not root or len(root) > 4096:
        return None
    base = Path(root)
    places = [base] if base.is_absolute() else [Path.cwd() / base, *(p / base for p in run.resolve().parents[:4])]
    return next((p / "transforms.json" for p in places if (p / "transforms.json").is_file()), None)


def data_frame(config: dict[str, Any], path: Path) -> tuple[list[float], float]:
    """(centre c, scale 1 / r) of the data frame from ``transforms.json`` and ``data.readjust``
    (``x_model = (x - c) / r``)."""
    from hnf_cli.io.safe_json import parse_json

    size = check_regular_file(path, "Neuralangelo transforms.json")
    if size > MAX_TRANSFORMS_BYTES:
        raise HnfError(f"{path} is {size} bytes, larger than any transforms.json; pass --frame instead")
    meta = parse_json(path.read_bytes(), f"{path}", fix="re-run Neuralangelo's data conversion or pass --frame")
    if not isinstance(meta, dict):
        raise HnfError(f"{path} is not a transforms.json (not a mapping); pass --frame instead")
    radius = read_settings(meta, TRANSFORMS_SETTINGS, f"{path}")["sphere_radius"]
    center = _numbers(meta.get("sphere_center"), (3,), f"{path}: sphere_center")
    readjust = _table(_table(config, "data", "config", required=False), "readjust", "config: data", required=False)
    shift = _numbers(readjust.get("center", [0.0]), (1, 3), "config data.readjust.center")
    scale = read_settings(readjust, READJUST_SETTINGS, "config data.readjust")["scale"]
    shift = shift * 3 if len(shift) == 1 else shift
    center = [c + s for c, s in zip(center, shift)]
    low, high = MODEL_RADIUS_RANGE
    if not low <= radius * scale <= high:
        raise HnfError(f"{path}: sphere_radius * data.readjust.scale is {radius * scale:g}, outside "
                       f"[{low:g}, {high:g}] (data units per model unit); pass --frame instead")
    if not all(abs(c) <= MAX_CENTER for c in center):
        shown = ", ".join(f"{c:g}" for c in center)
        raise HnfError(f"{path}: sphere_center + data.readjust.center is [{shown}], beyond {MAX_CENTER:g} on an axis; "
                       "pass --frame instead")
    return center, 1.0 / (radius * scale)


def read_neuralangelo_run(path: Path, *, step: int | None = None, scene_frame: bool = False,
                          max_memory_mb: float | None = None) -> Checkpoint:
    """The SDF of a Neuralangelo log folder as a :class:`Checkpoint` (see the module doc).

    ``scene_frame`` keeps the model frame (``--frame`` was given: no transforms.json applied).
    """
    from hnf_cli.io.safe_yaml import load_plain_yaml

    found = find_run(path)
    if found is None:
        raise HnfError(f"{path} is not a Neuralangelo log folder; {FIX}")
    config_path, given = found
    run = config_path.parent
    what = f"Neuralangelo run {run}"
    config = load_plain_yaml(config_path, "Neuralangelo config", FIX)
    if not isinstance(config, dict):
        raise HnfError(f"{config_path} is not a Neuralangelo config (not a mapping); {FIX}")
    values, schedule = sdf_settings(config, what)
    ema = read_settings(_table(_table(config, "trainer", what, required=False), "ema_config", f"{what}: trainer",
                               required=False), EMA_SETTINGS, f"{what}: trainer.ema_config", FIX)
    if given is not None:
        if step is not None:
            raise HnfUsageError(f"give either the checkpoint {given.name} or --step {step}, not both")
        ckpt_path = given
    else:
        ckpt_path = checkpoint_of(run, step)
    budget = memory_budget_bytes(max_memory_mb)
    try:
        levels = values["levels"]
        shapes = neuralangelo_parameter_shapes(NeuralangeloSdfConfig(**values, active_levels=levels,
                                                                     anneal_levels=levels).validated())
    except HnfUsageError as exc:
        raise HnfError(f"{what}: the SDF's settings are not usable ({exc})") from None
    check_allocation(f"{what}: its SDF network", 4 * sum(s.numel() for s in shapes.values()), budget,
                     "a corrupt or crafted config? raise HNF_MAX_MEMORY_MB if it is real")
    prefix = "module.module.neural_sdf." if ema["enabled"] else "module.neural_sdf."
    weights, iteration, epoch = _sdf_weights(ckpt_path, prefix, budget)
    named = _iteration_of(ckpt_path)
    if named is not None and named != iteration:
        raise HnfError(f"{ckpt_path.name} holds iteration {iteration}, not the {named} its name says; was it renamed?")
    active, anneal = values["levels"], values["levels"]
    if values["coarse2fine"]:
        active, anneal = coarse_to_fine(iteration, schedule["warm_up_end"], schedule["step"],
                                        schedule["init_active_level"], values["levels"])
    try:
        settings = NeuralangeloSdfConfig(**values, active_levels=min(active, values["levels"]),
                                         anneal_levels=anneal, iteration=iteration).validated()
    except HnfUsageError as exc:
        raise HnfError(f"{what}: the SDF's settings are not usable ({exc})") from None
    state = {name: weights.get(name) for name in shapes}
    mismatch = weights_mismatch({k: v for k, v in state.items() if v is not None}, shapes)
    if mismatch:
        raise HnfError(f"{what}: the weights of {ckpt_path.name} do not match its config.yaml ({mismatch}); were "
                       "they saved by another run?")
    bad = [k for k, v in state.items() if not _finite(v)]
    if bad:
        raise HnfError(f"{what}: {ckpt_path.name} holds NaN or infinite weights ({', '.join(bad[:3])})")
    folded = [k for k in state if k.endswith(".weight_v") and not _finite(_folded_weight(state, k[:-2]))]
    if folded:
        raise HnfError(f"{what}: {ckpt_path.name}'s weight-normed layer {folded[0][:-2]}: its weight "
                       "g v / |v| is not finite (a row of weight_v is zero or overflows); the file is damaged")
    with torch.device("meta"):
        module = NeuralangeloSdf(settings)
    module.load_state_dict({k: v.to(torch.float32) for k, v in state.items()}, assign=True)
    center, scale, frame_text = [0.0, 0.0, 0.0], 1.0, "the model's frame (sphere-normalised; no transforms.json found)"
    transforms = None if scene_frame else transforms_path(config, run)
    if transforms is not None:
        center, scale = data_frame(config, transforms)
        frame_text = (f"the data's frame ({transforms}: x_model = (x - sphere_center - readjust.center) / "
                      "(sphere_radius * readjust.scale))")
    if scene_frame:
        frame_text = "as --frame gives it, in the model's (sphere-normalised) coordinates"
    native = module.native_gradient()
    source = {"kind": "import", "run": str(run), "config": str(config_path), "checkpoint": str(ckpt_path),
              "step": iteration, "iteration": iteration, "epoch": epoch, "active_levels": settings.active_levels,
              "levels": settings.levels, "frame": frame_text,
              "native_gradient": native.to_dict() if native is not None else None}
    return Checkpoint(field=module, center=center, scale=scale, source=source)
