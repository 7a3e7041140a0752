"""The ``hnf`` Typer app: its commands, ``--version``, and :func:`main`, which maps usage errors,
interrupts and SIGTERM to one ``error:`` line and an exit code (2, 130, 143)."""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from hnf_cli import __version__
from hnf_cli.cli import evaluate, finetune, interop, mesh, query, render, scale, train
from hnf_cli.cli.support import (
    INTERRUPTED_MESSAGE,
    TERMINATED_MESSAGE,
    Terminated,
    fail,
    sigterm_as_exception,
)

app = typer.Typer(
    name="hnf",
    help="Accurate derivatives (normals, curvature) for hybrid neural fields.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"hnf {__version__}")
        raise typer.Exit()


@app.callback()
def main_options(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """Accurate derivatives (normals, curvature) for hybrid neural fields."""


app.command("train")(train.train)
app.command("normals")(query.normals)
app.command("curvature")(query.curvature)
app.command("finetune")(finetune.finetune)
app.command("evaluate")(evaluate.evaluate)
app.command("sweep-sigma")(evaluate.sweep_sigma)
app.command("render")(render.render)
app.command("mesh")(mesh.mesh)
app.command("import")(interop.import_)
app.command("export")(interop.export)
app.command("merge")(scale.merge)
app.command("batch")(scale.batch)

# Typer's usage errors: click's ClickException, found through a public class so that the CLI needs
# neither typer's private vendored click (typer >= 0.24) nor click itself (older typer)
ClickException = next(cls for cls in typer.BadParameter.__mro__ if cls.__name__ == "ClickException")


def main(argv: list[str] | None = None) -> int:
    """Console entry point: Typer usage errors become one line and exit code 2."""
    from typer.main import get_command

    from hnf_cli.io.allocator import keep_freed_memory

    keep_freed_memory()  # chunked jobs reuse their freed blocks instead of faulting in new pages
    command = get_command(app)
    try:
        with sigterm_as_exception():  # SIGTERM cleans up like Ctrl-C (exit 143), not a hard kill
            result = command.main(args=argv if argv is not None else sys.argv[1:], prog_name="hnf",
                                  standalone_mode=False)
    except ClickException as exc:
        hint = f" (see `{exc.ctx.command_path} --help`)" if getattr(exc, "ctx", None) is not None else ""
        fail(f"{exc.format_message()}{hint}", exc.exit_code)
    except typer.Abort as exc:  # click turns an interrupt outside a command (while parsing) into Abort
        terminated = isinstance(exc.__cause__, Terminated)
        fail(TERMINATED_MESSAGE if terminated else INTERRUPTED_MESSAGE, 143 if terminated else 130)
    except Terminated:
        fail(TERMINATED_MESSAGE, 143)
    except KeyboardInterrupt:
        fail(INTERRUPTED_MESSAGE, 130)
    return result if isinstance(result, int) else 0
