"""docs/architecture.md's generated module map names every module of hnf_cli (each has a docstring),
no module exceeds 600 lines, the CLI loads lazily."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 600


def _module_map():
    spec = importlib.util.spec_from_file_location("docs_hook_module_tree", ROOT / "docs" / "hooks" / "module_tree.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


MODULE_MAP = _module_map()


def test_every_module_says_what_it_is():
    """architecture.md's module map shows each module's first docstring sentence: none may lack one."""
    missing = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "hnf_cli").rglob("*.py"))
               if not MODULE_MAP.summary(p)]
    assert missing == []


def test_the_module_map_lists_every_module():
    page = MODULE_MAP.module_map_markdown()
    listed = set(re.findall(r"^\*\*`([^`]+)/`\*\*$", page, re.M))
    actual_folders = {str(p.parent.relative_to(ROOT)) for p in (ROOT / "hnf_cli").rglob("*.py")}
    assert listed == actual_folders
    rows = re.findall(r"^\| `([^`]+\.py)` \|", page, re.M)
    assert len(rows) == len(list((ROOT / "hnf_cli").rglob("*.py")))
    assert MODULE_MAP.MARKER in (ROOT / "docs" / "architecture.md").read_text()


def test_the_summary_is_the_first_sentence(tmp_path):
    module = tmp_path / "m.py"
    module.write_text('"""Points on a level set, by :func:`project` (``x`` | y). More text.\n\nDetails."""\n')
    assert MODULE_MAP.summary(module) == "Points on a level set, by `project` (`x` \\| y)"
    (tmp_path / "bare.py").write_text("x = 1\n")
    assert MODULE_MAP.summary(tmp_path / "bare.py") == ""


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
