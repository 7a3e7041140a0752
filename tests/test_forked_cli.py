"""The crafted-file suites' child runner (tests/forked_cli.py) keeps what a fresh child process gives:
its own address-space limit, working folder, environment, streams and exit code, and a kill on timeout."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.forked_cli import run_hnf

LIMIT = 4 * 2**30


def allocate_gib(args: list[str]) -> int:
    import numpy as np

    block = np.ones(int(float(args[0]) * 2**30) // 8)
    return int(block[-1]) - 1  # 0: it fitted


def report(args: list[str]) -> int:
    print(f"cwd={Path.cwd().name} env={os.environ.get('FORKED_CLI_PROBE')} pid={os.getpid()}")
    print("to stderr", file=sys.stderr)
    return int(args[0])


def sleep(args: list[str]) -> int:
    time.sleep(float(args[0]))
    return 0


def run(entry: str, args: list[str], tmp_path: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    return run_hnf(args, tmp_path, {"FORKED_CLI_PROBE": "yes"}, LIMIT, timeout, entry=f"tests.test_forked_cli:{entry}")


def test_the_address_space_limit_applies(tmp_path):
    assert run("allocate_gib", ["0.5"], tmp_path).returncode == 0
    over = run("allocate_gib", ["6"], tmp_path)  # more than the whole limit
    assert over.returncode == 1 and "MemoryError" in over.stderr


def test_folder_environment_streams_and_exit_code_are_the_childs(tmp_path):
    result = run("report", ["7"], tmp_path)
    assert result.returncode == 7
    assert f"cwd={tmp_path.name} env=yes" in result.stdout and f"pid={os.getpid()}" not in result.stdout
    assert result.stderr == "to stderr\n"
    assert "FORKED_CLI_PROBE" not in os.environ and Path.cwd() != tmp_path


def test_a_child_past_its_timeout_is_killed(tmp_path):
    start = time.monotonic()
    with pytest.raises(subprocess.TimeoutExpired):
        run("sleep", ["60"], tmp_path, timeout=1)
    assert time.monotonic() - start < 30


def test_hnf_itself_runs(tmp_path):
    result = run_hnf(["normals", str(tmp_path / "missing.ckpt"), "--n", "8"], tmp_path, {}, LIMIT, 60)
    assert result.returncode == 1 and result.stderr.startswith("error: ") and "Traceback" not in result.stderr
