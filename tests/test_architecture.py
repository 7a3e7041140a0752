"""docs/architecture.md's tree names every module of hnf_cli, no module exceeds 600 lines, the CLI loads lazily."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 600


def _tree_modules() -> set[str]:
    text = (ROOT / "docs" / "architecture.md").read_text()
    tree = text.split("## Tree", 1)[1].split("```")[1]
    folders: list[str] = []
    modules = set()
    for line in tree.splitlines():
        match = re.match(r"^( *)(\S+)", line)
        if not match:
            continue
        depth, name = len(match.group(1)) // 2, match.group(2)
        folders = folders[:depth]
        if name.endswith("/"):
            folders.append(name.rstrip("/"))
        elif name.endswith(".py"):
            modules.add("/".join([*folders, name]))
    return modules


def test_the_tree_matches_the_package():
    actual = {str(p.relative_to(ROOT)) for p in (ROOT / "hnf_cli").rglob("*.py")}
    assert _tree_modules() == actual


def test_no_module_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in (ROOT / "hnf_cli").rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def test_the_command_line_imports_no_torch():
    """`hnf --help` stays fast: the app, its options and the method registry import neither torch nor numpy."""
    import subprocess
    import sys

    code = "import sys, hnf_cli.cli; print(sorted(m for m in ('torch', 'numpy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
