"""mkdocs hook: the module map of ``architecture.md``, generated from the package at build time.

Every module under ``hnf_cli/``, package by package, with the first sentence of its docstring;
nothing is listed by hand, so the map cannot miss a module or describe one that is gone.
``tests/test_architecture.py`` checks that every module has a docstring to show.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Any

PAGE = "architecture.md"
MARKER = "<!-- module-map -->"
PACKAGE = Path(__file__).resolve().parents[2] / "hnf_cli"

# reStructuredText roles and literals -> Markdown code spans
ROLE = re.compile(r":(?:mod|func|class|meth|attr|data|exc):`~?\.?([^`]+)`")
LITERAL = re.compile(r"``([^`]+)``")
# the end of the first sentence: a full stop followed by a space, or the end of the paragraph
SENTENCE_END = re.compile(r"\.(?:\s|$)")


def summary(path: Path) -> str:
    """The first sentence of ``path``'s module docstring as Markdown, or "" when it has none."""
    docstring = ast.get_docstring(ast.parse(path.read_text())) or ""
    paragraph = " ".join(docstring.strip().split("\n\n", 1)[0].split())
    end = SENTENCE_END.search(paragraph)
    sentence = paragraph[: end.start()] if end else paragraph
    return LITERAL.sub(r"`\1`", ROLE.sub(r"`\1`", sentence)).replace("|", "\\|")


def modules(package: Path = PACKAGE) -> dict[str, list[Path]]:
    """The package's modules grouped by folder (relative to the package's parent), in sorted order."""
    groups: dict[str, list[Path]] = {}
    for path in sorted(package.rglob("*.py")):
        groups.setdefault(str(path.parent.relative_to(package.parent)), []).append(path)
    return groups


def module_map_markdown(package: Path = PACKAGE) -> str:
    """One table per folder of ``package``: each module and the first sentence of its docstring."""
    parts = []
    for folder, paths in modules(package).items():
        parts += [f"**`{folder}/`**", "", "| module | what it is |", "|---|---|"]
        parts += [f"| `{path.name}` | {summary(path)} |" for path in paths]
        parts.append("")
    return "\n".join(parts)


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    if page.file.src_uri == PAGE:
        return markdown.replace(MARKER, module_map_markdown())
    return markdown
