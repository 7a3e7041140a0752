"""Bad input across every command: the exit code, one `error:` line naming the problem and
the fix, no traceback, and no file left behind (hidden temporary outputs included).

Each case is a command line with placeholders, the expected exit code (2 usage error,
1 runtime failure) and words the error line must contain. Inputs live in one folder built
once; each case writes into its own empty output folder (also the working directory, so a
default output name lands there too), which must be unchanged afterwards. Cases already
covered elsewhere (test_query_cli, test_train, test_evaluate, test_finetune_cli) are not
repeated here.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass, field

import h5py
import numpy as np
import pytest
import torch
import trimesh

from hnf_cli.fields.checkpoint import FORMAT_VERSION, Checkpoint, load_checkpoint, save_checkpoint
from tests.conftest import assert_one_line_error, run_cli
from tests.reliability_support import listing, tiny_field

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
FAST_TUNE = ["--steps", "2", "--pool-size", "256", "--batch", "64", "--k", "16", "--quiet"]
FAST_TRAIN = ["--steps", "2", "--pool-size", "256", "--batch", "64", "--log2-table-size", "10", "--quiet"]
EVAL = ["--eval-points", "64", "--k", "32", "--no-surface", "--quiet"]
HUGE_SEED = str(2**70)


class _Exploit:
    """Unpickling this object would create the marker file."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Placeholder -> path of every (good and bad) input file."""
    tiny = tiny_field(tmp_path_factory)
    d = tmp_path_factory.mktemp("bad-inputs")
    good = tiny.checkpoint.read_bytes()
    data = torch.load(tiny.checkpoint, weights_only=True)

    def save(name, **changes):
        torch.save({**data, **changes}, d / name)
        return d / name

    (d / "corrupt.ckpt").write_bytes(np.random.default_rng(0).bytes(5000))
    (d / "truncated.ckpt").write_bytes(good[: len(good) // 2])
    (d / "empty.ckpt").write_bytes(b"")
    (d / "folder.ckpt").mkdir()
    torch.save({"model": torch.zeros(3)}, d / "foreign.ckpt")
    save("newer.ckpt", version=FORMAT_VERSION + 1)
    save("siren.ckpt", config={**data["config"], "arch": "siren"})
    save("mismatched.ckpt", state_dict={k: v[..., :1] for k, v in data["state_dict"].items()})
    save("infcentre.ckpt", normalization={"center": [float("inf"), 0.0, 0.0], "scale": 0.45})
    save("nanweights.ckpt", state_dict={k: v * float("nan") for k, v in data["state_dict"].items()})
    torch.save({**data, "training": {"payload": _Exploit(str(d / "PWNED"))}}, d / "evil.ckpt",
               pickle_protocol=pickle.DEFAULT_PROTOCOL)

    (d / "empty.obj").write_bytes(b"")
    (d / "text.obj").write_text("this is a shopping list, not a mesh\n")
    (d / "mesh.txt").write_text("1 2 3\n")
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    box.faces = box.faces[:-2]
    box.export(d / "open.obj")
    (d / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\nf 1 3 4\nf 1 2 4\n")

    pts = np.load(tiny.points)
    np.save(d / "nan.npy", np.vstack([pts[:5], [[np.nan, 0.0, 0.0]]]))
    with h5py.File(d / "inf.h5", "w") as f:
        f["points"] = np.vstack([pts[:5], [[0.0, np.inf, 0.0]]])
    np.save(d / "flat2d.npy", pts[:, :2])
    (d / "header-only.csv").write_text("x,y,z\n")
    np.save(d / "far.npy", np.vstack([pts[:5], [[500.0, 0.0, 0.0]]]))
    np.save(d / "objects.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    return {"ckpt": tiny.checkpoint, "mesh": tiny.mesh, "points": tiny.points, "in": d,
            **{p.name.replace(".", "_"): p for p in d.iterdir()}}


@dataclass(frozen=True)
class Case:
    id: str
    argv: list[str]
    code: int
    needles: tuple[str, ...]
    existing: tuple[str, ...] = ()  # files to create in the output folder first (must survive)
    readonly: bool = False  # make {out}/ro read-only
    marks: tuple = field(default_factory=tuple)


def C(id, argv, code, *needles, existing=(), readonly=False, marks=()):
    return pytest.param(Case(id, argv.split(), code, needles, existing, readonly), id=id, marks=marks)


N = "--points {points} -o {out}/n.h5 --quiet"
CASES = [
    # ---- checkpoints
    C("ckpt-corrupt", f"normals {{corrupt_ckpt}} {N}", 1, "not an hnf checkpoint", "re-create"),
    C("ckpt-truncated", f"curvature {{truncated_ckpt}} {N}", 1, "corrupt or truncated", "re-create"),
    C("ckpt-empty", "evaluate {empty_ckpt} --mesh {mesh} -o {out}/e.json " + " ".join(EVAL), 1, "empty",
      "re-create"),
    C("ckpt-foreign", "sweep-sigma {foreign_ckpt} --mesh {mesh} -o {out}/s.json --quiet", 1,
      "not an hnf field checkpoint", "hnf train"),
    C("ckpt-newer-version", "finetune {newer_ckpt} -o {out}/t.ckpt " + " ".join(FAST_TUNE), 1, "newer",
      "upgrade hnf"),
    C("ckpt-pickled-code", f"normals {{evil_ckpt}} {N}", 1, "safely", "could run code", "re-create"),
    C("ckpt-unknown-arch", f"normals {{siren_ckpt}} {N}", 1, "siren", "re-create"),
    C("ckpt-weights-mismatch", f"curvature {{mismatched_ckpt}} {N}", 1, "weights do not match", "re-create"),
    C("ckpt-infinite-transform", f"normals {{infcentre_ckpt}} {N}", 1, "normalisation transform", "re-create"),
    C("ckpt-nan-weights", f"normals {{nanweights_ckpt}} {N}", 1, "nan or infinite weights", "lower --lr"),
    C("ckpt-missing", "evaluate {in}/none.ckpt --mesh {mesh} -o {out}/e.json " + " ".join(EVAL), 1,
      "does not exist", "check the path"),
    C("ckpt-folder", f"normals {{folder_ckpt}} {N}", 1, "folder", "pass the .ckpt"),
    # ---- meshes
    C("mesh-missing", "evaluate {ckpt} --mesh {in}/none.obj -o {out}/e.json " + " ".join(EVAL), 1,
      "does not exist", "check the path"),
    C("mesh-empty", "sweep-sigma {ckpt} --mesh {empty_obj} -o {out}/s.json --quiet", 1, "empty",
      "closed triangle mesh"),
    C("mesh-not-a-mesh", "evaluate {ckpt} --mesh {text_obj} -o {out}/e.json " + " ".join(EVAL), 1,
      "no triangles", "closed triangle mesh"),
    C("mesh-unsupported-format", "evaluate {ckpt} --mesh {mesh_txt} -o {out}/e.json " + " ".join(EVAL), 2,
      "unsupported format", ".obj"),
    C("mesh-not-watertight-evaluate", "evaluate {ckpt} --mesh {open_obj} -o {out}/e.json " + " ".join(EVAL), 1,
      "not watertight", "close its holes"),
    C("mesh-not-watertight-finetune", "finetune {ckpt} --mesh {open_obj} -o {out}/t.ckpt --eval-points 64 "
      + " ".join(FAST_TUNE), 1, "not watertight", "close its holes"),
    C("mesh-degenerate-normals", "normals {ckpt} --mesh {flat_obj} " + N, 1, "degenerate", "encloses a volume"),
    C("mesh-degenerate-train", "train {flat_obj} -o {out}/t.ckpt " + " ".join(FAST_TRAIN), 1, "degenerate",
      "encloses a volume"),
    # ---- query points
    C("points-nan", "normals {ckpt} --points {nan_npy} -o {out}/n.h5 --quiet", 1, "nan or infinite",
      "remove or fix"),
    C("points-inf-hdf5", "curvature {ckpt} --points {inf_h5} -o {out}/c.h5 --quiet", 1, "nan or infinite",
      "remove or fix"),
    C("points-wrong-shape", "normals {ckpt} --points {flat2d_npy} -o {out}/n.h5 --quiet", 1, "shape",
      "expected (n, 3)"),
    C("points-zero-rows", "curvature {ckpt} --points {header-only_csv} -o {out}/c.h5 --quiet", 1, "no points",
      "non-empty"),
    C("points-far-outside", "normals {ckpt} --points {far_npy} -o {out}/n.h5 --quiet", 2,
      "outside the field's domain", "original frame"),
    C("points-missing", "normals {ckpt} --points {in}/none.npy -o {out}/n.h5 --quiet", 1, "does not exist",
      "check the path"),
    C("points-pickled-objects", "normals {ckpt} --points {objects_npy} -o {out}/n.h5 --quiet", 1,
      "not a numeric", "float array"),
    # ---- sigma, h, k
    C("sigma-negative", f"curvature {{ckpt}} --sigma -1 {N}", 2, "--sigma", "positive"),
    C("sigma-huge-curvature", f"curvature {{ckpt}} --sigma 1000 {N}", 2, "--sigma", "wider than"),
    C("sigma-huge-evaluate", "evaluate {ckpt} --mesh {mesh} --sigma 50 -o {out}/e.json " + " ".join(EVAL), 2,
      "--sigma", "wider than"),
    C("sigma-huge-evaluate-curvature", "evaluate {ckpt} --mesh {mesh} --curvature-sigma 1e9 -o {out}/e.json "
      + " ".join(EVAL), 2, "--curvature-sigma", "wider than"),
    C("sigma-tiny", f"normals {{ckpt}} --sigma 1e-30 {N}", 2, "--sigma", "below", "at least 1e-5"),
    C("sigma-huge-finetune", "finetune {ckpt} --sigma 1e9 --mesh {mesh} --eval-points 64 -o {out}/t.ckpt "
      + " ".join(FAST_TUNE), 2, "sigma", "(0, 1]"),
    C("sigma-huge-train-reg", "train --shape sphere --reg-from-step 1 --reg-sigma 5 -o {out}/t.ckpt "
      + " ".join(FAST_TRAIN), 2, "--reg-sigma"),
    C("h-zero", f"curvature {{ckpt}} -m fd --h 0 {N}", 2, "--h", "positive"),
    C("h-negative-evaluate", "evaluate {ckpt} --mesh {mesh} --h -1 -o {out}/e.json " + " ".join(EVAL), 2, "--h",
      "positive"),
    C("h-tiny", f"normals {{ckpt}} -m fd --h 1e-12 {N}", 2, "--h", "below", "at least"),
    C("k-too-small-curvature", f"curvature {{ckpt}} --k 10 {N}", 2, "k must exceed", "10 coefficients"),
    C("k-too-small-finetune", "finetune {ckpt} -o {out}/t.ckpt " + " ".join(FAST_TUNE) + " --k 2", 2,
      "k must exceed"),
    C("k-too-small-sweep", "sweep-sigma {ckpt} --mesh {mesh} --k 3 -o {out}/s.json --quiet", 2, "--k 3",
      "must exceed"),
    # ---- methods, samplers, architectures, other values
    C("method-not-sweepable", "sweep-sigma {ckpt} --mesh {mesh} --target curvature -m sfd256 -o {out}/s.json", 2,
      "cannot be swept", "polyfit"),
    C("sampler-unknown-ad", f"normals {{ckpt}} -m ad --sampler lhs {N}", 2, "unknown sampler", "iid"),
    C("sampler-unknown-evaluate", "evaluate {ckpt} --mesh {mesh} --sampler halton -o {out}/e.json "
      + " ".join(EVAL), 2, "unknown sampler", "sobol"),
    C("sampler-unknown-finetune", "finetune {ckpt} --sampler lhs -o {out}/t.ckpt " + " ".join(FAST_TUNE), 2,
      "unknown sampler", "shared"),
    C("arch-unknown-case", "train --shape sphere --arch NGP -o {out}/t.ckpt " + " ".join(FAST_TRAIN), 2,
      "--arch", "ngp"),
    C("max-memory-zero", f"normals {{ckpt}} --max-memory 0 {N}", 2, "--max-memory", "positive"),
    C("seed-huge-normals", f"normals {{ckpt}} --seed {HUGE_SEED} {N}", 2, "--seed", "2^63-1"),
    C("seed-negative-evaluate", "evaluate {ckpt} --mesh {mesh} --seed -1 -o {out}/e.json " + " ".join(EVAL), 2,
      "--seed", "2^63-1"),
    C("seed-huge-sweep", f"sweep-sigma {{ckpt}} --mesh {{mesh}} --seed {HUGE_SEED} -o {{out}}/s.json", 2,
      "--seed", "2^63-1"),
    C("seed-huge-train", f"train --shape sphere --seed {HUGE_SEED} -o {{out}}/t.ckpt " + " ".join(FAST_TRAIN), 2,
      "--seed"),
    C("seed-huge-finetune", f"finetune {{ckpt}} --seed {HUGE_SEED} -o {{out}}/t.ckpt " + " ".join(FAST_TUNE), 2,
      "--seed"),
    C("n-absurd", "normals {ckpt} --n 10000000000000 -o {out}/n.h5 --quiet", 2, "--n", "gib", "fewer points"),
    C("mc-resolution-absurd", "evaluate {ckpt} --mesh {mesh} --mc-resolution 100000 -o {out}/e.json "
      "--eval-points 64 --k 32 --quiet", 2, "--mc-resolution", "gib", "--no-surface"),
    C("eval-points-absurd", "evaluate {ckpt} --mesh {mesh} --eval-points 100000000000000 -o {out}/e.json "
      "--k 32 --no-surface --quiet", 2, "--eval-points", "gib", "fewer"),
    C("option-unknown", f"normals {{ckpt}} --colour red {N}", 2, "no such option", "--help"),
    C("option-missing-mesh", "evaluate {ckpt} -o {out}/e.json", 2, "missing option", "--mesh"),
    # ---- output paths
    C("out-missing-folder", "normals {ckpt} --points {points} -o {out}/nowhere/n.h5 --quiet", 1,
      "does not exist", "create it first"),
    C("out-markup-in-path", "normals {ckpt} --points {points} -o {out}/[/red]/n.h5 --quiet", 1, "[/red]",
      "create it first"),
    C("out-readonly-evaluate", "evaluate {ckpt} --mesh {mesh} -o {out}/ro/e.json " + " ".join(EVAL), 1,
      "not writable", "another location", readonly=True),
    C("out-readonly-finetune", "finetune {ckpt} -o {out}/ro/t.ckpt " + " ".join(FAST_TUNE), 1, "not writable",
      readonly=True),
    C("out-exists-curvature", "curvature {ckpt} --points {points} -o {out}/c.ply --quiet", 2, "exists", "--force",
      existing=("c.ply",)),
    C("out-exists-report-beside", "normals {ckpt} --points {points} -o {out}/n.h5 --quiet", 2, "exists",
      "--force", existing=("n.report.json",)),
    C("out-exists-markdown", "evaluate {ckpt} --mesh {mesh} -o {out}/e.json " + " ".join(EVAL), 2, "e.md",
      "--force", existing=("e.md",)),
    C("out-exists-plot", "sweep-sigma {ckpt} --mesh {mesh} -o {out}/s.json --quiet", 2, "s.png", "--force",
      existing=("s.png",)),
    C("out-default-name-exists", "normals {ckpt} --points {points} --quiet", 2, "ball-normals.h5", "--force",
      existing=("ball-normals.h5",)),
    # ---- devices
    C("device-cuda-curvature", f"curvature {{ckpt}} --device cuda {N}", 2, "cuda", "--device cpu",
      marks=(NO_CUDA,)),
    C("device-cuda0-evaluate", "evaluate {ckpt} --mesh {mesh} --device cuda:0 -o {out}/e.json " + " ".join(EVAL),
      2, "cuda", "--device cpu", marks=(NO_CUDA,)),
    C("device-cuda-finetune", "finetune {ckpt} --device cuda -o {out}/t.ckpt " + " ".join(FAST_TUNE), 2, "cuda",
      "--device cpu", marks=(NO_CUDA,)),
    C("device-cuda-sweep", "sweep-sigma {ckpt} --mesh {mesh} --device cuda -o {out}/s.json", 2, "cuda",
      "--device cpu", marks=(NO_CUDA,)),
    C("device-unknown", f"normals {{ckpt}} --device tpu {N}", 2, "not a valid device", "cpu, cuda"),
]


@pytest.mark.parametrize("case", CASES)
def test_bad_input(case: Case, inputs, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HNF_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "out"
    out.mkdir()
    monkeypatch.chdir(out)
    for name in case.existing:
        (out / name).write_bytes(b"an earlier result that must survive")
    if case.readonly:
        (out / "ro").mkdir()
        (out / "ro").chmod(0o555)
        if os.geteuid() == 0:  # root writes anywhere: make the permission check see the folder as read-only
            real_access = os.access
            monkeypatch.setattr("hnf_cli.io.atomic.os.access",
                                lambda p, mode: False if str(p).endswith("/ro") else real_access(p, mode))
    before = listing(out)
    argv = [a.format(out=out, **{k: str(v) for k, v in inputs.items()}) for a in case.argv]
    code, _, err = run_cli(argv, capsys)
    assert_one_line_error(code, err, case.code, *case.needles)
    assert listing(out) == before, "a file was left behind (or an existing one changed)"
    if case.id == "ckpt-pickled-code":
        assert not (inputs["in"] / "PWNED").exists(), "unpickling ran code"
    if case.readonly:
        (out / "ro").chmod(0o755)


def test_matrix_is_large_enough():
    assert len(CASES) >= 30


def test_query_at_the_exact_normals_singularity_succeeds(tmp_path, capsys, inputs):
    """A field trained on an analytic sphere, queried at the sphere's centre (where the exact
    normal is undefined) and elsewhere: the run succeeds and says how many points had no
    exact normal (it used to fail with 'ground-truth normals hold NaN')."""
    ckpt = load_checkpoint(inputs["ckpt"])
    analytic = tmp_path / "analytic.ckpt"
    save_checkpoint(Checkpoint(field=ckpt.field, center=[0.0, 0.0, 0.0], scale=1.0,
                               source={"kind": "analytic", "shape": "sphere", "params": {"radius": 0.5}}), analytic)
    pts = tmp_path / "q.npy"
    np.save(pts, np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.3, 0.4]]))
    for command in ("normals", "curvature"):
        code, _, err = run_cli([command, analytic, "--points", pts, "-o", tmp_path / f"{command}.h5", "--k", "32",
                                "--json", "--quiet"], capsys)
        assert code == 0, err
        report = load_report(tmp_path / f"{command}.report.json")
        assert report["accuracy"]["points_without_exact_normal"] == 1
        assert report["accuracy"]["normals"]["n"] == 2


def load_report(path):
    import json

    return json.loads(path.read_text())


def _disk_full(*args, **kwargs):
    import errno

    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("command,patch", [
    (["normals", "{ckpt}", "--points", "{points}", "-o", "{out}/n.npy", "--quiet"], "hnf_cli.io.outputs.np.save"),
    (["train", "--shape", "sphere", "-o", "{out}/t.ckpt", *FAST_TRAIN], "hnf_cli.fields.checkpoint.os.fsync"),
], ids=["normals-npy", "train-checkpoint"])
def test_disk_full_while_writing(inputs, tmp_path, capsys, monkeypatch, command, patch):
    """The disk fills up in the middle of the final write: one line naming the output and the
    fix (it used to be an 'internal error ... report it'), exit 1, the temporary file removed."""
    out = tmp_path / "out"
    out.mkdir()
    monkeypatch.setattr(patch, _disk_full)
    argv = [a.format(out=out, **{k: str(v) for k, v in inputs.items()}) for a in command]
    code, _, err = run_cli(argv, capsys)
    assert_one_line_error(code, err, 1, "cannot write output", "no space left", "free space")
    assert listing(out) == {}
