"""instant-nsr-pl (and Instant-angelo) NeuS runs (``exp/NAME/TRIAL@TIMESTAMP/``) read without it.

A run folder, as ``launch.py --train`` writes it, holds ``config/parsed.yaml`` (the resolved
OmegaConf config, ``OmegaConf.save``) and ``ckpt/epoch=E-step=S.ckpt``: PyTorch Lightning
checkpoints, dicts of ``epoch``, ``global_step``, ``state_dict`` (the system's weights, the
SDF network's under ``model.geometry.``), ``optimizer_states``, ``lr_schedulers``, ``loops``,
``callbacks``. hnf takes the run folder, its ``parsed.yaml`` or a checkpoint in it, and:

- parses ``parsed.yaml`` with the bounded plain-data YAML loader (no Python object built) and
  checks every setting the SDF needs (:data:`GEOMETRY`, :data:`ENCODING`, :data:`NETWORK`);
  a model other than ``neus`` with a ``volume-sdf`` geometry (a NeRF) is refused;
- picks ``--step S``'s checkpoint (default: the largest step of the ``epoch=E-step=S.ckpt``
  names) and loads it with ``torch.load(weights_only=True, mmap=True)`` after the archive
  checks every reader makes. Lightning pickles the OmegaConf containers the optimiser and
  scheduler were given (``betas``, ``milestones``): those globals (``omegaconf.*``,
  ``typing.*`` and builtin type names) become inert placeholders that record and run nothing
  (:func:`lightning_checkpoint`); any other global refuses the file;
- rebuilds the SDF with hnf's own code (:class:`~hnf_cli.fields.instant_nsr_sdf.InstantNsrSdf`),
  the progressive mask and the finite-difference step recomputed from ``global_step`` as
  ``update_step`` does;
- puts the points in the run's scene frame (what instant-nsr-pl renders and exports meshes
  in): the checkpoint's frame is centre 0, scale 1 / radius, so the operators work on the
  model's box as [-1, 1]^3. The datasets' own normalisations (DTU's ``cameras_sphere.npz``,
  COLMAP's pose normalisation) are not undone; ``--frame`` gives another frame.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfError, HnfUsageError, exception_reason
from hnf_cli.fields.checkpoint import Checkpoint, weights_mismatch
from hnf_cli.fields.config import TCNN_ACTIVATIONS, TCNN_HASHES, TCNN_INTERPOLATIONS
from hnf_cli.fields.instant_nsr_sdf import InstantNsrSdf, InstantNsrSdfConfig, instant_nsr_parameter_shapes
from hnf_cli.interop.config_schema import REQUIRED, Setting, read_settings, short
from hnf_cli.interop.runs import names_a_file
from hnf_cli.interop.tcnn_config import INPUT_ALIGNMENTS, OUTPUT_ALIGNMENTS
from hnf_cli.io.limits import check_allocation, check_regular_file, check_torch_archive, memory_budget_bytes
from hnf_cli.io.safe_yaml import load_plain_yaml

__all__ = ["find_run", "lightning_checkpoint", "read_instant_nsr_run", "sdf_settings"]

FORMAT = "instant-nsr-pl"
CONFIG = Path("config") / "parsed.yaml"
CKPT_DIR = "ckpt"
PREFIX = "model.geometry."
STEP_NAME = re.compile(r"epoch=([0-9]+)-step=([0-9]+)(?:-v[0-9]+)?\.ckpt\Z")
FIX = "pass the run folder instant-nsr-pl wrote (config/parsed.yaml and ckpt/epoch=*-step=*.ckpt)"

GEOMETRY = (Setting("name", str, REQUIRED, choices=("volume-sdf",)),
            Setting("radius", float, REQUIRED, low=1e-6, high=1e6),
            Setting("feature_dim", int, REQUIRED, low=1, high=4096),
            Setting("grad_type", str, REQUIRED, choices=("analytic", "finite_difference")))
"""``model.geometry`` keys of a ``VolumeSDF`` (``finite_difference_eps`` and ``sdf_*`` apart)."""
ENCODING = (Setting("otype", str, REQUIRED, choices=("HashGrid", "ProgressiveBandHashGrid", "DenseGrid")),
            Setting("n_levels", int, 16, low=1, high=32),
            Setting("n_features_per_level", int, 2, choices=(1, 2, 4, 8)),
            Setting("log2_hashmap_size", int, 19, low=4, high=30),
            Setting("base_resolution", int, 16, low=1, high=2**16),
            Setting("per_level_scale", float, 2.0, low=1.0, high=64.0),
            Setting("interpolation", str, "Linear", choices=TCNN_INTERPOLATIONS),
            Setting("hash", str, "CoherentPrime", choices=TCNN_HASHES),
            Setting("include_xyz", bool, False))
"""``xyz_encoding_config`` keys (tiny-cuda-nn's defaults where a key is absent)."""
PROGRESSIVE = (Setting("start_level", int, REQUIRED, low=0, high=32),
               Setting("start_step", int, REQUIRED, low=0, high=2**40),
               Setting("update_steps", int, REQUIRED, low=1, high=2**40))
"""``ProgressiveBandHashGrid``'s schedule keys (read as ``config['...']``: required)."""
NETWORK = (Setting("otype", str, REQUIRED, choices=("VanillaMLP", "FullyFusedMLP", "CutlassMLP")),
           Setting("n_neurons", int, REQUIRED, low=1, high=4096),
           Setting("n_hidden_layers", int, REQUIRED, low=1, high=32))
VANILLA = (Setting("sphere_init", bool, False), Setting("weight_norm", bool, False))
TCNN_NETWORK = (Setting("activation", str, "ReLU"), Setting("output_activation", str, "None"))
"""A ``tcnn.Network``'s activations (tiny-cuda-nn matches their names case-insensitively)."""
STEP_SETTINGS = (Setting("global_step", int, REQUIRED, low=0, high=2**40),)


def find_run(path: Path) -> tuple[Path, Path | None] | None:
    """(parsed.yaml, checkpoint given or None) when ``path`` is an instant-nsr-pl run folder,
    its ``config/parsed.yaml`` or a checkpoint in its ``ckpt/``; else None (names only)."""
    path = Path(path)
    # parsed.yaml by name (lstat): a FIFO or device there is named by the reader's
    # check_regular_file, not taken for "not a run"
    if path.is_dir():
        return (path / CONFIG, None) if names_a_file(path / CONFIG) and (path / CKPT_DIR).is_dir() else None
    if path.name == CONFIG.name and path.parent.name == CONFIG.parent.name:
        return (path, None) if (path.parent.parent / CKPT_DIR).is_dir() else None
    if path.suffix == ".ckpt" and path.parent.name == CKPT_DIR and names_a_file(path.parent.parent / CONFIG):
        return path.parent.parent / CONFIG, path
    return None



def _table(config: Any, *keys: str) -> Any:
    for key in keys:
        config = config.get(key) if isinstance(config, dict) else None
    return config


def _fd_epsilon(geometry: dict[str, Any], encoding: dict[str, Any], radius: float, step: int,
                what: str) -> tuple[float | None, str]:
    """instant-nsr-pl's finite-difference step at ``step`` (scene units) and its rule, or
    (None, "") for autograd; as ``VolumeSDF.update_step`` sets ``_finite_difference_eps``."""
    if geometry["grad_type"] != "finite_difference":
        return None, ""
    raw = geometry.get("finite_difference_eps", 1e-3)
    if isinstance(raw, str):
        read_settings({"finite_difference_eps": raw},
                      (Setting("finite_difference_eps", str, choices=("progressive",)),), what, FIX)
        if encoding["otype"] != "ProgressiveBandHashGrid":
            raise HnfError(f"{what}: finite_difference_eps 'progressive' needs a ProgressiveBandHashGrid "
                           f"(instant-nsr-pl refuses it with a {encoding['otype']}); {FIX}")
        level = _current_level(encoding, step)
        resolution = encoding["base_resolution"] * encoding["per_level_scale"] ** (level - 1)
        return 2 * radius / resolution, (f"progressive: 2 radius / (base_resolution * per_level_scale^(level - 1)) "
                                         f"at level {level} of step {step}")
    # a step under 1e-6 radius is below float32's resolution of the points (the differences
    # vanish); one over the radius spans the whole model
    eps = read_settings({"finite_difference_eps": raw},
                        (Setting("finite_difference_eps", float, low=1e-6 * radius, high=radius),), what, FIX)
    return eps["finite_difference_eps"], f"finite_difference_eps = {short(raw)} (scene units)"


def _current_level(encoding: dict[str, Any], step: int) -> int:
    """``ProgressiveBandHashGrid.update_step``'s level at ``global_step = step``."""
    return min(encoding["start_level"] + max(step - encoding["start_step"], 0) // encoding["update_steps"],
               encoding["n_levels"])


def sdf_settings(config: Any, step: int, what: str) -> InstantNsrSdfConfig:
    """The SDF network's settings from ``parsed.yaml`` at training step ``step``."""
    model = _table(config, "model")
    geometry = _table(model, "geometry")
    if not isinstance(geometry, dict):
        raise HnfError(f"{what}: parsed.yaml has no model.geometry; {FIX}")
    if geometry.get("name") == "volume-density":
        raise HnfError(f"{what} is a NeRF run (geometry volume-density, model {short(_table(model, 'name'))}): a "
                       "density is not a signed distance; hnf reads instant-nsr-pl's NeuS runs (volume-sdf)")
    geo = read_settings(geometry, GEOMETRY, f"{what}: model.geometry", FIX)
    enc_table = geometry.get("xyz_encoding_config")
    net_table = geometry.get("mlp_network_config")
    if isinstance(enc_table, dict) and enc_table.get("otype") == "VanillaFrequency":
        raise HnfError(f"{what}: the SDF's encoding is VanillaFrequency (no grid); hnf reads instant-nsr-pl's "
                       "HashGrid and ProgressiveBandHashGrid SDFs")
    enc = read_settings(enc_table, ENCODING, f"{what}: model.geometry.xyz_encoding_config", FIX)
    net = read_settings(net_table, NETWORK, f"{what}: model.geometry.mlp_network_config", FIX)
    levels = enc["n_levels"]
    if enc["otype"] == "ProgressiveBandHashGrid":
        enc.update(read_settings(enc_table, PROGRESSIVE, f"{what}: model.geometry.xyz_encoding_config", FIX))
        active = _current_level(enc, step)
    else:
        active = levels
    if net["otype"] == "VanillaMLP":
        vanilla = read_settings(net_table, VANILLA, f"{what}: model.geometry.mlp_network_config", FIX)
        if "output_activation" not in net_table:
            raise HnfError(f"{what}: model.geometry.mlp_network_config has no output_activation (VanillaMLP "
                           f"reads it); {FIX}")
        _identity(net_table["output_activation"], "mlp_network_config.output_activation", what)
        activation = "Softplus100" if vanilla["sphere_init"] else "ReLU"  # make_activation ignores 'activation'
    else:
        names = read_settings(net_table, TCNN_NETWORK, f"{what}: model.geometry.mlp_network_config", FIX)
        _identity(names["output_activation"], "mlp_network_config.output_activation", what)
        activation = next((a for a in TCNN_ACTIVATIONS if a.lower() == names["activation"].lower()), None)
        if activation is None:
            raise HnfError(f"{what}: model.geometry.mlp_network_config: activation must be one of "
                           f"{', '.join(TCNN_ACTIVATIONS)}, got {short(names['activation'])}; {FIX}")
    sdf_bias = 0.0
    if "sdf_activation" in geometry:
        _identity(geometry["sdf_activation"], "sdf_activation", what)
        sdf_bias = read_settings(geometry, (Setting("sdf_bias", float, REQUIRED, low=-1e6, high=1e6),),
                                 f"{what}: model.geometry", FIX)["sdf_bias"]
    eps, rule = _fd_epsilon(geometry, enc, geo["radius"], step, what)
    try:
        return InstantNsrSdfConfig(
            radius=geo["radius"], grid_type="Dense" if enc["otype"] == "DenseGrid" else "Hash", levels=levels,
            features_per_level=enc["n_features_per_level"], log2_hashmap_size=enc["log2_hashmap_size"],
            base_resolution=enc["base_resolution"], per_level_scale=enc["per_level_scale"],
            interpolation=enc["interpolation"], hash=enc["hash"], active_levels=active,
            include_xyz=enc["include_xyz"], network=net["otype"], hidden=net["n_neurons"],
            hidden_layers=net["n_hidden_layers"], activation=activation, sdf_bias=sdf_bias, fd_epsilon=eps,
            fd_rule=rule).validated()
    except HnfUsageError as exc:
        raise HnfError(f"{what}: the SDF's settings are not usable ({exc}); {FIX}") from None


def _identity(value: Any, key: str, what: str) -> None:
    """Refuse an activation other than the identity (``none`` / null) on the SDF channel."""
    if value is None or (isinstance(value, str) and value.lower() == "none"):
        return
    raise HnfError(f"{what}: {key} is {short(value)}; hnf reads SDFs whose channel 0 has no activation (none)")


def checkpoint_of(run: Path, step: int | None) -> tuple[Path, int | None]:
    """The checkpoint of ``step`` (default: the largest step named) in ``run/ckpt`` and the step
    its name says (None for a name without one, such as ``last.ckpt``)."""
    folder = run / CKPT_DIR
    files = sorted(p for p in folder.iterdir() if p.suffix == ".ckpt")
    named = {}
    for candidate in files:
        match = STEP_NAME.match(candidate.name)
        if match:
            named.setdefault(int(match.group(2)), candidate)
    if step is not None:
        if step not in named:
            shown = ", ".join(str(s) for s in sorted(named)[-5:]) or "none named epoch=E-step=S.ckpt"
            raise HnfUsageError(f"--step {step}: {folder} has no checkpoint of that step (it has {shown})")
        return named[step], step
    if named:
        latest = max(named)
        return named[latest], latest
    if len(files) == 1:
        return files[0], None
    if not files:
        raise HnfError(f"{folder} holds no .ckpt checkpoint; was the run saved? {FIX}")
    raise HnfError(f"{folder} holds {len(files)} checkpoints without epoch=E-step=S names; pass the one to read")


INERT_MODULES = ("omegaconf.", "typing.")
INERT_NAMES = frozenset(f"builtins.{name}" for name in ("dict", "list", "tuple", "set", "frozenset", "str", "int",
                                                        "float", "bool", "bytes", "object", "type", "NoneType"))
"""Globals a Lightning checkpoint of instant-nsr-pl pickles besides tensors: the OmegaConf
containers in its optimiser and scheduler states and the type names their metadata holds."""
MAX_INERT_GLOBALS = 32
"""Most distinct placeholder globals read (instant-nsr-pl's checkpoints name about 5:
ListConfig, ContainerMetadata, AnyNode, typing.Any, builtins.int/list); each one is a class
for torch's allow-list, whose lookup is linear in its length."""


def _placeholder(name: str) -> tuple[type, str]:
    """A class that stands for the global ``name``: built from anything, it keeps nothing."""

    def new(cls: type, *args: Any, **kwargs: Any) -> Any:
        return object.__new__(cls)

    def init(self: Any, *args: Any, **kwargs: Any) -> None:
        pass

    def setstate(self: Any, state: Any) -> None:
        pass

    return type("Placeholder", (), {"__new__": new, "__init__": init, "__setstate__": setstate,
                                    "__module__": __name__, "__qualname__": "Placeholder"}), name


def lightning_checkpoint(path: Path, budget: int, what: str) -> dict[str, Any]:
    """A Lightning checkpoint as plain data, read by ``torch.load(weights_only=True, mmap=True)``
    (tensors stay in the file until used) with the globals of :data:`INERT_MODULES` /
    :data:`INERT_NAMES` read as placeholders; :class:`HnfError` for any other global."""
    fix = "pass a checkpoint instant-nsr-pl's trainer wrote"
    check_regular_file(path, what)
    check_torch_archive(path, budget, what, fix)
    try:
        names = torch.serialization.get_unsafe_globals_in_checkpoint(str(path))
    except Exception as exc:  # noqa: BLE001 - damaged pickle: one line
        raise HnfError(f"cannot read {what} {path} ({exception_reason(exc)}); {fix}") from None
    foreign = sorted(n for n in names if n not in INERT_NAMES and not n.startswith(INERT_MODULES))
    if foreign:
        raise HnfError(f"{what} {path} pickles Python objects ({', '.join(foreign[:3])}) that a training checkpoint "
                       f"does not hold (loading it could run code), so it was not loaded; {fix}")
    if len(set(names)) > MAX_INERT_GLOBALS:
        raise HnfError(f"{what} {path} names {len(set(names))} distinct OmegaConf / typing globals, more than the "
                       f"{MAX_INERT_GLOBALS} a training checkpoint could hold (crafted), so it was not loaded; {fix}")
    try:
        with torch.serialization.safe_globals([_placeholder(n) for n in names]):
            data = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as exc:  # noqa: BLE001 - unsafe or damaged: either way not loaded
        raise HnfError(f"cannot load {what} {path} safely ({exception_reason(exc)}); {fix}") from None
    if not isinstance(data, dict) or not isinstance(data.get("state_dict"), dict):
        raise HnfError(f"{path} is not a Lightning checkpoint (no 'state_dict'); {fix}")
    return data


def _vanilla_state(weights: dict[str, Any], settings: InstantNsrSdfConfig, feature_dim: int,
                   weight_norm: bool, what: str) -> dict[str, torch.Tensor]:
    """``layers.I.*`` of a VanillaMLP (``network.layers.2I.*``), weight norm folded (W = v g / |v|)."""
    dims = [settings.input_width] + [settings.hidden] * settings.hidden_layers + [feature_dim]
    expected, names = {}, []
    for i, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:])):
        base = f"network.layers.{2 * i}."
        if weight_norm:
            plain = (base + "weight_g", base + "weight_v")
            modern = (base + "parametrizations.weight.original0", base + "parametrizations.weight.original1")
            pair = modern if modern[0] in weights else plain
            expected[pair[0]], expected[pair[1]] = torch.Size([fan_out, 1]), torch.Size([fan_out, fan_in])
        else:
            pair = (base + "weight",)
            expected[pair[0]] = torch.Size([fan_out, fan_in])
        expected[base + "bias"] = torch.Size([fan_out])
        names.append((pair, base + "bias"))
    _check(weights, expected, what)
    state = {}
    for i, (pair, bias) in enumerate(names):
        if weight_norm:
            g, v = (weights[k].to(torch.float32) for k in pair)
            weight = v * (g / v.norm(dim=1, keepdim=True))  # torch's _weight_norm, dim 0
        else:
            weight = weights[pair[0]].to(torch.float32)
        last = i == len(names) - 1
        state[f"layers.{i}.weight"] = (weight[:1] if last else weight).clone()
        state[f"layers.{i}.bias"] = weights[bias].to(torch.float32)[:1 if last else None].clone()
    return state


def _tcnn_state(weights: dict[str, Any], settings: InstantNsrSdfConfig, feature_dim: int,
                what: str) -> dict[str, torch.Tensor]:
    """``layers.I.*`` of a ``tcnn.Network``'s flat ``network.params``: row-major [out, in]
    matrices, input padded with ones (tiny-cuda-nn's Identity encoding pads with 1), so the
    padded input columns sum to the first layer's bias; padded output rows are never read."""
    _check(weights, {"network.params": None}, what)
    flat = weights["network.params"].reshape(-1).to(torch.float32)
    hidden, layers, width = settings.hidden, settings.hidden_layers, settings.input_width

    def count(a_in: int, a_out: int) -> int:
        return hidden * -(-width // a_in) * a_in + (layers - 1) * hidden**2 + -(-feature_dim // a_out) * a_out * hidden

    fits = [(a_in, a_out) for a_in in INPUT_ALIGNMENTS[settings.network] for a_out in OUTPUT_ALIGNMENTS
            if count(a_in, a_out) == len(flat)]
    if not fits:
        expect = count(INPUT_ALIGNMENTS[settings.network][0], OUTPUT_ALIGNMENTS[0])
        raise HnfError(f"{what}: network.params holds {len(flat)} parameters but its parsed.yaml needs {expect}; were "
                       "the weights saved by another run?")
    padded_in = -(-width // fits[0][0]) * fits[0][0]
    first = flat[:hidden * padded_in].reshape(hidden, padded_in)
    state = {"layers.0.weight": first[:, :width].clone(), "layers.0.bias": first[:, width:].sum(dim=1)}
    start = hidden * padded_in
    for i in range(1, layers):
        state[f"layers.{i}.weight"] = flat[start:start + hidden**2].reshape(hidden, hidden).clone()
        state[f"layers.{i}.bias"] = torch.zeros(hidden)
        start += hidden**2
    state[f"layers.{layers}.weight"] = flat[start:start + hidden].reshape(1, hidden).clone()  # the SDF row
    state[f"layers.{layers}.bias"] = torch.zeros(1)
    return state


def _check(weights: dict[str, Any], expected: dict[str, torch.Size | None], what: str) -> None:
    missing = sorted(set(expected) - set(weights))
    if missing:
        raise HnfError(f"{what}: the checkpoint has no {PREFIX}{missing[0]}; is it the checkpoint of a NeuS run "
                       "with this parsed.yaml?")
    shaped = {k: v for k, v in expected.items() if v is not None}
    mismatch = weights_mismatch({k: weights[k] for k in shaped}, shaped)
    for name in set(expected) - set(shaped):
        value = weights[name]
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            mismatch = mismatch or f"{name} is not a float tensor"
    if mismatch:
        raise HnfError(f"{what}: the weights do not match its parsed.yaml ({mismatch}); were they saved by another "
                       "run?")


def read_instant_nsr_run(path: Path, *, step: int | None = None, scene_frame: bool = False,
                         max_memory_mb: float | None = None) -> Checkpoint:
    """The SDF of an instant-nsr-pl run as a :class:`Checkpoint` (see the module doc);
    ``scene_frame``: ``--frame`` / ``--frame-from-mesh`` replace the frame (only the report's
    wording changes here)."""
    found = find_run(path)
    if found is None:
        raise HnfError(f"{path} is not an instant-nsr-pl run; {FIX}")
    config_path, given = found
    run = config_path.parent.parent
    what = f"instant-nsr-pl run {run}"
    config = load_plain_yaml(config_path, f"{what}: config", FIX)
    if given is not None:
        if step is not None:
            raise HnfUsageError(f"give either the checkpoint {given.name} or --step {step}, not both")
        ckpt_path = given
    else:
        ckpt_path, _ = checkpoint_of(run, step)
    budget = memory_budget_bytes(max_memory_mb)
    data = lightning_checkpoint(ckpt_path, budget, "instant-nsr-pl checkpoint")
    trained = read_settings(data, STEP_SETTINGS, f"checkpoint {ckpt_path.name}", FIX)["global_step"]
    settings = sdf_settings(config, trained, what)
    shapes = instant_nsr_parameter_shapes(settings)
    check_allocation(f"{what}: its SDF network", 4 * sum(s.numel() for s in shapes.values()), budget,
                     "a corrupt or crafted config? raise HNF_MAX_MEMORY_MB if it is real")
    weights = {k[len(PREFIX):]: v for k, v in data["state_dict"].items() if isinstance(k, str) and k.startswith(PREFIX)}
    if not weights:
        raise HnfError(f"{what}: {ckpt_path.name} holds no {PREFIX}* weights; {FIX}")
    geometry = config["model"]["geometry"]
    progressive = geometry["xyz_encoding_config"]["otype"] == "ProgressiveBandHashGrid"
    grid_key = "encoding.encoding.encoding.params" if progressive else "encoding.encoding.params"
    _check(weights, {grid_key: shapes["encoding.params"]}, what)
    feature_dim = geometry["feature_dim"]
    if settings.network == "VanillaMLP":
        weight_norm = read_settings(geometry["mlp_network_config"], VANILLA, what)["weight_norm"]
        state = _vanilla_state(weights, settings, feature_dim, weight_norm, what)
    else:
        state = _tcnn_state(weights, settings, feature_dim, what)
    state["encoding.params"] = weights[grid_key].to(torch.float32).clone()
    bad = [k for k, v in state.items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise HnfError(f"{what}: {ckpt_path.name} holds NaN or infinite weights ({', '.join(bad[:3])}); the run "
                       "diverged or the file is damaged")
    module = InstantNsrSdf(settings)
    module.load_state_dict(state)
    frame = "the run's scene frame (what instant-nsr-pl renders and exports meshes in; the model's box is " \
            f"[-{settings.radius:g}, {settings.radius:g}]^3)"
    if scene_frame:
        frame = "as --frame gives it, in the run's scene coordinates"
    source = {"kind": "import", "run": str(run), "config": str(config_path), "checkpoint": str(ckpt_path),
              "step": trained, "active_levels": settings.active_levels, "levels": settings.levels,
              "network": settings.network, "frame": frame}
    return Checkpoint(field=module, center=[0.0, 0.0, 0.0], scale=1.0 / settings.radius, source=source)
