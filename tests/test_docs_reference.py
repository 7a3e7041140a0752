"""The generated pages: the CLI reference covers every option of every command, with the
default `--help` shows, and the changelog lists the git history (docs/hooks/*.py)."""

from __future__ import annotations

import importlib.util
import re
import shutil
from pathlib import Path
from typing import Annotated

import pytest
import typer
from typer.main import get_command

from hnf_cli.cli.app import app

ROOT = Path(__file__).resolve().parents[1]


def hook(name: str):
    spec = importlib.util.spec_from_file_location(f"docs_hook_{name}", ROOT / "docs" / "hooks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


CLI = hook("cli_reference")
PAGE = CLI.reference_markdown()
COMMANDS = get_command(app).commands


def section(name: str) -> str:
    start = PAGE.index(f"## `hnf {name}`")
    end = PAGE.find("\n## `hnf ", start + 1)
    return PAGE[start:] if end < 0 else PAGE[start:end]


def test_every_command_has_a_section():
    assert set(re.findall(r"^## `hnf ([\w-]+)`", PAGE, flags=re.M)) == set(COMMANDS)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_option_is_listed_with_its_default(name: str):
    command = COMMANDS[name]
    text = section(name)
    rows = [re.split(r"(?<!\\)\|", line) for line in text.splitlines() if line.startswith("| `")]
    ctx = typer.Context(command, info_name=f"hnf {name}")
    for param in command.params:
        if param.hidden:
            continue
        names = [*param.opts, *param.secondary_opts] if param.param_type_name == "option" else [param.name]
        row = next((r for r in rows if all(n in r[1] for n in names)), None)
        assert row is not None, f"hnf {name}: {names} missing from the CLI reference"
        shown = re.search(r"\[default: ([^\]]*)\]", param.get_help_record(ctx)[1] or "")
        if shown:
            assert f"`{shown.group(1)}`" == row[2].strip(), f"hnf {name} {names}: default differs"
        first_words = " ".join((param.help or "").split()[:4]).replace("|", "\\|")
        assert first_words in row[3], f"hnf {name} {names}: help text missing"


def test_a_new_option_appears_with_its_default():
    """The page is built from the app: an option of a command appears in its section."""
    toy = typer.Typer()

    @toy.command()
    def probe(brand_new: Annotated[int, typer.Option("--brand-new-option", help="Added for the test.")] = 3,
              other: Annotated[bool, typer.Option("--other", help="A flag.")] = False) -> None:
        """A toy command."""

    text = CLI.command_markdown("probe", get_command(toy))
    assert "| `--brand-new-option <int>` | `3` | Added for the test. |" in text
    assert "| `--other` | off | A flag. |" in text


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs the git history")
def test_the_changelog_lists_the_history():
    changelog = hook("changelog")
    history = changelog.commits(ROOT)
    assert history, "git log gave nothing"
    page = changelog.changelog_markdown(history)
    date, short, _ = history[-1]  # the first commit
    assert f"## {date}" in page and f"(`{short}`)" in page
    assert page.count("\n- ") == len(history)


def test_the_changelog_without_history():
    assert "no git history" in hook("changelog").changelog_markdown([])
