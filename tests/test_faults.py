"""Faults: SIGINT / SIGTERM in the middle of a job or of its final write, and concurrent runs.

Each job runs in its own process: a fork of a server process that has already imported
torch and hnf (multiprocessing's forkserver), so a child starts in milliseconds instead
of the seconds a fresh interpreter needs. The child runs the real CLI entry point
(``hnf_cli.cli.main``) and pauses at a chosen moment (tests/fault_driver.py): inside the
job's first progress update, or just before its finished temporary output is renamed
onto the output. The test waits for that moment, sends the signal from outside, and
checks the exit code (130 for SIGINT, 143 for SIGTERM), the one-line message, that no
partial or temporary file is left, and that an earlier output (given with --force) is
byte-identical. One test also interrupts a plain ``python -m hnf_cli`` process, started
afresh and not paused, once its progress bar is moving.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.conftest import run_cli
from tests.reliability_support import listing, temp_files, tiny_field

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the forkserver imports tests.fault_driver by this path
    sys.path.insert(0, str(ROOT))

from tests import fault_driver  # noqa: E402

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals, fork and pseudo-terminals")

PRELOAD = ["torch", "torch.optim", "torch._dynamo", "numpy", "h5py", "trimesh", "scipy.spatial",
           "point_cloud_utils", "hnf_cli.cli", "hnf_cli.jobs.common", "hnf_cli.point_queries",
           "hnf_cli.fields.checkpoint", "hnf_cli.training.train",
           "hnf_cli.training.finetune", "hnf_cli.training.data", "hnf_cli.training.losses", "hnf_cli.operators",
           "hnf_cli.evaluation.evaluate", "hnf_cli.evaluation.ground_truth", "tests.fault_driver"]
"""Imported once by the forkserver (a missing one is skipped), not by every child: torch._dynamo
alone, pulled in by the first Adam step, costs seconds."""
EXIT = {signal.SIGINT: (130, "interrupted"), signal.SIGTERM: (143, "terminated")}


@pytest.fixture(scope="module")
def ctx():
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)
    return context


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_field(tmp_path_factory)


class Child:
    """One ``hnf`` run in a forked process, paused at ``mode``'s moment (see fault_driver)."""

    def __init__(self, ctx, work: Path, name: str, mode: str, argv: list, env: dict | None = None):
        self.marker = work / f"{name}.marker"
        self.stdout, self.stderr = work / f"{name}.out", work / f"{name}.err"
        env = {"HNF_CACHE_DIR": str(work / "cache"), **(env or {})}
        self.proc = ctx.Process(target=fault_driver.run, args=(mode, str(self.marker), [str(a) for a in argv],
                                                                str(self.stdout), str(self.stderr), env))
        self.proc.start()

    def wait_for_pause(self, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while not self.marker.exists():
            assert self.proc.is_alive(), f"the job ended before its pause point: {self.err()}"
            assert time.monotonic() < deadline, "the job never reached its pause point"
            time.sleep(0.01)

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def join(self, timeout: float = 120) -> int:
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.kill()
            pytest.fail("the job did not end after the signal")
        return self.proc.exitcode

    def err(self) -> str:
        return self.stderr.read_text() if self.stderr.exists() else ""


def _stable(folder: Path) -> dict[str, bytes]:
    """The folder's files, without the resume state that train/finetune keep on purpose."""
    return {k: v for k, v in listing(folder).items() if not k.endswith(".resume")}


def _jobs(tiny, out: Path) -> dict[str, tuple[list, tuple[str, ...]]]:
    """Per command: a job that reports progress several times, and the outputs it writes."""
    return {
        "train": (["train", "--shape", "sphere", "-o", out / "field.ckpt", "--steps", "40", "--batch", "256",
                   "--pool-size", "4096", "--log2-table-size", "10"], ("field.ckpt",)),
        "finetune": (["finetune", tiny.checkpoint, "-o", out / "tuned.ckpt", "--steps", "20", "--pool-size", "512",
                      "--batch", "128", "--k", "16", "--mesh", tiny.mesh, "--eval-points", "128"], ("tuned.ckpt",)),
        "normals": (["normals", tiny.checkpoint, "--points", tiny.points, "-o", out / "n.h5", "--chunk", "8",
                     "--k", "32"], ("n.h5", "n.report.json")),
        "evaluate": (["evaluate", tiny.checkpoint, "--mesh", tiny.mesh, "-o", out / "e.json", "--eval-points",
                      "256", "--k", "16", "--methods", "ad,polyfit", "--curvature-methods", "", "--no-surface",
                      "--chunk", "32"], ("e.json", "e.md")),
    }


def _assert_clean_exit(child: Child, sig: int) -> None:
    code, word = EXIT[sig]
    assert child.join() == code, child.err()
    lines = [line for line in child.err().splitlines() if line.strip()]
    assert "Traceback" not in child.err()
    assert len(lines) == 1 and lines[0].startswith("error:") and word in lines[0], child.err()
    assert "no partial output" in lines[0]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("command", ["train", "finetune", "normals", "evaluate"])
def test_signal_mid_run_leaves_previous_output_intact(ctx, tiny, tmp_path, command, sig):
    out = tmp_path / "out"
    out.mkdir()
    argv, outputs = _jobs(tiny, out)[command]
    for name in outputs:  # the results of an earlier run, overwritten only on success (--force)
        (out / name).write_bytes(f"earlier {name}".encode())
    before = _stable(out)
    child = Child(ctx, tmp_path, "job", "progress", [*argv, "--force", "--quiet"])
    child.wait_for_pause()
    child.signal(sig)
    _assert_clean_exit(child, sig)
    assert _stable(out) == before and not temp_files(out)


@pytest.mark.parametrize("command,sig", [("normals", signal.SIGTERM), ("train", signal.SIGINT)],
                         ids=["normals-SIGTERM", "train-SIGINT"])
def test_signal_during_the_final_write(ctx, tiny, tmp_path, command, sig):
    """Interrupted with the finished temporary file on disk, just before the rename: the
    temporary file goes, the earlier output stays."""
    out = tmp_path / "out"
    out.mkdir()
    argv, outputs = _jobs(tiny, out)[command]
    (out / outputs[0]).write_bytes(b"earlier result")
    before = _stable(out)
    child = Child(ctx, tmp_path, "job", "commit", [*argv, "--force", "--quiet"], env={"HNF_TEST_TARGET": outputs[0]})
    child.wait_for_pause()
    assert [name for name in temp_files(out) if name.startswith(f".{outputs[0]}.tmp-")], "no temporary output"
    child.signal(sig)
    _assert_clean_exit(child, sig)
    assert _stable(out) == before and not temp_files(out)


def test_sigterm_to_a_fresh_console_process(tiny, tmp_path):
    """`python -m hnf_cli train`, not paused: SIGTERM once its progress bar moves (stderr on a
    pseudo-terminal, so the bar is drawn live). Exit 143, no checkpoint, no temporary file."""
    import pty

    out = tmp_path / "field.ckpt"
    master, slave = pty.openpty()
    env = dict(os.environ, COLUMNS="120", TERM="xterm")
    proc = subprocess.Popen([sys.executable, "-m", "hnf_cli", "train", "--shape", "sphere", "-o", str(out),
                             "--steps", "100000", "--batch", "256", "--pool-size", "4096", "--log2-table-size", "10"],
                            stdout=subprocess.DEVNULL, stderr=slave, stdin=subprocess.DEVNULL, env=env, cwd=ROOT)
    os.close(slave)
    seen = b""
    deadline = time.monotonic() + 120
    try:
        while b"training" not in seen or b"/100000" not in seen.split(b"training")[-1]:
            assert proc.poll() is None and time.monotonic() < deadline, seen.decode(errors="replace")
            seen += _read_available(master)
        time.sleep(0.3)  # well inside the 100000 steps
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
        seen += _read_available(master, until_eof=True)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    text = seen.decode(errors="replace")
    assert code == 143, text
    assert "Traceback" not in text and "terminated" in text and "error:" in text
    assert not out.exists() and not temp_files(tmp_path)


def _read_available(fd: int, until_eof: bool = False) -> bytes:
    import select

    data = b""
    while select.select([fd], [], [], 0.05 if not until_eof else 0.5)[0]:
        try:
            chunk = os.read(fd, 65536)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        data += chunk
    return data


def _datasets(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path) as f:
        return {k: f[k][()] for k in f}


def test_concurrent_runs_into_one_folder(ctx, tiny, tmp_path, capsys):
    """`normals` and `curvature` write into one folder at the same moment (both temporary
    files complete on disk before either is renamed): both succeed, each output matches a
    run made alone, and no temporary file is left."""
    out = tmp_path / "out"
    out.mkdir()
    jobs = {"a": ["normals", tiny.checkpoint, "--points", tiny.points, "--k", "32", "--seed", "1", "-o"],
            "b": ["curvature", tiny.checkpoint, "--points", tiny.points, "--k", "32", "--seed", "2", "-o"]}
    markers = ":".join(str(tmp_path / f"{name}.marker") for name in jobs)
    children = {name: Child(ctx, tmp_path, name, "barrier", [*argv, out / f"{name}.h5", "--quiet"],
                            env={"HNF_TEST_BARRIER": markers, "HNF_TEST_TARGET": f"{name}.h5"})
                for name, argv in jobs.items()}
    for child in children.values():
        assert child.join() == 0, child.err()
    alone = tmp_path / "alone"
    alone.mkdir()
    for name, argv in jobs.items():
        code, _, err = run_cli([*argv, alone / f"{name}.h5", "--quiet"], capsys)
        assert code == 0, err
        got, want = _datasets(out / f"{name}.h5"), _datasets(alone / f"{name}.h5")
        assert set(got) == set(want)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key])
    assert not temp_files(out)
    assert sorted(listing(out)) == ["a.h5", "a.report.json", "b.h5", "b.report.json"]


def test_concurrent_runs_on_one_output_without_force(ctx, tiny, tmp_path, capsys):
    """Two runs, one output name, no --force, both finishing at the same moment: exactly one
    wins; the other exits 2 ("exists") instead of silently replacing the first one's file."""
    out = tmp_path / "out"
    out.mkdir()
    markers = ":".join(str(tmp_path / f"{seed}.marker") for seed in (1, 2))
    children = {seed: Child(ctx, tmp_path, str(seed), "barrier",
                            ["normals", tiny.checkpoint, "--points", tiny.points, "--k", "32", "--seed", seed,
                             "-o", out / "same.h5", "--quiet"],
                            env={"HNF_TEST_BARRIER": markers, "HNF_TEST_TARGET": "same.h5"})
                for seed in (1, 2)}
    codes = {seed: child.join() for seed, child in children.items()}
    assert sorted(codes.values()) == [0, 2], {s: c.err() for s, c in children.items()}
    loser = next(s for s, code in codes.items() if code == 2)
    winner = next(s for s, code in codes.items() if code == 0)
    assert "exists" in children[loser].err() and "--force" in children[loser].err()
    code, _, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--k", "32", "--seed", winner, "-o",
                            tmp_path / "winner.h5", "--quiet"], capsys)
    assert code == 0, err
    np.testing.assert_array_equal(_datasets(out / "same.h5")["normals"], _datasets(tmp_path / "winner.h5")["normals"])
    assert not temp_files(out)
