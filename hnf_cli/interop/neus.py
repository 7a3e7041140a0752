"""NeuS runs (Totoro97/NeuS and the forks that keep its layout) read without NeuS or pyhocon.

NeuS's ``exp_runner.py`` writes a run folder ``general.base_exp_dir`` of the conf (``./exp/CASE/
wmask`` for ``confs/wmask.conf``, relative to where it ran) holding ``checkpoints/ckpt_NNNNNN.pth``
(``torch.save`` of ``{nerf, sdf_network_fine, variance_network_fine, color_network_fine,
optimizer, iter_step}``, named by ``iter_step``) and ``recording/config.conf`` (the conf file as
given, ``CASE_NAME`` not yet replaced). hnf takes the run folder, one of its checkpoints or its
``recording/config.conf``, and:

- reads the conf with :mod:`hnf_cli.io.hocon` (plain data: no include, no substitution): the
  one given as ``--config FILE.conf`` (it wins), else ``recording/config.conf``, else the one
  ``confs/*.conf`` of the folder NeuS ran in whose ``base_exp_dir`` names the run folder; and
  checks every ``model.sdf_network`` setting (a key NeuS's ``SDFNetwork`` does not take is
  refused: another architecture);
- loads ``--step N``'s checkpoint (default: the highest N) with ``torch.load(weights_only=True)``
  after the archive checks every reader makes, and keeps only ``sdf_network_fine``;
- rebuilds the network with hnf's own code (:class:`~hnf_cli.fields.neus_sdf.NeusSdf`);
- puts the field in the data's frame through ``scale_mat_0`` of the cameras file
  (``dataset.render_cameras_name``, default ``cameras_sphere.npz``; NeuS's own convention
  ``x_data = scale_mat[:3, :3] x + scale_mat[:3, 3]``) where it finds it: in ``dataset.data_dir``
  taken relative to the folder NeuS ran in (the run folder less ``base_exp_dir``'s parts, with
  ``CASE_NAME`` read off the run's path), in an absolute ``data_dir``, or in the run folder
  itself; else the model's unit-sphere frame. ``--frame`` / ``--frame-from-mesh`` skip it.
"""

from __future__ import annotations

import io
import math
import re
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint, weights_mismatch
from hnf_cli.fields.neus_sdf import IDENTITY, NeusSdf, NeusSdfConfig, neus_parameter_shapes
from hnf_cli.interop.config_schema import REQUIRED, Setting, read_settings, short
from hnf_cli.interop.runs import load_trainer_checkpoint
from hnf_cli.io.hocon import load_hocon
from hnf_cli.io.limits import (
    check_allocation,
    check_regular_file,
    check_zip_directory,
    memory_budget_bytes,
)

__all__ = ["NeusRun", "find_run", "read_neus_run", "read_scale_mat", "sdf_settings"]

CHECKPOINT = re.compile(r"ckpt_(\d+)\.pth\Z")
CHECKPOINT_DIR = "checkpoints"
RECORDED_CONF = ("recording", "config.conf")
CASE = "CASE_NAME"
FIX = "pass the run folder NeuS's exp_runner.py wrote (checkpoints/ckpt_*.pth and recording/config.conf)"
MAX_CAMERAS_BYTES = 8 * 2**20
"""Largest cameras file read: NeuS writes six 4x4 float64 matrices (~1 kB zipped) per image."""
MAX_CAMERAS_ENTRIES = 8192
"""Most members a cameras file may list (six per image: 1365 images), read from its end record
before :class:`zipfile.ZipFile` parses the central directory (whose work grows with it)."""
MAX_CAMERAS_DIRECTORY_BYTES = 128 * MAX_CAMERAS_ENTRIES
"""Largest central directory read (an entry is 46 bytes plus its name, ~70 for NeuS's names)."""
MAX_MATRIX_BYTES = 4096
MAX_CONF_SEARCH_DEPTH = 4
"""How many folders above a run are searched for NeuS's ``confs/`` (``exp/CASE/NAME``: 3)."""
MAX_REPOSITORY_CONFS = 64

SDF_NETWORK = (
    Setting("d_in", int, REQUIRED, choices=(3,)),
    Setting("d_out", int, REQUIRED, low=1, high=4096),
    Setting("d_hidden", int, REQUIRED, low=1, high=4096),
    Setting("n_layers", int, REQUIRED, low=0, high=64),
    Setting("multires", int, 0, low=0, high=32),
    Setting("bias", float, 0.5),
    Setting("scale", float, 1.0, low=1e-6, high=1e6),
    Setting("geometric_init", bool, True),
    Setting("weight_norm", bool, True),
    Setting("inside_outside", bool, False),
)
"""``SDFNetwork.__init__``'s keyword arguments (``skip_in``, a list, is checked on its own)."""
SDF_KEYS = {s.key for s in SDF_NETWORK} | {"skip_in"}
PATHS = (Setting("base_exp_dir", str, ""), Setting("data_dir", str, ""),
         Setting("render_cameras_name", str, "cameras_sphere.npz"))


@dataclass(frozen=True)
class NeusRun:
    """Where a NeuS run's files are."""

    folder: Path
    """The run folder (``base_exp_dir``)."""
    checkpoint: Path | None
    """The checkpoint given, or None (then ``--step`` or the latest)."""
    conf: Path | None
    """The conf given or recorded (``recording/config.conf``), or None when neither exists."""


def _checkpoints(folder: Path) -> dict[int, Path]:
    directory = folder / CHECKPOINT_DIR
    if not directory.is_dir():
        return {}
    return {int(m.group(1)): p for p in directory.iterdir() if (m := CHECKPOINT.match(p.name))}


def find_run(path: Path) -> NeusRun | None:
    """The run when ``path`` is a NeuS run folder (``checkpoints/ckpt_*.pth``), one of its
    checkpoints or its ``recording/config.conf``; else None. Names only: nothing is read."""
    path = Path(path)
    if path.is_dir():
        folder, checkpoint = path, None
        if not _checkpoints(folder):
            return None
    elif CHECKPOINT.match(path.name) and path.parent.name == CHECKPOINT_DIR:
        folder, checkpoint = path.parent.parent, path
    elif path.name == RECORDED_CONF[1] and path.parent.name == RECORDED_CONF[0] \
            and (path.parent.parent / CHECKPOINT_DIR).is_dir():
        folder, checkpoint = path.parent.parent, None
    else:
        return None
    recorded = folder.joinpath(*RECORDED_CONF)
    return NeusRun(folder, checkpoint, recorded if recorded.exists() else None)


def _table(conf: dict[str, Any], key: str) -> dict[str, Any]:
    value = conf.get(key)
    return value if isinstance(value, dict) else {}


def sdf_settings(conf: dict[str, Any], what: str) -> tuple[NeusSdfConfig, dict[str, Any]]:
    """The checked ``model.sdf_network`` of a conf as hnf's config, and the raw settings."""
    table = _table(conf, "model").get("sdf_network")
    if not isinstance(table, dict):
        raise HnfError(f"{what} has no model.sdf_network block; is it a NeuS conf? {FIX}")
    unknown = sorted(set(table) - SDF_KEYS)
    if unknown:
        raise HnfError(f"{what}: model.sdf_network has {', '.join(short(k) for k in unknown[:3])}, which NeuS's "
                       "SDFNetwork does not take (a fork with another architecture?); hnf reads NeuS's SDFNetwork")
    values = read_settings(table, SDF_NETWORK, f"{what}: model.sdf_network", "pass the conf the run was trained with")
    skip_in = table.get("skip_in", [4])
    if not isinstance(skip_in, list) or len(skip_in) > 64 or \
            not all(isinstance(s, int) and not isinstance(s, bool) for s in skip_in):
        raise HnfError(f"{what}: model.sdf_network.skip_in must be a list of layer numbers, got {short(skip_in)}")
    try:
        config = NeusSdfConfig(d_out=values["d_out"], d_hidden=values["d_hidden"], n_layers=values["n_layers"],
                               skip_in=tuple(skip_in), multires=values["multires"], scale=values["scale"],
                               weight_norm=values["weight_norm"], inside_outside=values["inside_outside"]).validated()
    except HnfUsageError as exc:
        raise HnfError(f"{what}: model.sdf_network is not usable ({exc})") from None
    return config, values


def _field_weights(path: Path, budget: int) -> tuple[dict[str, torch.Tensor], int | None]:
    """``sdf_network_fine`` of a checkpoint (names as ``SDFNetwork`` has them) and its ``iter_step``."""
    fix = "pass a checkpoint NeuS's exp_runner.py wrote"
    data = load_trainer_checkpoint(path, budget, "NeuS checkpoint", fix, mmap=True)
    network = data.get("sdf_network_fine") if isinstance(data, dict) else None
    if not isinstance(network, dict):
        raise HnfError(f"{path} is not a NeuS checkpoint (no 'sdf_network_fine' weights); {fix}")
    weights = {}
    for key, value in network.items():
        name = str(key).removeprefix("module.")  # DataParallel-wrapped forks
        name = name.replace(".parametrizations.weight.original0", ".weight_g")  # torch's newer weight norm
        name = name.replace(".parametrizations.weight.original1", ".weight_v")
        weights[name] = value
    step = data.get("iter_step")
    return weights, step if isinstance(step, int) and not isinstance(step, bool) else None


def read_scale_mat(path: Path) -> np.ndarray:
    """``scale_mat_0`` of a NeuS cameras file (an ``.npz``) as a 4x4 float64 array, read
    member by member with no pickle and a bounded size."""
    fix = "pass --frame SCALE,OX,OY,OZ, or remove the file to keep the model's frame"
    size = check_regular_file(path, "NeuS cameras file")
    if size > MAX_CAMERAS_BYTES:
        raise HnfError(f"NeuS cameras file {path} is {size} bytes, far larger than a cameras file; {fix}")
    check_zip_directory(path, "NeuS cameras file", fix, MAX_CAMERAS_ENTRIES, MAX_CAMERAS_DIRECTORY_BYTES)
    try:
        with zipfile.ZipFile(path) as archive:
            info = archive.getinfo("scale_mat_0.npy")
            if info.file_size > MAX_MATRIX_BYTES:
                raise HnfError(f"NeuS cameras file {path}: scale_mat_0 declares {info.file_size} bytes, not a 4x4 "
                               f"matrix; {fix}")
            raw = archive.read(info)
        matrix = np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
    except KeyError:
        raise HnfError(f"NeuS cameras file {path} has no scale_mat_0; {fix}") from None
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise HnfError(f"NeuS cameras file {path} is unreadable ({str(exc)[:120] or type(exc).__name__}); "
                       f"{fix}") from None
    if matrix.shape != (4, 4) or matrix.dtype.kind not in "fiu" or not np.isfinite(matrix).all():
        raise HnfError(f"NeuS cameras file {path}: scale_mat_0 must be a 4x4 matrix of finite numbers; {fix}")
    return matrix.astype(np.float64)


def scale_mat_frame(matrix: np.ndarray, where: Path) -> tuple[list[float], float, tuple[float, ...]]:
    """(centre, hnf scale 1 / s, rotation from hnf's normalised frame to the model's) of a
    scale_mat ``[[s R, t], [0, 1]]`` (``x_data = s R x + t``)."""
    fix = "pass --frame SCALE,OX,OY,OZ for the frame you want"
    linear, translation = matrix[:3, :3], matrix[:3, 3]
    det = float(np.linalg.det(linear))
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0]) or not det > 0:
        raise HnfError(f"{where}: scale_mat_0 is not [[s R, t], [0, 0, 0, 1]] with s > 0; {fix}")
    s = det ** (1.0 / 3.0)
    rotation = linear / s
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5):
        raise HnfError(f"{where}: scale_mat_0's 3x3 part is not a uniform scale times a rotation; {fix}")
    turn = IDENTITY if np.allclose(rotation, np.eye(3), atol=1e-9, rtol=0) \
        else tuple(float(v) for v in rotation.T.reshape(-1))  # x_model = R^T x_n
    return [float(v) for v in translation], 1.0 / s, turn


def _case_and_root(folder: Path, base_exp_dir: str) -> tuple[str | None, Path | None]:
    """(the case name, the folder NeuS ran in) from where the run folder is and ``base_exp_dir``
    (``./exp/CASE_NAME/wmask``); Nones where the run's path does not end as ``base_exp_dir`` says."""
    template = [p for p in PurePosixPath(base_exp_dir).parts if p not in (".", "/")]
    parts = folder.resolve().parts
    if not template or len(template) >= len(parts) or ".." in template:
        return None, None
    case = None
    for pattern, actual in zip(template, parts[-len(template):], strict=True):
        if CASE in pattern:
            match = re.fullmatch(re.escape(pattern).replace(CASE, "(.+)"), actual)
            if match is None or (case is not None and match.group(1) != case):
                return None, None
            case = match.group(1)
        elif pattern != actual:
            return None, None
    return case, Path(*parts[:-len(template)])


def cameras_file(folder: Path, conf: dict[str, Any], what: str) -> tuple[Path | None, list[Path]]:
    """The cameras file of the run (module doc), or None; and the places looked at."""
    paths = read_settings({**_table(conf, "general"), **_table(conf, "dataset")}, PATHS, what,
                          "pass the conf the run was trained with")
    name = paths["render_cameras_name"]
    if not name or "/" in name or name in (".", ".."):
        raise HnfError(f"{what}: dataset.render_cameras_name must be a file name, got {short(name)}")
    case, root = _case_and_root(folder, paths["base_exp_dir"])
    data_dir = paths["data_dir"]
    candidates = []
    if data_dir and (case is not None or CASE not in data_dir):
        resolved = data_dir.replace(CASE, case or CASE)
        if Path(resolved).is_absolute():
            candidates.append(Path(resolved) / name)
        elif root is not None:
            candidates.append(root / resolved / name)
    candidates.append(folder / name)
    return next((c for c in candidates if c.is_file()), None), candidates


def repository_conf(folder: Path, what: str) -> Path:
    """The conf of a run without ``recording/config.conf``: the one ``confs/*.conf`` of the
    folder NeuS ran in whose ``general.base_exp_dir`` names this run folder."""
    fix = "pass the conf it was trained with as --config FILE.conf"
    matches = []
    for root in list(folder.resolve().parents)[:MAX_CONF_SEARCH_DEPTH]:
        confs = sorted((root / "confs").glob("*.conf"))[:MAX_REPOSITORY_CONFS] if (root / "confs").is_dir() else []
        for path in confs:
            try:
                conf = load_hocon(path, "NeuS conf", fix)
                base = read_settings(_table(conf, "general"), PATHS[:1], str(path))["base_exp_dir"]
            except HnfError:
                continue  # not a conf of this run
            if _case_and_root(folder, base)[1] == root:
                matches.append(path)
    if len(matches) == 1:
        return matches[0]
    if matches:
        raise HnfError(f"{what} has no recording/config.conf and {len(matches)} confs name it "
                       f"({', '.join(p.name for p in matches[:3])}); {fix}")
    raise HnfError(f"{what} has no recording/config.conf (exp_runner.py copies the conf there) and no confs/*.conf "
                   f"names it as its base_exp_dir; {fix}")


def read_neus_run(path: Path, *, step: int | None = None, config: Path | None = None, scene_frame: bool = False,
                  max_memory_mb: float | None = None) -> Checkpoint:
    """The SDF of a NeuS run as a :class:`Checkpoint` (see the module doc).

    ``config``: a ``.conf`` given by the user (``--config``); ``scene_frame``: keep the model's
    frame (``--frame`` or ``--frame-from-mesh`` was given, and sets the frame).
    """
    run = find_run(path)
    if run is None:
        raise HnfError(f"{path} is not a NeuS run; {FIX}")
    what = f"NeuS run {run.folder}"
    conf_path = Path(config) if config is not None else run.conf or repository_conf(run.folder, what)
    conf = load_hocon(conf_path, "NeuS conf", "pass the conf the run was trained with (NeuS's confs/*.conf)")
    settings, raw = sdf_settings(conf, f"NeuS conf {conf_path}")
    steps = _checkpoints(run.folder)
    if run.checkpoint is not None:
        if step is not None:
            raise HnfUsageError(f"give either the checkpoint {run.checkpoint.name} or --step {step}, not both")
        ckpt_path, step = run.checkpoint, int(CHECKPOINT.match(run.checkpoint.name).group(1))
    elif not steps:
        raise HnfError(f"{run.folder / CHECKPOINT_DIR} holds no ckpt_*.pth checkpoint; {FIX}")
    elif step is None:
        step = max(steps)
        ckpt_path = steps[step]
    elif step in steps:
        ckpt_path = steps[step]
    else:
        shown = ", ".join(str(s) for s in sorted(steps)[-5:])
        raise HnfUsageError(f"--step {step}: {run.folder / CHECKPOINT_DIR} has no ckpt_{step:06d}.pth (it has "
                            f"{shown})")
    frame = None
    cameras, looked = (None, []) if scene_frame else cameras_file(run.folder, conf, f"NeuS conf {conf_path}")
    if cameras is not None:
        frame = scale_mat_frame(read_scale_mat(cameras), cameras)
        settings = replace(settings, frame_rotation=frame[2]).validated()
    budget = memory_budget_bytes(max_memory_mb)
    shapes = neus_parameter_shapes(settings)
    check_allocation(f"{what}: its SDF network", 4 * sum(s.numel() for s in shapes.values()), budget,
                     "a corrupt or crafted conf? raise HNF_MAX_MEMORY_MB if it is real")
    weights, iter_step = _field_weights(ckpt_path, budget)
    mismatch = weights_mismatch(weights, shapes)
    if mismatch:
        raise HnfError(f"{what}: the sdf_network_fine weights of {ckpt_path.name} do not match the conf's "
                       f"model.sdf_network ({mismatch}); was it trained with another conf?")
    module = NeusSdf(settings)
    module.load_state_dict({k: v.to(torch.float32) for k, v in weights.items()})
    bad = [k for k, v in module.state_dict().items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise HnfError(f"{what}: {ckpt_path.name} holds NaN or infinite weights ({', '.join(bad[:3])})")
    if frame is None:
        center, scale = [0.0, 0.0, 0.0], 1.0
        frame_text = ("as --frame gives it, in the model's coordinates" if scene_frame else
                      "the model's unit-sphere frame (no cameras file found: looked for "
                      + ", ".join(str(c) for c in looked) + ")")
    else:
        center, scale = frame[0], frame[1]
        frame_text = f"the data's frame (scale_mat_0 of {cameras}: x_data = scale_mat[:3, :3] x + scale_mat[:3, 3])"
    if not math.isfinite(scale):
        raise HnfError(f"{cameras}: scale_mat_0's scale is not usable")
    source = {"kind": "import", "framework": "NeuS", "run": str(run.folder), "config": str(conf_path),
              "checkpoint": str(ckpt_path), "step": step, "iter_step": iter_step,
              "inside_outside": raw["inside_outside"], "cameras": None if cameras is None else str(cameras),
              "frame": frame_text}
    return Checkpoint(field=module, center=center, scale=scale, source=source)
