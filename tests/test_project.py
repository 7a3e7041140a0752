"""Developer habits kept true: one version, a LICENSE, `make help` covering every target."""

from __future__ import annotations

import re
import shutil
import subprocess
from importlib.metadata import version
from pathlib import Path

import pytest

import hnf_cli

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parents[1]


def test_version_is_single_sourced():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"], "the version lives in hnf_cli/__init__.py only"
    assert "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "hnf_cli.__version__"}
    assert version("hnf-cli") == hnf_cli.__version__  # the installed metadata agrees


def test_license_file_matches_pyproject():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["license"] == {"text": "MIT"}
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_help_lists_every_phony_target():
    makefile = (ROOT / "Makefile").read_text()
    phony = set()
    for line in re.findall(r"^\.PHONY:(.*)$", makefile, flags=re.M):
        phony.update(line.split())
    out = subprocess.run(["make", "-s", "help"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    listed = {line.split()[0] for line in out.splitlines() if line.startswith("  ") and not line.startswith("   ")}
    assert phony <= listed, f"targets without a `## name:` comment: {sorted(phony - listed)}"


def test_ci_runs_the_readme_commands():
    """The README's set-up and test commands are what CI runs, with lint and the docs build."""
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.lstrip().startswith("#")]
    assert ci[-4:] == ["make setup", "make lint", "make docs", "make test"]
    readme = (ROOT / "README.md").read_text()
    for command in ("make setup", "make demo", "make test"):
        assert f"\n{command} " in readme, f"the README's quick start lost `{command}`"
