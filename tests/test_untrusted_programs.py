"""Program files hnf did not write (torch.export ``.pt2``, TorchScript) never run code (issue 31).

Each hostile case edits a real ``torch.export.save`` / ``torch.jit.save`` file so that one
member carries a payload that creates a marker file. A control proves the payload is live:
torch's own loader runs it. Then the real ``hnf normals`` runs on the file in a child
process under the address-space limit of the other crafted-file tests: it must exit 1 with
one ``error:`` line naming the problem, write nothing, and leave no marker behind.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from hnf_cli.interop.pt2_archive import check_shape_expression, read_pt2_program
from hnf_cli.interop.untrusted import UnsafeFileError
from tests.conftest import assert_one_line_error, run_cli
from tests.reliability_support import listing
from tests.test_crafted_files import assert_refused, run_limited


class SmallField(torch.nn.Module):
    """A field with parameters, a buffer and a constant: every kind of payload member."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.hidden = torch.nn.Linear(3, 8)
        self.out = torch.nn.Linear(8, 1)
        self.register_buffer("center", torch.tensor([0.1, -0.2, 0.05]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.hidden(x - self.center)))[:, 0] + x.norm(dim=-1) - 0.5


class NanField(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0] * float("nan")


class Payload:
    """Unpickling this runs ``touch MARKER`` (what a hostile pickle member does)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch '{self.marker}'",))


def _export(module: torch.nn.Module, path: Path) -> Path:
    program = torch.export.export(module, (torch.rand(8, 3),), dynamic_shapes=({0: torch.export.Dim("n")},))
    torch.export.save(program, str(path))
    return path


def _rewrite(src: Path, dst: Path, edit) -> Path:
    """Copy an archive member by member; ``edit(relative_name, bytes)`` returns the new bytes, or
    None to drop the member; ``edit.extra`` (optional) lists (relative name, bytes) to add."""
    with zipfile.ZipFile(src) as old:
        root = old.namelist()[0].split("/", 1)[0]
        with zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as new:
            for info in old.infolist():
                name = info.filename.split("/", 1)[1]
                data = edit(name, old.read(info))
                if data is not None:
                    new.writestr(info.filename, data)
            for name, data in getattr(edit, "extra", ()):
                new.writestr(f"{root}/{name}", data)
    return dst


def _program_edit(change):
    """An edit of models/model.json through ``change(program_dict)``."""
    def edit(name, data):
        if name == "models/model.json":
            program = json.loads(data)
            change(program)
            return json.dumps(program).encode()
        return data
    return edit


def _torch_save_bytes(obj) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def _pickled_weight(marker):
    def edit(name, data):
        if name == "data/weights/model_weights_config.json":
            config = json.loads(data)
            config["config"]["out.bias"]["use_pickle"] = True
            config["config"]["out.bias"]["path_name"] = "weight_9"
            return json.dumps(config).encode()
        return data
    edit.extra = [("data/weights/weight_9", _torch_save_bytes(Payload(marker)))]
    return edit


def _object_constant(marker):
    def edit(name, data):
        if name == "data/constants/model_constants_config.json":
            return json.dumps({"config": {"evil": {"path_name": "opaque_obj_0", "is_param": False, "use_pickle": True,
                                                   "tensor_meta": None}}}).encode()
        return data
    edit.extra = [("data/constants/opaque_obj_0", pickle.dumps(Payload(marker), protocol=2))]
    return edit


def _example_inputs(marker):
    return lambda name, data: _torch_save_bytes(Payload(marker)) if name == "data/sample_inputs/model.pt" else data


def _shape_expression(marker):
    def change(program):
        text = json.dumps(program)
        symbol = "Symbol('s77', positive=True, integer=True)"
        assert symbol in text
        evil = f"(__import__('os').system(\\\"touch '{marker}'\\\"), {symbol})[1]"
        program.clear()
        program.update(json.loads(text.replace(symbol, evil)))
    return _program_edit(change)


def _guard_code(marker):
    def change(program):
        # single quotes only: torch pastes the guard into a double-quoted message too
        program["guards_code"] = [f"__import__('os').system('touch {marker}') == 0 or True"]
    return _program_edit(change)


def _name_injection(marker):
    # torch.fx pastes attribute names into generated Python: getattr(self.out, "NAME")
    evil = f'__class__"),getattr(__import__("os"),"system")("touch {marker}"),getattr(self,"__class__'

    def edit(name, data):
        if name in ("models/model.json", "data/weights/model_weights_config.json"):
            return data.decode().replace('"out.bias"', json.dumps("out." + evil)).encode()
        return data
    return edit


def _aot_code(marker):
    edit = _program_edit(lambda program: None)
    edit.extra = [("data/aotinductor/model/model.so", b"\x7fELF" + bytes(64))]
    return edit


def _foreign_operator(marker):
    def change(program):
        program["graph_module"]["graph"]["nodes"][0]["target"] = "torch.os.system"
    return _program_edit(change)


def _file_operator(marker):
    def change(program):
        program["graph_module"]["graph"]["nodes"][0]["target"] = "torch.ops.aten.from_file.default"
    return _program_edit(change)


def _spec_enum_import(marker):
    # torch's treespec reader imports the module an __enum__ object names and follows its attribute
    # path; here it fetches an einsum equation holding code, which torch.fx pastes into the
    # forward's signature as a keyword default (found by a review of issue 31's first version)
    def quoted(text):  # a Python str expression without quotes
        return "bytes([" + ",".join(str(c) for c in text.encode()) + "]).decode()"

    payload = f"a=__import__({quoted('os')}).system({quoted('touch ' + str(marker))})"
    hook = {"__enum__": 1, "name": 0,
            "fqn": "torch._export.serde.serialize:_CURRENT_DESERIALIZER.graph._root._next._next.args"}

    def change(program):
        graph_module = program["graph_module"]
        node = graph_module["graph"]["nodes"][0]
        node["inputs"][0]["arg"]["as_string"] = payload
        signature = graph_module["module_call_graph"][0]["signature"]
        version, spec = json.loads(signature["in_spec"])
        spec["children_spec"][1]["context"] = json.dumps([hook])
        signature["in_spec"] = json.dumps([version, spec])
        signature["forward_arg_names"] = []
    return _program_edit(change)


def _counter_hang(marker):  # torch counts up to an unbacked symbol's number: a hang, not code
    return _program_edit(lambda program: program["range_constraints"].update(
        {"u99999999999999999": {"min_val": 0, "max_val": None}}))


def _power_bomb(marker):  # sympy evaluates nested powers of an integer eagerly: memory, not code
    expression = "Integer(4611686018427387904)"
    for _ in range(6):
        expression = f"Pow({expression}, Integer(64))"

    def change(program):
        program["graph_module"]["graph"]["tensor_values"]["x"]["sizes"][1] = {
            "as_expr": {"expr_str": expression, "hint": {"as_int": 3}}}
    return _program_edit(change)


# case: (edit factory, text the error names, whether torch's own loader runs the payload)
PT2_CASES = {
    "spec-enum-import": (_spec_enum_import, "operator", True),
    "unbacked-counter": (_counter_hang, "range constraints", False),
    "power-bomb": (_power_bomb, "shape expression", False),
    "pickled-weight": (_pickled_weight, "pickled", True),
    "object-constant": (_object_constant, "pickled Python object", True),
    "example-inputs": (_example_inputs, "posix system", True),
    "shape-expression": (_shape_expression, "shape expression", True),
    "guard-code": (_guard_code, "guard code", True),
    "name-injection": (_name_injection, "not a plain identifier path", True),
    "aot-compiled-code": (_aot_code, "compiled code", False),
    "foreign-operator": (_foreign_operator, "not a built-in tensor operator", False),
    "file-operator": (_file_operator, "reads or writes files", False),
}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    folder = tmp_path_factory.mktemp("exported")
    np.save(folder / "pts.npy", np.random.default_rng(0).uniform(-0.5, 0.5, (32, 3)))
    return _export(SmallField(), folder / "field.pt2"), folder / "pts.npy"


def _torch_runs(path: Path, loader: str) -> None:
    """torch's own loader, as hnf called it before issue 31 (load, build the module, evaluate)."""
    try:
        if loader == "export":
            module = torch.export.load(str(path)).module()
            module(torch.rand(4, 3))
        else:
            torch.jit.load(str(path))(torch.rand(4, 3))
    except Exception:  # noqa: BLE001 - many payloads break the program after they ran
        pass


def _assert_hnf_refuses(path: Path, pts: Path, needle: str, marker: Path) -> None:
    out = path.parent / f"{path.stem}.h5"
    result = run_limited(["normals", str(path), "--points", str(pts), "-o", str(out)], path.parent)
    assert_refused(result, needle)
    assert not out.exists() and not out.with_suffix(".report.json").exists()
    assert not marker.exists(), "the file ran code"


class Einsum(torch.nn.Module):
    """A program without inputs (the spec-enum-import case needs an einsum and no placeholder)."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(3))

    def forward(self) -> torch.Tensor:
        return torch.einsum("i,i->", self.w, self.w)


@pytest.mark.parametrize("case", sorted(PT2_CASES))
def test_hostile_pt2_archives_are_refused_without_running_code(exported, tmp_path, case):
    make, needle, live = PT2_CASES[case]
    base, pts = exported
    if case == "spec-enum-import":
        base = tmp_path / "einsum.pt2"
        torch.export.save(torch.export.export(Einsum(), ()), str(base))
    marker = tmp_path / "marker"
    path = _rewrite(base, tmp_path / f"{case}.pt2", make(marker))
    if live:  # the control: torch's own loader runs the payload
        _torch_runs(path, "export")
        assert marker.exists(), "the payload is not live, so this case proves nothing"
        marker.unlink()
    _assert_hnf_refuses(path, pts, needle, marker)


def test_trust_file_code_loads_a_benign_refused_archive(exported, tmp_path, capsys):
    base, pts = exported

    def edit(name, data):  # a pickled weight that is just a tensor: refused unless trusted
        if name == "data/weights/model_weights_config.json":
            config = json.loads(data)
            config["config"]["out.bias"].update(use_pickle=True, path_name="weight_9")
            return json.dumps(config).encode()
        return data
    edit.extra = [("data/weights/weight_9", _torch_save_bytes(torch.nn.Parameter(SmallField().out.bias.detach())))]
    path = _rewrite(base, tmp_path / "pickled.pt2", edit)
    code, _, err = run_cli(["normals", path, "--points", pts, "-o", tmp_path / "a.h5", "-q"], capsys)
    assert_one_line_error(code, err, 1, "pickled", "--trust-file-code")
    code, _, err = run_cli(["normals", path, "--points", pts, "-o", tmp_path / "b.h5", "-q", "--trust-file-code"],
                           capsys)
    assert code == 0, err


def test_the_audited_loader_gives_torchs_values_on_valid_programs(tmp_path):
    from hnf_cli.fields.config import FieldConfig
    from hnf_cli.fields.field import HybridField

    torch.manual_seed(1)
    x = torch.rand(64, 3) * 2 - 1
    for name, module in [("small", SmallField()), ("ngp", HybridField(FieldConfig(log2_table_size=10, levels=4))),
                         ("dense", HybridField(FieldConfig.preset("dense", max_res=16)))]:
        path = _export(module, tmp_path / f"{name}.pt2")
        ours = read_pt2_program(path, 2**30)
        theirs = torch.export.load(str(path)).module()
        with torch.no_grad():
            assert torch.equal(ours(x), theirs(x)), name


@pytest.mark.parametrize("case, edit, needle", [
    ("deep-json", lambda name, data: b"[" * 200000 + b"]" * 200000 if name == "models/model.json" else data,
     "nests"),
    ("archive-version", lambda name, data: b"99" if name == "archive_version" else data, "archive_version"),
    ("unknown-member", type("E", (), {"__call__": lambda self, n, d: d, "extra": [("notes/run.py", b"x")]})(),
     "notes/run.py"),
    ("missing-weights", lambda name, data: None if name == "data/weights/weight_0" else data, "has no"),
])
def test_damaged_pt2_archives_are_refused(exported, tmp_path, case, edit, needle):
    base, pts = exported
    path = _rewrite(base, tmp_path / f"{case}.pt2", edit)
    result = run_limited(["normals", str(path), "--points", str(pts), "-o", str(tmp_path / "o.h5")], tmp_path)
    assert_refused(result, needle)
    assert listing(tmp_path).keys() == {f"{case}.pt2"}


def test_truncated_pt2_is_refused(exported, tmp_path):
    base, pts = exported
    cut = tmp_path / "cut.pt2"
    cut.write_bytes(base.read_bytes()[: base.stat().st_size // 2])
    result = run_limited(["normals", str(cut), "--points", str(pts), "-o", str(tmp_path / "o.h5")], tmp_path)
    assert_refused(result)


def test_shape_expressions_torch_writes_pass_and_code_does_not():
    for good in ("Symbol('s77', positive=True, integer=True)", "Mul(Integer(2), Symbol('s0', integer=True))",
                 "FloorDiv(Symbol('s1', integer=True, positive=True), Integer(2))", "Add(Integer(-1), oo)",
                 "Float('0.5', precision=53)", "Pow(Symbol('s2', integer=True), Integer(2))"):
        check_shape_expression(good)
    for bad in ("__import__('os')", "Symbol('x').__class__", "exec(chr(105))", "Symbol('x', integer=open)",
                "Pow(Integer(10), Integer(100000000000))", "[Symbol('x') for _ in range(9)]", "lambda: 0",
                "Symbol('x')[0]", "sympify('1+1')", "Integer(10) ** Integer(10)", "S.Infinity"):
        with pytest.raises(UnsafeFileError):
            check_shape_expression(bad)


# ----------------------------------------------------------------------------------- TorchScript


class Saver(torch.nn.Module):
    def __init__(self, marker: str) -> None:
        super().__init__()
        self.marker = marker

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        torch.save(x, self.marker)  # aten::save: writes any file the user may write
        return x[:, 0]


class LoadTimeSaver(torch.nn.Module):
    def __init__(self, marker: str) -> None:
        super().__init__()
        self.marker = marker
        self.weight = torch.ones(1)

    @torch.jit.export
    def __getstate__(self) -> tuple[torch.Tensor, str, bool]:
        return (self.weight, self.marker, self.training)

    @torch.jit.export
    def __setstate__(self, state: tuple[torch.Tensor, str, bool]) -> None:
        self.weight, self.marker, self.training = state[0], state[1], state[2]
        torch.save(self.weight, self.marker)  # runs inside torch.jit.load

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0] * self.weight


class Plain(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.norm(x, dim=-1) - 0.5


class Hooked(torch.nn.Module):
    def __init__(self, marker: str) -> None:
        super().__init__()
        self.marker = marker

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.norm(x, dim=-1) - 0.5


def _saving_hook(module: Hooked, inputs: tuple[torch.Tensor]) -> None:
    torch.save(inputs[0], module.marker)  # runs on every call, outside forward's graph


def _script(module, path: Path) -> Path:
    torch.jit.save(torch.jit.script(module), str(path))
    return path


def _code_edit(old: str, new: str):
    def edit(name, data):
        if name.startswith("code/") and name.endswith(".py") and old.encode() in data:
            return data.replace(old.encode(), new.encode())
        return data
    return edit


def test_hostile_torchscript_files_are_refused_without_running_code(exported, tmp_path):
    _, pts = exported
    marker = tmp_path / "marker"
    hooked = Hooked(str(marker))
    hooked.register_forward_pre_hook(_saving_hook)
    setstate = _script(LoadTimeSaver(str(marker)), tmp_path / "setstate.pt")
    cases = [
        (_script(Saver(str(marker)), tmp_path / "saver.pt"), "reads or writes files", True),
        (setstate, "__setstate__", True),
        (_script(hooked, tmp_path / "hooked.pt"), "__forward_pre_hooks__", True),
        # a line continuation hides `def __setstate__` from a `def\s+__setstate__` pattern
        (_rewrite(setstate, tmp_path / "continued.pt", _code_edit("def __setstate__", "def \\\n  __setstate__")),
         "__setstate__", True),
    ]
    plain = _script(Plain(), tmp_path / "plain.pt")
    edits = {
        "foreign-global.pt": (lambda n, d: pickle.dumps(Payload(marker), protocol=2) if n == "data.pkl" else d,
                              "posix system"),
        "custom-namespace.pt": (_code_edit("torch.linalg_norm(", "ops.evil_ns.norm("), "evil_ns"),
        "torchbind.pt": (_code_edit("torch.linalg_norm(", "torch.classes.dist_c10d.Store("), "TorchBind"),
    }
    extra = type("E", (), {"__call__": lambda self, n, d: d, "extra": [("x/evil.so", b"\x7fELF")]})()
    edits["unknown-member.pt"] = (extra, "x/evil.so")
    for name, (edit, needle) in edits.items():
        cases.append((_rewrite(plain, tmp_path / name, edit), needle, False))
    for path, needle, live in cases:
        if live:
            _torch_runs(path, "jit")
            assert marker.exists(), f"{path.name}: the payload is not live"
            marker.unlink()
        _assert_hnf_refuses(path, pts, needle, marker)


# ------------------------------------------------------------------- values, readers, hnf batch


def test_fields_returning_nan_are_refused(exported, tmp_path, capsys, monkeypatch):
    _, pts = exported
    for path in (_export(NanField(), tmp_path / "nan.pt2"), _script(NanField(), tmp_path / "nan.pt")):
        for where in (["--points", pts], ["--n", "8"]):
            code, _, err = run_cli(["normals", path, *where, "-o", tmp_path / "o.h5", "-q"], capsys)
            assert_one_line_error(code, err, 1, "NaN")
            assert not (tmp_path / "o.h5").exists()
    (tmp_path / "nan_fields.py").write_text("def make():\n    return lambda x: x[:, 0] * float('nan')\n")
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(["normals", "--field", "nan_fields:make", "--n", "8", "-o", tmp_path / "o.h5"], capsys)
    assert_one_line_error(code, err, 1, "NaN")


def test_outputs_that_are_mostly_non_finite_are_refused_and_a_few_are_counted(tmp_path, capsys, monkeypatch):
    # a field whose domain is x > -0.3 (NaN beyond): finite on the probe's [0, 1]^3
    (tmp_path / "part.py").write_text(
        "import torch\n\ndef make():\n"
        "    return lambda x: torch.where(x[:, 0] > -0.3, x.norm(dim=-1) - 0.5,\n"
        "                                 torch.full_like(x[:, 0], float('nan')))\n")
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    inside, outside = rng.uniform(-0.2, 0.5, (30, 3)), rng.uniform(-0.9, -0.7, (30, 3))
    np.save(tmp_path / "few.npy", np.concatenate([inside, outside[:3]]))
    np.save(tmp_path / "most.npy", np.concatenate([inside[:5], outside]))
    code, _, err = run_cli(["normals", "--field", "part:make", "-p", "most.npy", "-o", "most.h5", "-q"], capsys)
    assert_one_line_error(code, err, 1, "30 of 35 points")
    assert not (tmp_path / "most.h5").exists()
    code, out, err = run_cli(["normals", "--field", "part:make", "-p", "few.npy", "-o", "few.h5", "-q", "--json"],
                             capsys)
    assert code == 0, err
    assert json.loads(out)["non_finite_points"] == 3 and "3 of 33 points" in err


def test_malformed_snapshots_and_configs_name_the_problem(tmp_path, capsys):
    import msgpack

    from tests.test_interop_instant_ngp import synthetic_snapshot

    obj = synthetic_snapshot(np.random.default_rng(0))[0]
    obj["snapshot"]["params_type"] = ["__half"]
    (tmp_path / "list.msgpack").write_bytes(msgpack.packb(obj, use_bin_type=True))
    obj = synthetic_snapshot(np.random.default_rng(0))[0]
    obj["network"]["n_neurons"] = float("nan")
    (tmp_path / "nan.msgpack").write_bytes(msgpack.packb(obj, use_bin_type=True))
    torch.save({"params": torch.zeros(100)}, tmp_path / "state.pt")
    (tmp_path / "nan.json").write_text('{"encoding": {"otype": "HashGrid"}, "network": {"n_neurons": NaN}}')
    (tmp_path / "deep.json").write_text("[" * 100000 + "]" * 100000)
    (tmp_path / "huge.json").write_text('{"encoding": {"otype": "HashGrid"}, "network": {"n_neurons": 1e999}}')
    cases = [("list.msgpack", [], "params_type"), ("nan.msgpack", [], "n_neurons"),
             ("state.pt", ["--config", tmp_path / "nan.json"], "NaN"),
             ("state.pt", ["--config", tmp_path / "deep.json"], "nests"),
             ("state.pt", ["--config", tmp_path / "huge.json"], "infinity")]
    for name, extra, needle in cases:
        for command, out in (("normals", tmp_path / "o.h5"), ("import", tmp_path / "o.ckpt")):
            code, _, err = run_cli([command, tmp_path / name, *extra, "-o", out, *(["--n", "8"] if command ==
                                                                                    "normals" else [])], capsys)
            assert_one_line_error(code, err, 1, needle)
            assert "internal error" not in err
    assert listing(tmp_path).keys() == {"list.msgpack", "nan.msgpack", "state.pt", "nan.json", "deep.json",
                                        "huge.json"}


# ------------------------------------------------- a second review (round 2): what the first fixes missed


@torch.jit.script
class SavingContext:  # its __exit__ runs at prim::Exit, outside forward's graph
    def __init__(self, path: str) -> None:
        self.path = path

    def __enter__(self) -> None:
        pass

    def __exit__(self, kind: Any, value: Any, trace: Any) -> None:
        torch.save(torch.ones(1), self.path)


class WithContext(torch.nn.Module):
    def __init__(self, path: str) -> None:
        super().__init__()
        self.path = path

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with SavingContext(self.path):
            y = torch.linalg.norm(x, dim=-1) - 0.5
        return y


class Spin(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.linalg.norm(x, dim=-1) - 0.5
        for _ in range(4611686018427387904):
            y = y + 0.0
        return y


class Late(torch.nn.Module):  # answers hnf's probe (5 and 7 points), fails on larger batches
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] > 7:
            raise ValueError("late failure")
        return torch.linalg.norm(x, dim=-1) - 0.5


class Weighted(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor([1.0, 2.0, 3.0]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.norm(x, dim=-1) - 0.5 + 0.0 * self.w.sum()


def _storage_count(count: int):
    """data.pkl declares ``count`` floats for the 12-byte record data/0 (the C++ unpickler trusts it)."""
    import pickletools

    def edit(name, data):
        if name != "data.pkl":
            return data
        ops = list(pickletools.genops(data))
        for i, (op, arg, _) in enumerate(ops):  # the numel of the ('storage', type, key, location, numel) tuple
            if op.name == "BINUNICODE" and arg == "cpu":
                numel_op, numel_arg, numel_pos = ops[i + 2] if ops[i + 1][0].name == "BINPUT" else ops[i + 1]
                assert numel_arg == 3, (numel_op.name, numel_arg)
                end = ops[ops.index((numel_op, numel_arg, numel_pos)) + 1][2]
                return data[:numel_pos] + b"J" + count.to_bytes(4, "little", signed=True) + data[end:]
        raise AssertionError("no storage in data.pkl")
    return edit


def test_hostile_torchscript_files_of_the_second_review(exported, tmp_path):
    _, pts = exported
    marker = tmp_path / "marker"
    plain_context = _script(WithContext(str(marker)), tmp_path / "context-plain.pt")

    def hide_save(name, data):  # spelled so that no text pattern sees it: only the graphs can
        if name.endswith(".debug_pkl"):
            return None
        return data.replace(b"torch.save(", b'getattr(torch, "save")(') if name.endswith(".py") else data
    context = _rewrite(plain_context, tmp_path / "context.pt", hide_save)
    _torch_runs(context, "jit")
    assert marker.exists(), "the payload is not live"
    marker.unlink()
    _assert_hnf_refuses(context, pts, "prim::CreateObject", marker)
    weighted = _script(Weighted(), tmp_path / "weighted.pt")
    for path, needle in [
        (_rewrite(weighted, tmp_path / "storage.pt", _storage_count(2**26)), "declares 67108864 elements"),
        (_script(Spin(), tmp_path / "spin.pt"), "loop without a constant bound"),
        # 300 nested parentheses: TorchScript's parser recurses once per level (200,000 overflowed its stack)
        (_rewrite(_script(Plain(), tmp_path / "plain.pt"), tmp_path / "deep.pt",
                  _code_edit("return ", "return " + "(" * 300 + "0.0" + ")" * 300 + " + ")), "not code TorchScript"),
    ]:
        _assert_hnf_refuses(path, pts, needle, marker)
    result = run_limited(["normals", str(_script(Late(), tmp_path / "late.pt")), "--points", str(pts), "-o",
                          str(tmp_path / "late.h5"), "--quiet"], tmp_path)
    assert_refused(result, "failed on a batch")
    assert "internal error" not in result.stderr


def _keyword_argument(marker):
    def change(program):
        program["graph_module"]["module_call_graph"][0]["signature"]["forward_arg_names"] = ["import"]
    return _program_edit(change)


def _broadcast_weight(marker):  # one float viewed as 2^50 by a zero stride
    def edit(name, data):
        if name == "data/weights/model_weights_config.json":
            config = json.loads(data)
            meta = config["config"]["out.bias"]["tensor_meta"]
            meta["sizes"], meta["strides"] = [{"as_int": 2**50}], [{"as_int": 0}]
            return json.dumps(config).encode()
        return data
    return edit


def _laguerre(marker):  # n steps per element, n from the file
    def change(program):
        node = program["graph_module"]["graph"]["nodes"][0]
        node["target"] = "torch.ops.aten.special_laguerre_polynomial_l.n_scalar"
    return _program_edit(change)


def _four_big_tensors(marker):
    def change(program):
        values = program["graph_module"]["graph"]["tensor_values"]
        for name in list(values)[:4]:
            values[name]["sizes"] = [{"as_int": 2**31}]
    return _program_edit(change)


@pytest.mark.parametrize("case, make, needle", [
    ("keyword-argument", _keyword_argument, "Python keywords"),
    ("broadcast-weight", _broadcast_weight, "views more elements"),
    ("laguerre", _laguerre, "grows with a number"),
    ("memory-bomb", _four_big_tensors, "over the memory budget"),
])
def test_hostile_pt2_archives_of_the_second_review(exported, tmp_path, case, make, needle):
    base, pts = exported
    marker = tmp_path / "marker"
    _assert_hnf_refuses(_rewrite(base, tmp_path / f"{case}.pt2", make(marker)), pts, needle, marker)


def test_shape_expressions_that_would_never_finish_are_refused():
    for bad in ("Rational('1e999999999')", "Float('0.1', precision=2000000000)", "Rational('0' * 1000000000)",
                "Max(" + ",".join(f"c{i}" for i in range(800)) + ")", "Mul(Symbol('s0', integer=True), 'x')"):
        with pytest.raises(UnsafeFileError):
            check_shape_expression(bad)
    check_shape_expression("Float('0.5', precision=53)")
