"""The jobs behind the ``hnf`` commands, callable from Python: each checks its arguments, does
the work, writes its files and returns a report object (a dataclass).

- :func:`train_field` (``hnf train``) -> :class:`~hnf_cli.jobs.train.TrainReport`
- :func:`query_normals`, :func:`query_curvature` (``hnf normals``, ``hnf curvature``)
  -> :class:`~hnf_cli.jobs.query.QueryReport`
- :func:`finetune_field` (``hnf finetune``) -> :class:`~hnf_cli.jobs.finetune.FinetuneReport`
- :func:`evaluate_checkpoint` (``hnf evaluate``) -> :class:`~hnf_cli.jobs.evaluate.EvaluationReport`
- :func:`sweep_sigma` (``hnf sweep-sigma``) -> :class:`~hnf_cli.jobs.evaluate.SweepReport`
- :func:`render_field` (``hnf render``) -> :class:`~hnf_cli.jobs.render.RenderReport`
- :func:`mesh_checkpoint` (``hnf mesh``) -> :class:`~hnf_cli.jobs.mesh.MeshReport`
- :func:`import_field`, :func:`export_field` (``hnf import``, ``hnf export``)
  -> :class:`~hnf_cli.jobs.interop.ImportReport`, :class:`~hnf_cli.jobs.interop.ExportReport`

Errors are :class:`~hnf_cli.errors.HnfError` subclasses (:class:`ValueError` for bad
arguments, :class:`FileNotFoundError` for missing inputs). Progress goes to a
:class:`~hnf_cli.jobs.common.Reporter` (default: none).
"""

from __future__ import annotations

from typing import Any

_WHERE = {
    "train_field": "train", "TrainReport": "train",
    "query_normals": "query", "query_curvature": "query", "QueryReport": "query",
    "finetune_field": "finetune", "FinetuneReport": "finetune",
    "evaluate_checkpoint": "evaluate", "EvaluationReport": "evaluate", "sweep_sigma": "evaluate",
    "SweepReport": "evaluate",
    "render_field": "render", "RenderReport": "render",
    "mesh_checkpoint": "mesh", "MeshReport": "mesh", "MeshOptions": "mesh",
    "import_field": "interop", "ImportReport": "interop", "export_field": "interop", "ExportReport": "interop",
    "Reporter": "common",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    # lazy, so that `hnf --help` does not import torch
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"hnf_cli.jobs.{_WHERE[name]}"), name)
    raise AttributeError(name)
