"""The tutorials run: each page's ``sh`` and ``python`` blocks, in order, on small data made here.

Each tutorial page (``docs/tutorial-*.md``) gets a scratch folder holding what its reader
would bring (a mesh, a nerfstudio run folder); its blocks then run in that folder as written,
``python`` blocks in one namespace, ``sh`` blocks through ``bash -e`` with ``hnf`` standing
for this checkout's ``hnf`` (its ``main``, each command in a process of its own forked from a
server that imported torch once: tests/forked_cli.py, saving 4 s of imports a command).
To stay fast, options are appended to some commands (click keeps the last value of a repeated
option): a short training for ``hnf train``, fewer points for ``--n`` / ``--eval-points``,
the sweep's coarse level only, 32^3 for ``hnf mesh``, ``--no-compile`` (no compile-policy probe: seconds per command).
Every file a command names with ``-o`` must exist afterwards. Blocks marked
``<!-- skip-snippet: ... -->`` are skipped (tests/test_docs_snippets.py checks them).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.forked_cli import CLIENT, serving_hnf
from tests.test_docs_snippets import ROOT, Snippet, extract

TUTORIALS = sorted((ROOT / "docs").glob("tutorial-*.md"))
# appended to each hnf subcommand in the tests (the page's own values stay what a user runs)
SHORTER = {
    "train": "--steps 150 --batch 2048 --pool-size 16384 --log2-table-size 12 --quiet",
    "normals": "--no-compile --quiet",
    "curvature": "--no-compile --quiet",
    "evaluate": "--eval-points 256 --no-compile --quiet",
    "sweep-sigma": "--eval-points 256 --fine 0 --no-compile --quiet",
    "mesh": "--resolution 32 --no-compile --quiet",
    "import": "--quiet",
}
N_POINTS = 512  # --n N becomes --n 512


def hnf_function() -> str:
    """A bash function ``hnf`` that runs this checkout's CLI with the shorter settings."""
    cases = "\n".join(f"    {sub}) extra=({opts});;" for sub, opts in SHORTER.items())
    return f"""
hnf() {{
  local sub=$1; local extra=(); local args=()
  case "$sub" in
{cases}
  esac
  local previous=""
  for a in "$@"; do
    if [ "$previous" = "--n" ]; then args+=("{N_POINTS}"); else args+=("$a"); fi
    previous=$a
  done
  "{sys.executable}" -c "$HNF_CLIENT" "${{args[@]}}" "${{extra[@]}}"
}}
"""


def run_shell_block(code: str, folder: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "HNF_CACHE_DIR": str(folder / ".cache"),
           "HNF_CLIENT": CLIENT}
    with serving_hnf(folder) as server:
        run = subprocess.run(["bash", "-e", "-c", hnf_function() + code], cwd=folder, capture_output=True,
                             text=True, env={**env, **server}, timeout=900)
    assert run.returncode == 0, f"the block failed (exit {run.returncode}):\n{code}\n{run.stderr[-3000:]}"
    for output in re.findall(r"(?:^|\s)-o\s+(\S+)", code):
        assert (folder / output).exists(), f"`-o {output}` wrote nothing:\n{code}"


def run_python_block(block: Snippet, namespace: dict, folder: Path) -> None:
    """Run one block in the page's namespace (shared by its blocks), in ``folder``."""
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        exec(compile(block.code, block.where, "exec"), namespace)
    except Exception as exc:
        raise AssertionError(f"{block.where}: the Python block raises {type(exc).__name__}: {exc}") from exc
    finally:
        os.chdir(cwd)


def prepare_mesh(folder: Path) -> None:
    """``my-mesh.obj``: a closed capsule (the tutorial's own mesh)."""
    import trimesh

    trimesh.creation.capsule(height=0.8, radius=0.4, count=[24, 24]).export(folder / "my-mesh.obj")


def prepare_nerfstudio(folder: Path) -> None:
    """A nerfstudio run folder at the page's path, from nerfstudio's own SDFField briefly trained on a torus."""
    nerfstudio = pytest.importorskip("tests.test_nerfstudio", reason="needs nerfstudio (`make setup` installs it)")
    field, config = nerfstudio._trained(nerfstudio.HnfGridAsTcnn, steps=150)
    run = nerfstudio.write_run(folder, field, config)
    target = folder / "outputs" / "my-scene" / "neus-facto" / "2026-12-19_120000"
    target.parent.mkdir(parents=True, exist_ok=True)
    run.rename(target)


PREPARE = {"tutorial-mesh.md": prepare_mesh, "tutorial-nerfstudio.md": prepare_nerfstudio,
           "tutorial-pytorch.md": lambda folder: None}


def test_every_tutorial_is_run():
    assert {p.name for p in TUTORIALS} == set(PREPARE), "a tutorial page without its data here (PREPARE)"


@pytest.mark.parametrize("page", TUTORIALS, ids=[p.name for p in TUTORIALS])
def test_tutorial_runs(page: Path, tmp_path: Path):
    PREPARE[page.name](tmp_path)
    blocks = [s for s in extract(page) if not s.skip and s.lang in {"sh", "bash", "python", "py"}]
    assert any(s.lang in {"sh", "bash"} for s in blocks), f"{page.name} has no command to run"
    namespace: dict = {"__name__": "__tutorial__"}
    for block in blocks:
        if block.lang in {"python", "py"}:
            run_python_block(block, namespace, tmp_path)
        else:
            run_shell_block(block.code, tmp_path)


def test_the_harness_catches_a_failing_command(tmp_path: Path):
    with pytest.raises(AssertionError, match="the block failed"):
        run_shell_block("hnf normals no-such-field.ckpt --n 10 -o out.ply", tmp_path)
