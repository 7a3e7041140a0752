"""--resume: an interrupted train / finetune continues from its periodic state to the
same result as an uninterrupted run with the same seed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from hnf_cli.errors import HnfError
from hnf_cli.fields.checkpoint import load_checkpoint
from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.field import HybridField
from hnf_cli.geometry.sdf_samples import shape_pool
from hnf_cli.geometry.shapes import Sphere
from hnf_cli.training.finetune import FinetuneConfig, finetune
from hnf_cli.training.resume import load_resume_state, save_resume_state
from hnf_cli.training.train import TrainConfig, train_sdf
from tests.conftest import assert_one_line_error, run_cli

SPHERE = Sphere(0.5)


def _field(seed: int = 0) -> HybridField:
    torch.manual_seed(seed)
    return HybridField(FieldConfig.preset("ngp", levels=4, log2_table_size=10, min_res=4, max_res=32, hidden=16))


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


class Stop(KeyboardInterrupt):
    """Raised from a progress callback: an interrupt in the middle of the loop."""


def _interrupt_at(step_to_stop: int):
    def progress(*args):
        step = args[1] if len(args) == 4 else args[0]
        if step == step_to_stop:
            raise Stop
    return progress


def test_train_resume_reproduces_the_uninterrupted_run(tmp_path):
    pool = shape_pool(SPHERE, 4096, 256, seed=0)
    config = TrainConfig(steps=30, batch=256, pool_size=4096, holdout=256, reg_from_step=12, reg_k=8)
    full = _field()
    train_sdf(full, pool, config)

    state = tmp_path / "f.ckpt.resume"
    interrupted = _field()
    with pytest.raises(Stop):
        train_sdf(interrupted, pool, config, progress=_interrupt_at(17), state_path=state, save_every=5)
    assert load_resume_state(state, "train", {"config": _config_dict(config)})["step"] == 15
    resumed = _field()  # a fresh process: initial weights, then the state
    summary = train_sdf(resumed, pool, config, state_path=state, save_every=5)
    assert _same_weights(full, resumed)
    assert summary["regularisation"]["from_step"] == 12  # the frozen targets came back with the state


def _config_dict(config):
    from dataclasses import asdict

    return asdict(config)


def test_finetune_resume_mid_second_member(tmp_path):
    base = _field()
    train_sdf(base, shape_pool(SPHERE, 2**14, 256, seed=0), TrainConfig(steps=200, batch=1024, pool_size=2**14,
                                                                        holdout=256))
    base.eval()
    config = FinetuneConfig(sigmas=(5e-2, 3e-2), steps=12, pool_size=2**11, holdout=128, batch=256, k=16,
                            lr_final=2e-4)  # the decay's scheduler state must come back too
    full = finetune(base, config)

    state = tmp_path / "t.ckpt.resume"

    def stop_in_second(member, step, v, g):
        if member == 1 and step == 9:
            raise Stop

    with pytest.raises(Stop):
        finetune(base, config, progress=stop_in_second, state_path=state, save_every=4)
    resumed = finetune(base, config, state_path=state, save_every=4)
    assert _same_weights(full.field, resumed.field)
    assert [m.error for m in resumed.members] == [m.error for m in full.members]
    assert resumed.best_index == full.best_index


def test_resume_state_with_other_settings_is_refused(tmp_path):
    path = tmp_path / "x.resume"
    save_resume_state(path, "train", {"config": {"steps": 10}}, {"step": 3})
    with pytest.raises(HnfError, match="other settings"):
        load_resume_state(path, "train", {"config": {"steps": 11}})
    with pytest.raises(HnfError, match="another hnf version or job"):
        load_resume_state(path, "finetune", {"config": {"steps": 10}})
    path.write_bytes(b"not a torch file")
    with pytest.raises(HnfError, match="unreadable"):
        load_resume_state(path, "train", {})
    assert load_resume_state(tmp_path / "absent.resume", "train", {}) is None


TRAIN = ["train", "--shape", "sphere", "--steps", "150", "--log2-table-size", "8", "--pool-size", "4096",
         "--batch", "512", "--save-every", "10", "--quiet", "--json"]


def _hnf(*args: str) -> list[str]:
    return [sys.executable, "-c", "from hnf_cli.cli import main; main()", *args]


def test_cli_train_interrupted_then_resumed(tmp_path, capsys):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out = tmp_path / "b.ckpt"
    # SIG_DFL in the child: a test run started in a script's background inherits SIGINT ignored
    proc = subprocess.Popen(_hnf(*TRAIN, "-o", str(out)), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (tmp_path / "b.ckpt.resume").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=60)[1]
    if proc.returncode == 0:
        pytest.skip("the run finished before the interrupt arrived (machine too fast for this timing)")
    assert proc.returncode == 130, err
    assert not out.exists() and (tmp_path / "b.ckpt.resume").exists()

    code, _, err = run_cli([*TRAIN, "-o", tmp_path / "full.ckpt"], capsys)  # uninterrupted, in this process
    assert code == 0, err
    code, _, err = run_cli([*TRAIN, "-o", tmp_path / "none.ckpt", "--resume"], capsys)
    assert_one_line_error(code, err, 1, "no resume state", "without --resume")
    code, _, err = run_cli([*TRAIN, "-o", out, "--resume"], capsys)
    assert code == 0, err
    assert not (tmp_path / "b.ckpt.resume").exists()  # removed once the checkpoint is saved
    assert _same_weights(load_checkpoint(tmp_path / "full.ckpt").field, load_checkpoint(out).field)
