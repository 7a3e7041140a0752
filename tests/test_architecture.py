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


def _imported_modules(path: Path) -> set[str]:
    """Every hnf_cli module a file imports, at the top or inside functions."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {m for m in found if m.startswith("hnf_cli")}


# (package, packages it must not import): the layering docs/architecture.md states
LAYERS = [("fields", ("hnf_cli.interop", "hnf_cli.jobs", "hnf_cli.cli")),
          ("operators", ("hnf_cli.fields", "hnf_cli.interop", "hnf_cli.evaluation", "hnf_cli.jobs", "hnf_cli.cli")),
          ("geometry", ("hnf_cli.fields", "hnf_cli.interop", "hnf_cli.jobs", "hnf_cli.cli"))]


def test_dependencies_point_one_way():
    broken = []
    for package, forbidden in LAYERS:
        for path in sorted((ROOT / "hnf_cli" / package).rglob("*.py")):
            for module in _imported_modules(path):
                if module.startswith(forbidden):
                    broken.append(f"{path.relative_to(ROOT)} imports {module}")
    assert broken == []


def test_top_level_modules_have_names_of_their_own():
    """A module at the top of hnf_cli (errors, methods, point_queries) shares its name with no module
    of a subpackage: two modules named ``query`` (the library's and the command's job) were confused."""
    top = {p.name for p in (ROOT / "hnf_cli").glob("*.py")} - {"__init__.py", "__main__.py"}
    nested = {p.name for p in (ROOT / "hnf_cli").rglob("*/*.py")}
    assert top & nested == set()
