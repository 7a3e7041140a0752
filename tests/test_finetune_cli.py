"""`hnf finetune` and the training baselines from the command line."""

from __future__ import annotations

import json

import pytest

from hnf_cli.fields.checkpoint import load_checkpoint
from tests.conftest import assert_one_line_error, run_cli

FAST_TRAIN = ["--steps", "40", "--batch", "1024", "--pool-size", "8192", "--log2-table-size", "14", "--quiet"]
FAST_TUNE = ["--steps", "3", "--pool-size", "1024", "--batch", "256", "--k", "16", "--quiet"]


@pytest.fixture(scope="module")
def parent(tmp_path_factory):
    from hnf_cli.cli import main

    path = tmp_path_factory.mktemp("ft") / "sphere.ckpt"
    assert main(["train", "--shape", "sphere", "-o", str(path), *FAST_TRAIN]) == 0
    return path


def test_finetune_writes_child_checkpoint(tmp_path, capsys, parent):
    out = tmp_path / "tuned.ckpt"
    plot = tmp_path / "curve.png"
    code, stdout, err = run_cli(["finetune", parent, "-o", out, "--sigmas", "0.01,0.02", *FAST_TUNE, "--json",
                                 "--plot", plot], capsys)
    assert code == 0, err
    report = json.loads(stdout)
    assert report["criterion"] == "polyfit-agreement" and len(report["members"]) == 2
    # the accuracy-vs-time curve: M at step 0, then every eval_every steps up to the last
    assert [c[1] for c in report["members"][0]["curve"]] == [0, 1, 2, 3]
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and report["plot"] == str(plot)
    assert not (tmp_path / "tuned.ckpt.resume").exists()
    child = load_checkpoint(out)
    assert child.parent["sha256"] == load_checkpoint(parent).sha256
    assert child.training["kind"] == "finetune" and child.training["config"]["steps"] == 3
    assert child.training["value"] in (0.01, 0.02)
    assert child.center == load_checkpoint(parent).center
    config = child.training["config"]  # the defaults that hold the surface are recorded
    assert config["surface_weight"] == 100.0 and config["warmup"] == 100 and config["weight_average"] == 0.99
    assert config["jitter"] == 2e-3


def test_finetune_paper_loss_and_grid_only_options(tmp_path, capsys, parent):
    out = tmp_path / "paper.ckpt"
    code, stdout, err = run_cli(["finetune", parent, "-o", out, *FAST_TUNE, "--lambda", "1", "--surface-weight", "0",
                                 "--warmup", "0", "--weight-average", "0", "--jitter", "0", "--freeze-mlp",
                                 "--no-compile", "--json"],
                                capsys)
    assert code == 0, err
    config = load_checkpoint(out).training["config"]
    assert (config["lam"], config["surface_weight"], config["warmup"], config["weight_average"], config["jitter"],
            config["freeze_mlp"]) == (1.0, 0.0, 0, 0.0, 0.0, True)


@pytest.mark.parametrize("args,needle", [
    (["--sigma", "0"], "sigma"),
    (["--sigma", "0.01", "--sigmas", "0.01,0.02"], "not both"),
    (["--sigmas", "a,b"], "--sigmas"),
    (["--target", "magic"], "target"),
    (["--steps", "0"], "steps"),
    (["--lr", "-1"], "lr"),
    (["--lr-final", "0"], "--lr-final"),
    (["--fresh-consistency", "-1"], "--fresh-consistency"),
    (["--save-every", "-1"], "--save-every"),
    (["--surface-weight", "-1"], "--surface-weight"),
    (["--warmup", "-5"], "--warmup"),
    (["--weight-average", "1"], "--weight-average"),
    (["--jitter", "-1e-3"], "--jitter"),
    (["--jitter", "0.5"], "--jitter"),
])
def test_finetune_bad_options(tmp_path, capsys, parent, args, needle):
    out = tmp_path / "t.ckpt"
    code, _, err = run_cli(["finetune", parent, "-o", out, *FAST_TUNE, *args], capsys)
    assert_one_line_error(code, err, 2, needle)
    assert not out.exists()


def test_finetune_refuses_existing_output_and_bad_parent(tmp_path, capsys, parent):
    out = tmp_path / "t.ckpt"
    out.write_bytes(b"keep")
    code, _, err = run_cli(["finetune", parent, "-o", out, *FAST_TUNE], capsys)
    assert_one_line_error(code, err, 2, "--force")
    assert out.read_bytes() == b"keep"
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    code, _, err = run_cli(["finetune", bad, "-o", tmp_path / "x.ckpt", *FAST_TUNE], capsys)
    assert_one_line_error(code, err, 1, "bad.ckpt")


@pytest.mark.parametrize("extra", [["--eikonal", "1e-3"], ["--fd-eikonal", "1e-3", "--fd-h", "0.01"],
                                   ["--reg-from-step", "20"]])
def test_train_baselines(tmp_path, capsys, extra):
    out = tmp_path / "b.ckpt"
    code, stdout, err = run_cli(["train", "--shape", "sphere", "-o", out, *FAST_TRAIN, *extra, "--json"], capsys)
    assert code == 0, err
    assert len(json.loads(stdout)["losses_used"]) >= 2
