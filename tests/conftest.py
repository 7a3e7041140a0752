"""Shared fixtures: small fields and a path to ../shared/meshes (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hnf_cli.fields.config import FieldConfig

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def small_config(arch: str, dim: int = 3) -> FieldConfig:
    """A tiny field of each architecture (fast tests, same code paths)."""
    if arch == "ngp":
        return FieldConfig.preset("ngp", dim=dim, levels=6, log2_table_size=12, min_res=4, max_res=64, hidden=32)
    if arch == "dense":
        return FieldConfig.preset("dense", dim=dim, levels=3, min_res=4, max_res=16, hidden=32)
    return FieldConfig.preset("triplane", dim=dim, features=8, max_res=32, hidden=32)


def compile_test_config(dim: int = 3) -> FieldConfig:
    """A hash-grid field for the tests that run ``torch.compile``: two levels (the coarse one
    dense, the fine one hashed) give the same graphs in kind at about half the compilation
    time of :func:`small_config`'s six (measured cold, 2-core CPU: 27.5 s against 46.0 s for
    the gradient graph), which the suite pays on every fresh CI machine."""
    return FieldConfig.preset("ngp", dim=dim, levels=2, log2_table_size=10, min_res=4, max_res=64, hidden=32)


@pytest.fixture
def shared_meshes() -> Path:
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"shared meshes not found at {SHARED_MESHES} (tests with real meshes need ../shared)")
    return SHARED_MESHES


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    """Run ``hnf`` in-process; return (exit code, stdout, stderr)."""
    from hnf_cli.cli import main

    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, expected_code: int, *needles: str) -> None:
    """A clean failure: the exit code, one `error:` line naming the problem, no traceback."""
    assert code == expected_code, (code, err)
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    for needle in needles:
        assert needle.lower() in lines[0].lower(), (needle, lines[0])
