"""Traced TorchScript fields (``torch.jit.trace(module, x).save(...)``) are read (issue 40).

torch 2.1+ stores a trace's example inputs in the file (``traced_inputs.pkl`` and empty
``traced_inputs/N`` records); hnf audits them and never loads them (see
:mod:`hnf_cli.interop.torchscript_archive`). The reference for values is torch's own
``torch.jit.load`` of the same file; hostile variants of those members run the real
``hnf normals`` in a child process under the address-space limit of the crafted-file tests.
"""

from __future__ import annotations

import pickle
import pickletools
import warnings
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from hnf_cli.interop.torchscript_archive import read_torchscript_module
from tests.conftest import run_cli
from tests.test_untrusted_programs import Payload, SmallField, _assert_hnf_refuses, _rewrite

BUDGET = 2**30


class ScriptableField(SmallField):
    """SmallField spelled so that torch.jit.script takes it too."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.hidden(x - self.center)))[:, 0] + torch.linalg.norm(x, dim=-1) - 0.5


class TwoMethods(SmallField):
    """A field with a second traced method (``trace_module`` stores inputs per method)."""

    def shifted(self, x: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        return self.forward(x + offset)


def _save(module: torch.jit.ScriptModule, path: Path) -> Path:
    torch.jit.save(module, str(path))
    return path


def _members(path: Path) -> set[str]:
    """The members of a TorchScript archive outside its code, data and constants folders."""
    with zipfile.ZipFile(path) as archive:
        names = [n.split("/", 1)[1] for n in archive.namelist()]
    return {n for n in names if not n.startswith(("code/", "data/", "constants/"))}


def _points(n: int = 256, seed: int = 3) -> torch.Tensor:
    return torch.rand(n, 3, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def _traced(kind: str, path: Path) -> Path:
    """What each way of tracing writes; x is a (8, 3) example batch."""
    x = torch.rand(8, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings of the check
        if kind == "plain":
            module = torch.jit.trace(SmallField(), x)
        elif kind == "no-check":
            module = torch.jit.trace(SmallField(), x, check_trace=False)
        elif kind == "check-inputs":
            module = torch.jit.trace(SmallField(), x, check_inputs=[(torch.rand(5, 3),)])
        elif kind == "kwarg-inputs":
            module = torch.jit.trace(SmallField(), example_kwarg_inputs={"x": x})
        elif kind == "not-stored":
            module = torch.jit.trace(SmallField(), x, _store_inputs=False)
        elif kind == "two-methods":
            module = torch.jit.trace_module(TwoMethods(), {"forward": (x,), "shifted": (x, torch.rand(1, 3))})
        elif kind == "double":
            module = torch.jit.trace(SmallField().double(), x.double())
        else:
            raise ValueError(kind)
    return _save(module, path)


PLAIN_MEMBERS = {"data.pkl", "constants.pkl", "version", "byteorder", ".data/serialization_id"}
TRACES = {  # kind: the members outside code/, data/, constants/ that torch 2.13 writes
    "plain": PLAIN_MEMBERS | {"traced_inputs.pkl", "traced_inputs/0"},
    "no-check": PLAIN_MEMBERS | {"traced_inputs.pkl", "traced_inputs/0"},
    "check-inputs": PLAIN_MEMBERS | {"traced_inputs.pkl", "traced_inputs/0"},
    "kwarg-inputs": PLAIN_MEMBERS | {"traced_inputs.pkl", "traced_inputs/0"},
    "not-stored": PLAIN_MEMBERS,
    "two-methods": PLAIN_MEMBERS | {"traced_inputs.pkl", "traced_inputs/0", "traced_inputs/1"},
    "double": PLAIN_MEMBERS | {"traced_inputs.pkl", "traced_inputs/0"},
}


@pytest.mark.parametrize("kind", sorted(TRACES))
def test_every_way_of_tracing_is_read_with_torchs_values(tmp_path, kind):
    path = _traced(kind, tmp_path / f"{kind}.ts")
    assert _members(path) == TRACES[kind], "torch writes other members now: audit them before accepting them"
    with zipfile.ZipFile(path) as archive:  # torch writes the example inputs' shapes, not their data
        assert all(i.file_size == 0 for i in archive.infolist() if "/traced_inputs/" in i.filename)
    ours, theirs = read_torchscript_module(path, BUDGET), torch.jit.load(str(path))
    x = _points().to(torch.float64 if kind == "double" else torch.float32)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), theirs(x), rtol=0, atol=1e-6)
        if kind == "two-methods":
            offset = torch.full((1, 3), 0.1)
            torch.testing.assert_close(ours.shifted(x, offset), theirs.shifted(x, offset), rtol=0, atol=1e-6)


def test_scripted_files_still_load_and_agree_with_the_trace(tmp_path):
    scripted = _save(torch.jit.script(ScriptableField()), tmp_path / "scripted.pt")
    traced = _save(torch.jit.trace(ScriptableField(), torch.rand(8, 3)), tmp_path / "traced.pt")
    assert "traced_inputs.pkl" not in _members(scripted) and "traced_inputs.pkl" in _members(traced)
    x = _points()
    with torch.no_grad():
        ours = read_torchscript_module(scripted, BUDGET)(x)
        torch.testing.assert_close(ours, torch.jit.load(str(scripted))(x), rtol=0, atol=1e-6)
        torch.testing.assert_close(ours, read_torchscript_module(traced, BUDGET)(x), rtol=0, atol=1e-6)


def test_hnf_never_loads_the_traced_inputs(tmp_path):
    # torch.jit.load(_restore_shapes=True) is what reads traced_inputs.pkl: it types forward's input
    # with the example's shape (and reads the empty records as whole storages). hnf's loader must not.
    path = _traced("plain", tmp_path / "plain.ts")

    def input_sizes(module: torch.jit.ScriptModule) -> list | None:
        return list(module.graph.inputs())[1].type().sizes()

    assert input_sizes(torch.jit.load(str(path), _restore_shapes=True)) == [8, 3]  # the control
    assert input_sizes(read_torchscript_module(path, BUDGET)) is None


def _nerfstudio_head() -> torch.nn.Module:
    """nerfstudio 1.1.5's own SDFField (small settings, its pure-torch hash grid) with the SDF
    output as forward, as docs/interop.md's SdfHead exports it."""
    pytest.importorskip("nerfstudio", reason="nerfstudio is not installed; `make setup` installs nerfstudio==1.1.5")
    from tests.test_nerfstudio import TorchHashAsTcnn, build_field

    field, _ = build_field(TorchHashAsTcnn, num_levels=4, max_res=32, log2_hashmap_size=10, hidden_dim=32)

    class SdfHead(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.field = field

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.field.forward_geonetwork(x)[:, 0]

    return SdfHead().eval()


@pytest.mark.parametrize("field", ["mlp", "nerfstudio-sdf"])
def test_hnf_normals_of_a_traced_field_are_torchs(tmp_path, capsys, field):
    module = SmallField() if field == "mlp" else _nerfstudio_head()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        path = _save(torch.jit.trace(module, torch.rand(64, 3) * 2 - 1), tmp_path / "sdf.ts")
    assert "traced_inputs.pkl" in _members(path)
    points = _points(200).numpy()
    np.save(tmp_path / "pts.npy", points)
    code, _, err = run_cli(["normals", path, "--points", tmp_path / "pts.npy", "-m", "ad", "-o", tmp_path / "n.h5",
                            "-q", "--json"], capsys)
    assert code == 0, err
    reference = torch.jit.load(str(path))
    x = torch.from_numpy(points).requires_grad_()
    sdf = reference(x)
    gradient, = torch.autograd.grad(sdf.sum(), x)
    with h5py.File(tmp_path / "n.h5") as out:
        np.testing.assert_allclose(out["sdf"][:], sdf.detach().numpy(), rtol=0, atol=1e-6)
        np.testing.assert_allclose(out["normals"][:], torch.nn.functional.normalize(gradient, dim=-1).numpy(),
                                   rtol=0, atol=1e-6)
    code, _, err = run_cli(["normals", path, "--points", tmp_path / "pts.npy", "-o", tmp_path / "p.h5", "-q"], capsys)
    assert code == 0, err  # the default operator (polyfit) too


# ------------------------------------------------------------------ hostile traced_inputs members


PICKLE = "traced_inputs.pkl"


def _replace(member: str, data: bytes | None):
    return lambda name, old: data if name == member else old


def _extra(*members: tuple[str, bytes]):
    edit = type("AddMembers", (), {"__call__": lambda self, name, data: data, "extra": list(members)})()
    return edit


def _renamed_global(old: str, new: str):
    """traced_inputs.pkl with one GLOBAL opcode (``c`` module NEWLINE name NEWLINE) naming another object."""
    def encoded(name: str) -> bytes:
        return b"c" + name.replace(" ", "\n").encode() + b"\n"

    def edit(name, data):
        if name != "traced_inputs.pkl":
            return data
        assert encoded(old) in data
        return data.replace(encoded(old), encoded(new))
    return edit


def _deflated(path: Path, member: str) -> Path:
    """The archive with ``member`` deflated (torch stores every pickle uncompressed)."""
    copy = path.with_name(f"deflated-{path.name}")
    with zipfile.ZipFile(path) as old, zipfile.ZipFile(copy, "w") as new:
        for info in old.infolist():
            deflate = info.filename.endswith("/" + member)
            new.writestr(info.filename, old.read(info), zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED)
    return copy


def _eval_pickle(marker: Path) -> bytes:
    return f"cbuiltins\neval\n(V__import__('os').system('touch {marker}')\ntR.".encode()


def _numel(data: bytes) -> int:
    """The element count of traced_inputs.pkl's first storage."""
    ops = list(pickletools.genops(data))
    start = next(i for i, (op, arg, _) in enumerate(ops) if arg == "cpu")
    return next(arg for op, arg, _ in ops[start + 1:] if isinstance(arg, int) and op.name.startswith("BININT"))


UNKNOWN = ", which torch.jit.save does not write"
UNDECLARED = "which no traced_inputs.pkl in it declares"
# case: (edit of the plain trace given the marker, text the error names, a pickle that runs code if unpickled)
HOSTILE = {
    "system-global": (lambda m: _replace(PICKLE, pickle.dumps(Payload(m), protocol=2)), "posix system", True),
    "eval-global": (lambda m: _replace(PICKLE, _eval_pickle(m)), "builtins eval", True),
    "stack-global": (lambda m: _replace(PICKLE, pickle.dumps(Payload(m), protocol=4)), "STACK_GLOBAL", True),
    "reduce-of-a-class": (lambda m: _renamed_global("torch._utils _rebuild_tensor_v2", "__torch__ Evil"),
                          "__torch__ Evil", False),
    "truncated-pickle": (lambda m: lambda n, d: d[: len(d) // 2] if n == PICKLE else d, "not a whole pickle", False),
    "storage-past-record": (lambda m: _replace("traced_inputs/0", bytes(12)), "elements for traced_inputs/0", False),
    "missing-record": (lambda m: _replace("traced_inputs/0", None), "does not hold as a plain record", False),
    "undeclared-record": (lambda m: _extra(("traced_inputs/1", b"")), "traced_inputs/1, " + UNDECLARED, False),
    "records-without-pickle": (lambda m: _replace(PICKLE, None), "traced_inputs/0, " + UNDECLARED, False),
    "dot-dot-name": (lambda m: _extra(("traced_inputs/../x", b"")), "traced_inputs/../x" + UNKNOWN, False),
    "space-in-name": (lambda m: _extra(("traced_inputs/0 ", b"")), "traced_inputs/0 " + UNKNOWN, False),
    "space-in-pickle-name": (lambda m: _extra(("traced inputs.pkl", b"\x80\x02N.")), "traced inputs.pkl" + UNKNOWN,
                             False),
    "huge-pickle": (lambda m: _replace(PICKLE, b"\x80\x02N." + bytes(65 * 2**20)), "MiB pickle", False),
}


@pytest.fixture(scope="module")
def plain_trace(tmp_path_factory):
    folder = tmp_path_factory.mktemp("traced")
    np.save(folder / "pts.npy", _points(32).numpy())
    return _traced("plain", folder / "plain.ts"), folder / "pts.npy"


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_traced_inputs_are_refused_without_running_code(plain_trace, tmp_path, case):
    make, needle, runs_code = HOSTILE[case]
    base, pts = plain_trace
    marker = tmp_path / "marker"
    path = _rewrite(base, tmp_path / f"{case}.ts", make(marker))
    if runs_code:  # the control: the member runs code when unpickled
        with zipfile.ZipFile(path) as archive:
            data = archive.read(next(n for n in archive.namelist() if n.endswith("/traced_inputs.pkl")))
        try:
            pickle.loads(data)
        except Exception:  # noqa: BLE001 - the payload ran before anything failed
            pass
        assert marker.exists(), "the payload is not live, so this case proves nothing"
        marker.unlink()
    _assert_hnf_refuses(path, pts, needle, marker)


def test_the_crafted_storage_case_edits_a_real_count(plain_trace):
    # storage-past-record gives traced_inputs/0 12 bytes: fewer than the 8 x 3 floats the pickle declares
    with zipfile.ZipFile(plain_trace[0]) as archive:
        data = archive.read(next(n for n in archive.namelist() if n.endswith("/traced_inputs.pkl")))
    assert _numel(data) * 4 > 12


def test_compressed_and_duplicated_traced_inputs_are_refused(plain_trace, tmp_path):
    base, pts = plain_trace
    marker = tmp_path / "marker"
    _assert_hnf_refuses(_deflated(base, "traced_inputs.pkl"), pts, "compressed member", marker)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns of the duplicate name
        twice = _rewrite(base, tmp_path / "twice.ts", _extra(("traced_inputs/0", bytes(96))))
    _assert_hnf_refuses(twice, pts, "twice", marker)
