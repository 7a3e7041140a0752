"""mkdocs hook: the changelog page (``changelog.md``), generated from the git history at build time.

One section per day, newest first, each commit's subject line with its short hash, as
``git log`` has them; research history (how a default was chosen) is on the design-notes page.
Outside a git checkout the page says so instead.
"""

from __future__ import annotations

import subprocess
from collections import OrderedDict
from pathlib import Path
from typing import Any

PAGE = "changelog.md"
ROOT = Path(__file__).resolve().parents[2]


def commits(root: Path = ROOT) -> list[tuple[str, str, str]]:
    """``(date, short hash, subject)`` of every commit, newest first ([] outside a git checkout)."""
    try:
        out = subprocess.run(["git", "log", "--format=%ad%x09%h%x09%s", "--date=short"], cwd=root,
                             capture_output=True, text=True, check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [tuple(line.split("\t", 2)) for line in out.splitlines() if line.count("\t") >= 2]


def changelog_markdown(history: list[tuple[str, str, str]]) -> str:
    lines = ["# Changelog", "",
             "Generated from the git history when the site is built (`docs/hooks/changelog.py`): each day's "
             "commits, newest first. Why the defaults are what they are: [Design notes](design-notes.md).", ""]
    if not history:
        return "\n".join(lines + ["(This copy has no git history to list.)", ""])
    days: OrderedDict[str, list[str]] = OrderedDict()
    for date, short, subject in history:
        subject = subject.replace("<", "&lt;").replace("*", "\\*").replace("_", "\\_")
        days.setdefault(date, []).append(f"- {subject} (`{short}`)")
    for date, entries in days.items():
        lines += [f"## {date}", "", *entries, ""]
    return "\n".join(lines)


def on_files(files: Any, config: Any) -> Any:
    from mkdocs.structure.files import File

    files.append(File.generated(config, PAGE, content=changelog_markdown(commits())))
    return files
