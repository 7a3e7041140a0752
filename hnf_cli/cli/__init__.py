"""The ``hnf`` command line: one module per command (or command group), each of which parses
its options, calls one job of :mod:`hnf_cli.jobs` and prints its report.

- :mod:`~hnf_cli.cli.app`: the Typer app, error mapping and signal handling, :func:`main`
- :mod:`~hnf_cli.cli.options`: option types shared by the commands; :mod:`~hnf_cli.cli.support`:
  error reporting, progress bars, reports on the console
- :mod:`~hnf_cli.cli.train`, :mod:`~hnf_cli.cli.query` (normals, curvature),
  :mod:`~hnf_cli.cli.finetune`, :mod:`~hnf_cli.cli.evaluate` (evaluate, sweep-sigma),
  :mod:`~hnf_cli.cli.render`
"""

from hnf_cli.cli.app import app, main

__all__ = ["app", "main"]
