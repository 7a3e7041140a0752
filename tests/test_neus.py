"""NeuS runs read directly (issue 41, item 3): the HOCON reader, the SDF against an independent
reference, the data frame, the commands, and crafted files.

The run folders are laid out as NeuS's ``exp_runner.py`` writes them (``exp/CASE/NAME/``:
``checkpoints/ckpt_%06d.pth`` = ``torch.save({nerf, sdf_network_fine, variance_network_fine,
color_network_fine, optimizer, iter_step})``, ``recording/config.conf`` = the conf as given,
``CASE_NAME`` unreplaced; the data in ``public_data/CASE/cameras_sphere.npz``). The reference
:class:`ReferenceSdfNetwork` is written here from NeuS's definitions (IDR's SDF network: NeRF's
positional encoding with the input included and log-spaced frequencies, ``torch.nn.utils.
weight_norm`` linears, Softplus(beta=100), skip input concatenated and divided by sqrt(2),
input times ``scale`` and SDF divided by it) with torch's own modules, so the checkpoint's
state dict has exactly the trainer's key names.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from torch import nn

from hnf_cli.errors import HnfError
from hnf_cli.interop.sources import SourceOptions, load_source
from hnf_cli.io.hocon import MAX_DEPTH, parse_hocon
from tests.conftest import assert_one_line_error, run_cli
from tests.test_crafted_files import assert_refused, run_limited

CONF = """general {
    base_exp_dir = ./exp/CASE_NAME/wmask   # where exp_runner writes the run
    recording = [
        ./,
        ./models
    ]
}

dataset {
    data_dir = ./public_data/CASE_NAME/
    render_cameras_name = cameras_sphere.npz
    object_cameras_name = cameras_sphere.npz
}

train {
    learning_rate = 5e-4
    end_iter = 300000
    use_white_bkgd = False
}

model {
    nerf {
        D = 2,
        W = 16,
        skips=[4],
    }

    sdf_network {
        d_out = 9
        d_in = 3
        d_hidden = 64
        n_layers = 4
        skip_in = [2]
        multires = 6
        bias = 0.5
        scale = SCALE
        geometric_init = True
        weight_norm = True
    }

    variance_network {
        init_val = 0.3
    }
}
"""


def embed(x: torch.Tensor, multires: int) -> torch.Tensor:
    """NeRF's embedder as NeuS configures it: x, then for each of the log-spaced frequencies
    2^0 .. 2^(multires-1): sin(f x), cos(f x)."""
    out = [x]
    for frequency in torch.logspace(0, multires - 1, multires, base=2.0).tolist():
        out.append(torch.sin(frequency * x))
        out.append(torch.cos(frequency * x))
    return torch.cat(out, dim=-1)


class ReferenceSdfNetwork(nn.Module):
    """NeuS's SDF network from its definition (module doc); ``geometric_init``: IDR's sphere of
    radius ``bias`` (only its last layer and first layer's non-xyz columns matter here)."""

    def __init__(self, d_out=9, d_hidden=64, n_layers=4, skip_in=(2,), multires=6, scale=1.0, bias=0.5,
                 geometric_init=False, seed=0):
        super().__init__()
        torch.manual_seed(seed)
        self.multires, self.scale, self.skip_in = multires, scale, skip_in
        width_in = 3 + 6 * multires
        sizes = [width_in] + [d_hidden] * n_layers + [d_out]
        self.layers = n_layers + 1
        for index in range(self.layers):
            fan_out = sizes[index + 1] - width_in if index + 1 in skip_in else sizes[index + 1]
            linear = nn.Linear(sizes[index], fan_out)
            if geometric_init:
                if index == self.layers - 1:
                    nn.init.normal_(linear.weight, math.sqrt(math.pi) / math.sqrt(sizes[index]), 1e-4)
                    nn.init.constant_(linear.bias, -bias)
                else:
                    nn.init.normal_(linear.weight, 0.0, math.sqrt(2) / math.sqrt(fan_out))
                    nn.init.zeros_(linear.bias)
                    if index == 0:
                        nn.init.zeros_(linear.weight[:, 3:])
                    elif index in skip_in:
                        nn.init.zeros_(linear.weight[:, -(width_in - 3):])
            else:
                nn.init.uniform_(linear.weight, -0.3, 0.3)
                nn.init.uniform_(linear.bias, -0.2, 0.2)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch.nn.utils.weight_norm is deprecated; NeuS uses it
                linear = nn.utils.weight_norm(linear)
            if not geometric_init:
                with torch.no_grad():
                    linear.weight_g.uniform_(0.5, 2.0)  # g far from |v|: the norm is exercised
            setattr(self, f"lin{index}", linear)
        self.activation = nn.Softplus(beta=100)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        encoded = embed(x * self.scale, self.multires)
        h = encoded
        for index in range(self.layers):
            if index in self.skip_in:
                h = torch.cat([h, encoded], 1) / math.sqrt(2)
            h = getattr(self, f"lin{index}")(h)
            if index < self.layers - 1:
                h = self.activation(h)
        return torch.cat([h[:, :1] / self.scale, h[:, 1:]], dim=-1)

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(x)[:, 0]


def write_run(root: Path, network: ReferenceSdfNetwork, *, scale: float = 1.0, steps=(500,), case: str = "scan24",
              scale_mat: np.ndarray | None = None) -> Path:
    """A NeuS run folder as exp_runner.py writes it, under ``root`` (the folder NeuS ran in)."""
    run = root / "exp" / case / "wmask"
    (run / "checkpoints").mkdir(parents=True)
    (run / "recording" / "models").mkdir(parents=True)
    (run / "recording" / "config.conf").write_text(CONF.replace("SCALE", repr(float(scale))))
    nerf, color = nn.Linear(4, 4), nn.Linear(9, 3)
    variance = nn.Module()
    variance.variance = nn.Parameter(torch.tensor(0.3))
    parameters = [*nerf.parameters(), *network.parameters(), variance.variance, *color.parameters()]
    optimizer = torch.optim.Adam(parameters, lr=5e-4)
    sum(p.sum() for p in parameters).backward()
    optimizer.step()  # an optimizer state like a real run's (exp_avg, exp_avg_sq, step)
    for step in steps:
        torch.save({"nerf": nerf.state_dict(), "sdf_network_fine": network.state_dict(),
                    "variance_network_fine": variance.state_dict(), "color_network_fine": color.state_dict(),
                    "optimizer": optimizer.state_dict(), "iter_step": step},
                   run / "checkpoints" / f"ckpt_{step:0>6d}.pth")
    if scale_mat is not None:
        data = root / "public_data" / case
        data.mkdir(parents=True)
        world = np.eye(4)
        np.savez(data / "cameras_sphere.npz", world_mat_0=world, scale_mat_0=scale_mat, world_mat_1=world,
                 scale_mat_1=scale_mat)
    return run


def similarity(s: float, angle: float, t) -> np.ndarray:
    """scale_mat [[s R, t], [0, 1]], R a rotation by ``angle`` about (1, 2, 2) / 3."""
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = s * rotation, t
    return matrix


def spread_error(ours: torch.Tensor, reference: torch.Tensor) -> float:
    return float((ours - reference).abs().max() / (reference.max() - reference.min()))


# -- HOCON -------------------------------------------------------------------------------------

def test_hocon_reads_what_neus_confs_use():
    data = parse_hocon(CONF.replace("SCALE", "3"), "conf", "fix")
    assert data["general"] == {"base_exp_dir": "./exp/CASE_NAME/wmask", "recording": ["./", "./models"]}
    assert data["train"] == {"learning_rate": 5e-4, "end_iter": 300000, "use_white_bkgd": False}
    assert data["model"]["nerf"] == {"D": 2, "W": 16, "skips": [4]}
    assert data["model"]["sdf_network"]["scale"] == 3 and isinstance(data["model"]["sdf_network"]["scale"], int)
    text = '{ a.b = 1, a { c : "x\\ty" }, "d.e" = [ [1, 2.5e1], {f = null} ] // note\n a.b = -2 }'
    assert parse_hocon(text, "conf", "fix") == {"a": {"b": -2, "c": "x\ty"}, "d.e": [[1, 25.0], {"f": None}]}
    assert parse_hocon('s = """two\nlines"""\nt = hello world  ', "c", "f") == {"s": "two\nlines",
                                                                               "t": "hello world"}


@pytest.mark.parametrize("text, needle", [
    ("a = ${HOME}", "substitutions"),
    ("a = x${HOME}", "substitutions"),
    ("a = [1, ${b}]", "substitutions"),
    ('include "other.conf"\na = 1', "'include'"),
    ("include required(file(\"/etc/passwd\"))", "'include'"),
    ("a += 1", "'+='"),
    ("a { b = 1", "not closed"),
    ("a = [1, 2", "not closed"),
    ("a = \"open", "not closed"),
    ("a = 1 }", "unexpected"),
    ("a = " + "9" * 5000, "number of 5000"),
    ("a = " + "[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1), "nested deeper"),
    ("a " + "{ b " * (MAX_DEPTH + 5) + "}" * (MAX_DEPTH + 5), "nested deeper"),
    ("a = 1\nb", "line 2"),
    ("a" + ".a" * 20000 + " = 1", "dotted key nests deeper"),  # under MAX_HOCON_BYTES
    ("a { " * 20 + "b" + ".b" * 20 + " = 1" + " }" * 20, "dotted key nests deeper"),
])
def test_hocon_refuses_with_one_line(text, needle):
    with pytest.raises(HnfError) as info:
        parse_hocon(text, "conf", "fix")
    assert needle in str(info.value) and "\n" not in str(info.value)


# -- the SDF -----------------------------------------------------------------------------------

def test_run_gives_neus_sdf_in_the_model_frame(tmp_path):
    network = ReferenceSdfNetwork(scale=3.0)
    run = write_run(tmp_path, network, scale=3.0)
    ckpt = load_source(run)
    assert ckpt.config.layout == "neus" and ckpt.source["iter_step"] == 500
    assert "unit-sphere" in ckpt.source["frame"] and ckpt.field.finest_cell() is None
    x = torch.rand(4000, 3, generator=torch.Generator().manual_seed(1)) * 2.4 - 1.2
    with torch.no_grad():
        error = spread_error(ckpt.normalized_field()(x), network.sdf(x))
    assert error <= 1e-4, error
    assert load_source(run / "recording" / "config.conf").source["checkpoint"] == ckpt.source["checkpoint"]


def test_newer_weight_norm_names_and_dataparallel_prefixes_are_read(tmp_path):
    # torch.nn.utils.parametrizations.weight_norm names g and v original0 / original1
    network = ReferenceSdfNetwork(seed=5)
    run = write_run(tmp_path, network)
    path = run / "checkpoints" / "ckpt_000500.pth"
    data = torch.load(path, weights_only=True)
    data["sdf_network_fine"] = {"module." + k.replace(".weight_g", ".parametrizations.weight.original0")
                                .replace(".weight_v", ".parametrizations.weight.original1"): v
                                for k, v in data["sdf_network_fine"].items()}
    torch.save(data, path)
    x = torch.rand(500, 3) * 2 - 1
    with torch.no_grad():
        assert spread_error(load_source(run).field(x), network.sdf(x)) <= 1e-4


def test_the_data_frame_comes_from_cameras_sphere(tmp_path, capsys):
    # x_data = scale_mat[:3, :3] x + scale_mat[:3, 3]: hnf's SDF at x_data is s * NeuS's SDF at x
    network = ReferenceSdfNetwork(seed=2)
    matrix = similarity(2.5, 0.7, [0.3, -1.0, 4.0])
    run = write_run(tmp_path, network, steps=(500, 1000), scale_mat=matrix)
    model = torch.randn(2000, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    model = model / model.norm(dim=1, keepdim=True) * torch.rand(2000, 1, dtype=torch.float64) ** (1 / 3) * 0.98
    data = model @ torch.from_numpy(matrix[:3, :3]).T + torch.from_numpy(matrix[:3, 3])
    np.save(tmp_path / "points.npy", data.numpy())
    code, _, err = run_cli(["normals", run, "--step", "500", "--points", tmp_path / "points.npy", "-m", "ad", "-o",
                            tmp_path / "n.h5", "-q", "--no-compile"], capsys)
    assert code == 0, err
    x = model.float().requires_grad_(True)
    expected = network.sdf(x)
    (gradient,) = torch.autograd.grad(expected.sum(), x)
    world = gradient.double() @ torch.linalg.inv(torch.from_numpy(matrix[:3, :3]))  # chain rule: J^-T g
    world = world / world.norm(dim=1, keepdim=True)
    with h5py.File(tmp_path / "n.h5") as f:
        sdf, normals = torch.from_numpy(f["sdf"][:]).double(), torch.from_numpy(f["normals"][:]).double()
    assert spread_error(sdf, 2.5 * expected.detach().double()) <= 1e-4
    assert float((normals - world).norm(dim=1).max()) < 1e-3
    ckpt = load_source(run, options=SourceOptions(frame=(1.0, 0.0, 0.0, 0.0)))  # --frame: the model's frame
    with torch.no_grad():
        assert spread_error(ckpt.field(model.float()), expected.detach()) <= 1e-4
    assert load_source(run).source["step"] == 1000  # the latest by default


def test_mesh_is_watertight_with_normals(tmp_path, capsys):
    import trimesh

    network = ReferenceSdfNetwork(geometric_init=True, bias=0.5)
    optimizer = torch.optim.Adam(network.parameters(), lr=2e-3)
    generator = torch.Generator().manual_seed(0)
    for _ in range(80):  # from IDR's initial sphere to a closer one, as the first steps of a fit would
        x = torch.rand(2048, 3, generator=generator) * 2 - 1
        loss = (network.sdf(x) - (x.norm(dim=1) - 0.5)).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    run = write_run(tmp_path, network)
    code, _, err = run_cli(["mesh", run, "-o", tmp_path / "sphere.ply", "--resolution", "32", "-q", "--no-compile"],
                           capsys)
    assert code == 0, err
    mesh = trimesh.load(tmp_path / "sphere.ply", process=False)
    assert mesh.is_watertight and mesh.euler_number == 2
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert abs(radius.mean() - 0.5) < 0.06  # near the sphere of radius 0.5 it was fitted to
    normals = mesh.metadata["_ply_raw"]["vertex"]["data"]
    normals = np.stack([normals["nx"], normals["ny"], normals["nz"]], axis=1)  # the field's, as written
    assert np.median((normals * mesh.vertices).sum(1) / radius) > 0.98  # outward, about radial


def test_import_round_trip_and_the_config_option(tmp_path, capsys):
    from hnf_cli.fields.checkpoint import load_checkpoint

    network = ReferenceSdfNetwork(seed=4)
    run = write_run(tmp_path, network)
    code, out, err = run_cli(["import", run / "checkpoints" / "ckpt_000500.pth", "-o", tmp_path / "n.ckpt", "--json"],
                             capsys)
    assert code == 0, err
    assert json.loads(out)["max_abs_difference"] == 0.0
    back = load_checkpoint(tmp_path / "n.ckpt")
    x = torch.rand(300, 3) * 2 - 1
    with torch.no_grad():
        assert spread_error(back.normalized_field()(x), network.sdf(x)) <= 1e-4
    conf = run / "recording" / "config.conf"
    moved = tmp_path / "wmask.conf"
    conf.rename(moved)
    code, _, err = run_cli(["normals", run, "--n", "8", "-o", tmp_path / "o.h5"], capsys)
    assert_one_line_error(code, err, 1, "--config")
    ckpt = load_source(run, options=SourceOptions(config=moved))
    assert ckpt.source["config"] == str(moved)
    (tmp_path / "confs").mkdir()  # the repository NeuS ran in: the conf whose base_exp_dir is this run
    moved.rename(tmp_path / "confs" / "wmask.conf")
    (tmp_path / "confs" / "womask.conf").write_text(CONF.replace("/wmask", "/womask").replace("SCALE", "3.0"))
    (tmp_path / "confs" / "broken.conf").write_text("a = ${B}")
    assert load_source(run).source["config"] == str((tmp_path / "confs" / "wmask.conf").resolve())
    (tmp_path / "confs" / "copy.conf").write_text((tmp_path / "confs" / "wmask.conf").read_text())
    code, _, err = run_cli(["normals", run, "--n", "8", "-o", tmp_path / "o.h5"], capsys)
    assert_one_line_error(code, err, 1, "2 confs name it", "--config")


# -- crafted and broken runs ---------------------------------------------------------------------

class Payload:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def _conf_edit(old: str, new: str):
    def edit(run: Path) -> None:
        conf = run / "recording" / "config.conf"
        conf.write_text(conf.read_text().replace(old, new, 1))
    return edit


def _checkpoint_edit(change):
    def edit(run: Path) -> None:
        path = run / "checkpoints" / "ckpt_000500.pth"
        data = torch.load(path, weights_only=True)
        change(data)
        torch.save(data, path)
    return edit


def _write_conf(text: str):
    def edit(run: Path) -> None:
        (run / "recording" / "config.conf").write_text(text)
    return edit


def _nan(data):
    data["sdf_network_fine"]["lin1.weight_v"][0, 0] = float("nan")


def _fifo(run: Path) -> None:
    conf = run / "recording" / "config.conf"
    conf.unlink()
    os.mkfifo(conf)


def _pickled_cameras(run: Path) -> None:
    path = run.parent.parent.parent / "public_data" / "scan24" / "cameras_sphere.npz"
    np.savez(path, scale_mat_0=np.array([Payload()], dtype=object))


HOSTILE = {  # made to attack the reader: each in a child process under an address-space limit
    "pickle": (_checkpoint_edit(lambda d: d.update(nerf=Payload())), "safely"),
    "deep-conf": (_write_conf("a = " + "[" * 50000), "nested deeper"),  # under MAX_HOCON_BYTES
    "huge-conf": (_write_conf("# " + "x" * (2 * 2**20)), "far larger"),
    "substitution": (_conf_edit("d_hidden = 64", "d_hidden = ${HIDDEN}"), "substitutions"),
    "include": (_write_conf('include "/etc/hosts"\n' + CONF), "'include'"),
    "fifo": (_fifo, "FIFO"),
    "pickled-cameras": (_pickled_cameras, "cameras"),
}
BROKEN = {  # damaged or mismatched: refused in-process (nothing in them allocates or runs)
    "nan": (_checkpoint_edit(_nan), "NaN"),
    "shape": (_conf_edit("d_hidden = 64", "d_hidden = 48"), "do not match"),
    "missing-weights": (_checkpoint_edit(lambda d: d.pop("sdf_network_fine")), "sdf_network_fine"),
    "missing-key": (_conf_edit("d_hidden = 64", ""), "d_hidden"),
    "fork-key": (_conf_edit("d_hidden = 64", "d_hidden = 64\n        n_grid = 16"), "n_grid"),
    "bool": (_conf_edit("weight_norm = True", "weight_norm = 1"), "weight_norm"),
    "skip": (_conf_edit("skip_in = [2]", "skip_in = [0]"), "skip_in"),
    "rotation": (lambda run: _cameras(run, np.diag([1.0, 2.0, 1.0, 1.0])), "uniform scale"),
}


def _cameras(run: Path, matrix: np.ndarray) -> None:
    np.savez(run.parent.parent.parent / "public_data" / "scan24" / "cameras_sphere.npz", scale_mat_0=matrix)


def _crafted(root: Path, edit) -> Path:
    run = write_run(root, ReferenceSdfNetwork(), scale_mat=similarity(1.0, 0.0, [0, 0, 0]))
    edit(run)
    return run


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_runs_are_refused_in_a_child_process(tmp_path, name):
    edit, needle = HOSTILE[name]
    run = _crafted(tmp_path, edit)
    result = run_limited(["normals", str(run), "--n", "8", "-o", str(tmp_path / "o.h5")], cwd=tmp_path)
    assert_refused(result, needle)
    assert not (tmp_path / "o.h5").exists() and not (tmp_path / "pwned").exists()


def test_broken_runs_are_refused_with_one_line(tmp_path, capsys):
    for name, (edit, needle) in BROKEN.items():
        run = _crafted(tmp_path / name, edit)
        code, _, err = run_cli(["normals", run, "--n", "8", "-o", tmp_path / "o.h5"], capsys)
        assert_one_line_error(code, err, 1, needle)
        assert not (tmp_path / "o.h5").exists(), name


def test_step_and_checkpoint_mistakes_are_usage_errors(tmp_path, capsys):
    run = write_run(tmp_path, ReferenceSdfNetwork())
    code, _, err = run_cli(["normals", run, "--step", "7", "--n", "8", "-o", tmp_path / "o.h5"], capsys)
    assert_one_line_error(code, err, 2, "--step 7", "500")
    code, _, err = run_cli(["normals", run / "checkpoints" / "ckpt_000500.pth", "--step", "500", "--n", "8", "-o",
                            tmp_path / "o.h5"], capsys)
    assert_one_line_error(code, err, 2, "not both")
    assert not (tmp_path / "o.h5").exists()


# -- bounded cameras files and confs ---------------------------------------------------------------


def _zip_with(path: Path, names: list[str], **options) -> Path:
    import zipfile

    with zipfile.ZipFile(path, "w", **options) as archive:
        for name in names:
            archive.writestr(name, b"")
    return path


def test_zip_directory_size_matches_zipfiles_own_reading(tmp_path):
    """The end record's count and directory size, against what zipfile parses from the directory
    (an entry is 46 bytes plus its name: APPNOTE 4.3.12), plain and zip64 (> 65535 entries)."""
    import zipfile

    from hnf_cli.io.limits import zip_directory_size

    for name, count in (("small.npz", 7), ("zip64.npz", 65536 + 10)):
        path = _zip_with(tmp_path / name, [f"m{i}.npy" for i in range(count)])
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
        directory = sum(46 + len(i.filename) + len(i.extra) + len(i.comment) for i in infos)
        assert zip_directory_size(path) == (len(infos), directory), name
    (tmp_path / "plain.txt").write_bytes(b"not a zip" * 100)
    assert zip_directory_size(tmp_path / "plain.txt") is None


def test_a_cameras_file_listing_too_many_members_is_refused_before_zipfile(tmp_path, monkeypatch):
    import zipfile

    from hnf_cli.interop.neus import MAX_CAMERAS_ENTRIES, read_scale_mat

    path = tmp_path / "cameras_sphere.npz"
    np.savez(path, scale_mat_0=np.eye(4), **{f"world_mat_{i}": np.eye(4) for i in range(3)})
    np.testing.assert_array_equal(read_scale_mat(path), np.eye(4))  # a real one still reads
    _zip_with(path, [f"x{i}" for i in range(MAX_CAMERAS_ENTRIES + 1)])

    def parsed(*args, **kwargs):  # zipfile must not even start on it
        raise AssertionError("zipfile.ZipFile was called")

    monkeypatch.setattr(zipfile, "ZipFile", parsed)
    with pytest.raises(HnfError) as info:
        read_scale_mat(path)
    assert f"lists {MAX_CAMERAS_ENTRIES + 1:,} members" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("text, needle", [
    ("a = 1\n" * 140_000, "characters, far larger than a NeuS config"),  # 840 kB: seconds to parse before
    ("a = 1\n" * 10_001, "more than 10,000 fields and list items"),
    ("a = [" + "1," * 10_001 + "]", "more than 10,000 fields and list items"),
])
def test_hocon_size_and_entries_are_bounded(text, needle):
    with pytest.raises(HnfError) as info:
        parse_hocon(text, "conf", "fix")
    assert needle in str(info.value) and "\n" not in str(info.value)
    assert parse_hocon("a = [" + "1," * 9_000 + "]", "conf", "fix")["a"] == [1] * 9_000


@pytest.mark.parametrize("edit, needle", [
    (lambda config: config.update(zz_extra=1), "unknown field settings ['zz_extra']"),
    (lambda config: config.update(skip_in=list(range(65))), "skip_in must be a list of at most 64 entries"),
    (lambda config: config.update(d_hidden="wide"), "d_hidden"),
])
def test_an_imported_checkpoint_with_edited_network_settings_is_refused_in_one_line(tmp_path, capsys, edit, needle):
    """The foreign-layout settings of a checkpoint (checkpoint.settings_from_dict) through the CLI."""
    run = write_run(tmp_path, ReferenceSdfNetwork(seed=4))
    code, _, err = run_cli(["import", run / "checkpoints" / "ckpt_000500.pth", "-o", tmp_path / "n.ckpt", "-q"],
                           capsys)
    assert code == 0, err
    data = torch.load(tmp_path / "n.ckpt", weights_only=True)
    edit(data["config"])
    torch.save(data, tmp_path / "edited.ckpt")
    code, _, err = run_cli(["normals", tmp_path / "edited.ckpt", "--n", "8", "-o", tmp_path / "o.h5"], capsys)
    assert code in (1, 2) and needle in err, err
    assert_one_line_error(code, err, code, needle)
    assert not (tmp_path / "o.h5").exists()
