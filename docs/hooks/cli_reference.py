"""mkdocs hook: the CLI reference page (``cli-reference.md``), generated from the Typer app at build time.

Every command of ``hnf``, its usage, its help text, and a table of each argument and option with
its type, default and help, as ``hnf COMMAND --help`` has them; nothing is written by hand, so the
page cannot drift from the code. ``tests/test_docs_cli_reference.py`` checks that it covers every
option of every command.
"""

from __future__ import annotations

import inspect
import re
from typing import Any

PAGE = "cli-reference.md"


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


# what `--help` appends to an option's help: "[default: X]", "[required]", ...
BRACKETS = re.compile(r"\s*\[(default: [^\]]*|required|env var: [^\]]*)\]")


def parameter_row(param: Any, ctx: Any) -> str:
    """One table row from what ``--help`` prints for ``param``: names and type, default, help."""
    names, help_text = param.get_help_record(ctx) or (param.name, "")
    extras = dict(item.split(": ", 1) if ": " in item else (item, "")
                  for item in BRACKETS.findall(help_text))
    help_text = BRACKETS.sub("", help_text)
    if "default" in extras:
        default = f"`{extras['default']}`"
    elif "required" in extras or (param.param_type_name == "argument" and param.required):
        default = "required"
    elif getattr(param, "is_flag", False) and not getattr(param, "secondary_opts", None):
        default = "off"
    else:
        default = "—"  # none, or what the help text says
    return f"| `{_cell(names)}` | {default} | {_cell(help_text)} |"


def command_markdown(name: str, command: Any) -> str:
    """One command's section: heading, usage, help text and the table of its parameters."""
    import typer

    ctx = typer.Context(command, info_name=f"hnf {name}")
    usage = " ".join(command.collect_usage_pieces(ctx))
    lines = [f"## `hnf {name}`", "", "```text", f"hnf {name} {usage}", "```", "",
             inspect.cleandoc(command.help or "").replace("\b\n", ""), "",
             "| argument / option | default | help |", "|---|---|---|"]
    lines += [parameter_row(param, ctx) for param in command.params if not getattr(param, "hidden", False)]
    return "\n".join(lines) + "\n"


def reference_markdown() -> str:
    """The whole page: every command of the ``hnf`` app in the order ``hnf --help`` lists them."""
    from typer.main import get_command

    from hnf_cli.cli.app import app

    root = get_command(app)
    parts = ["# CLI reference", "",
             "Generated from the code when the site is built (`docs/hooks/cli_reference.py`): every command, "
             "argument and option with its default and help text, as `hnf COMMAND --help` prints them. "
             "Lengths (`--sigma`, `--h`) are in the field's normalised [-1, 1]^3 frame; points in the mesh's "
             "frame ([File formats and frames](formats-and-frames.md)). Every command also takes `-h` / `--help`.",
             ""]
    parts += [command_markdown(name, command) for name, command in root.commands.items()]
    return "\n".join(parts)


def on_files(files: Any, config: Any) -> Any:
    from mkdocs.structure.files import File

    files.append(File.generated(config, PAGE, content=reference_markdown()))
    return files
