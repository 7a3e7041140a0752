"""When ``torch.compile`` pays for itself, graph by graph (the automatic ``--compile``).

A job asks for a field's graphs with the work each will do: ``forward`` (gradient-free
evaluations: the polynomial fit, FD, SFD, sphere tracing, marching cubes) and ``gradient``
(the closed-form spatial gradient of AD and GAD), in field evaluations. A graph is compiled
when the time it saves, ``evaluations x eager seconds per evaluation x (1 - 1 / speed-up)``
(:data:`OPERATOR_COST`, :data:`COMPILED_SPEEDUP`), exceeds the compilation ahead by :data:`MARGIN`:

- the eager cost per evaluation is measured on the field itself (three timed batches of
  :data:`PROBE_POINTS`, a few tenths of a second), so a larger field or fewer threads weigh in;
  a job of no more evaluations than the probe itself stays eager without it;
- the compilation ahead is :data:`COLD_COMPILE_SECONDS` for a graph this machine has not
  compiled yet and :data:`WARM_COMPILE_SECONDS` once it has: hnf records the graphs it
  compiled (field class, config, device, torch and hnf versions) in a registry beside
  inductor's own cache (:func:`hnf_cli.fields.compiled.graph_cache_dir`), whose entries
  disappear with it.

The constants were measured on this project's 2-core CPU with the default bunny field
(``make bench-first-run``, docs/benchmarks.md): a cold compilation takes 40-110 s a graph
there and saves only 16-40 % of an operator's time, so on a fresh machine only long jobs
compile (``hnf evaluate``'s polynomial fits); a warm one takes a few seconds.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

__all__ = ["COLD_COMPILE_SECONDS", "COMPILED_SPEEDUP", "GRAPHS", "MARGIN", "OPERATOR_COST", "PROBE_STEPS",
           "WARM_COMPILE_SECONDS", "GraphPlan", "graph_key", "plan_graphs", "plan_training", "record_compiled",
           "registry_path"]

GRAPHS: tuple[str, ...] = ("forward", "gradient")
COLD_COMPILE_SECONDS: dict[str, float] = {"forward": 42.0, "gradient": 63.0, "training": 107.0}
"""Compilation of a graph with an empty cache: the default ngp bunny field, default threads, idle
2-core CPU, forced in fresh processes (``make bench-first-run``'s graph costs, 2026-12-20:
41.9, 62.6 and 107.5 s)."""
WARM_COMPILE_SECONDS: dict[str, float] = {"forward": 6.2, "gradient": 7.5, "training": 36.0}
"""The same graphs loaded from inductor's disk cache (same run: 6.2, 7.5 and 36.0 s)."""
COMPILED_SPEEDUP: dict[str, float] = {"forward": 1.7, "gradient": 1.19, "training": 1.57}
"""Eager over compiled time of the operators' work, per graph (``hnf evaluate`` on the bunny
field, warm cache against ``--no-compile``, 2 threads, ``make bench-first-run`` 2026-12-20:
polyfit 1.71x, polyfit curvature 1.75x, SFD_256 1.52x on ``forward``; GAD 1.19x on
``gradient``), and per fine-tuning step for ``training`` (``make bench-gradients``, one
thread, 2026-12-17: 7.18 / 4.58). Far below the field's own 3.7x (2^14 points, forward alone):
the fit's sampling and least squares are not compiled."""
OPERATOR_COST: dict[str, float] = {"forward": 0.55, "gradient": 0.88}
"""The operators' eager seconds per field evaluation over the probe's (same runs: ``forward``
486 s measured against 902 s probed for ``hnf evaluate``, 49 s against 87 s for ``hnf mesh``
256^3; ``gradient`` 217 s against 247 s): the operators evaluate larger batches than the probe."""
MARGIN = 1.25
"""The saving must exceed the compilation by this factor (the estimates are rough)."""
PROBE_POINTS = 2**14
"""Points of a timed eager batch: as large as the operators' chunks, whose per-evaluation cost is
lower than a small batch's (bunny field, 2 threads: about 3 us at 2^14, 7 us at 2^12)."""
PROBE_STEPS = 5
"""Eager fine-tuning steps timed before :func:`plan_training` decides (the first is a warm-up)."""


@dataclass(frozen=True)
class GraphPlan:
    """Whether one graph is compiled, and why (for the report)."""

    graph: str
    evaluations: int
    """Field evaluations of the work (fine-tuning steps for the ``training`` graph)."""
    compile: bool
    reason: str
    cache: str = "-"
    """``warm`` (hnf compiled this graph here before) or ``cold``."""
    eager_seconds: float = 0.0
    """The expected eager time of the work."""
    compile_seconds: float = 0.0
    """The expected compilation."""

    def report(self) -> dict[str, Any]:
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def registry_path() -> Path:
    from hnf_cli.fields.compiled import graph_cache_dir

    return graph_cache_dir() / "hnf-compiled-graphs.json"


def graph_key(field: Any, graph: str, device: Any) -> str:
    """The identity of a compiled graph: the field's class and config, the device, the versions."""
    from hnf_cli import __version__

    config = getattr(field, "config", None)
    described = config.to_dict() if hasattr(config, "to_dict") else repr(config)
    data = {"graph": graph, "class": type(field).__name__, "config": described, "device": str(device),
            "torch": torch.__version__, "hnf": __version__}
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:24]


def _registry() -> dict[str, Any]:
    try:
        return json.loads(registry_path().read_text())
    except (OSError, ValueError):
        return {}


def record_compiled(key: str, seconds: float) -> None:
    """Remember that the graph ``key`` was compiled here (its first call took ``seconds``)."""
    from hnf_cli.io.atomic import atomic_output

    registry = _registry()
    registry[key] = {"seconds": round(seconds, 2), "date": time.strftime("%Y-%m-%d %H:%M")}
    try:
        registry_path().parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(registry_path(), force=True) as tmp:
            tmp.write_text(json.dumps(registry, indent=1))
    except OSError:
        pass  # a read-only cache: the next run plans as for a cold one


def eager_seconds_per_evaluation(field: Any, graph: str, device: Any) -> float:
    """Eager seconds per evaluation of ``graph`` on this field (the best of three timed batches of
    :data:`PROBE_POINTS`; about 0.1-0.3 s in all)."""
    dim = getattr(getattr(field, "config", None), "dim", 3)
    points = torch.rand(PROBE_POINTS, dim, generator=torch.Generator().manual_seed(0)).to(device) * 1.8 - 0.9
    best = float("inf")
    for _ in range(3):
        started = time.perf_counter()
        if graph == "forward":
            with torch.no_grad():
                field(points)
        else:
            closed_form = getattr(field, "value_and_gradient", None)
            if closed_form is not None:
                with torch.no_grad():
                    closed_form(points)
            else:
                x = points.clone().requires_grad_(True)
                torch.autograd.grad(field(x).sum(), x)
        best = min(best, time.perf_counter() - started)
    return best / PROBE_POINTS


def plan_graphs(field: Any, work: dict[str, int], device: Any) -> dict[str, GraphPlan]:
    """Per graph of ``work`` (``{graph: evaluations}``), whether compiling it pays (module doc)."""
    from hnf_cli.fields.compiled import compiler_available

    plans = {}
    for graph, evaluations in work.items():
        if evaluations <= 0:
            plans[graph] = GraphPlan(graph, 0, False, "not used by this job")
            continue
        if evaluations <= 3 * PROBE_POINTS:
            # the job is no more work than timing it would be, and any compilation costs far more
            # (WARM_COMPILE_SECONDS): eager, without the probe or the compiler check
            plans[graph] = GraphPlan(graph, evaluations, False, "less work than timing it: eager")
            continue
        if not compiler_available():
            plans[graph] = GraphPlan(graph, evaluations, False, "no working C++ compiler")
            continue
        eager = evaluations * eager_seconds_per_evaluation(field, graph, device) * OPERATOR_COST[graph]
        plans[graph] = _weigh(graph, graph, field, evaluations, eager, device)
    return plans


def _weigh(graph: str, key_graph: str, field: Any, units: int, eager: float, device: Any) -> GraphPlan:
    """The plan for ``units`` of work that take ``eager`` seconds uncompiled (module doc)."""
    saving = eager * (1 - 1 / COMPILED_SPEEDUP[graph])
    warm = graph_key(field, key_graph, device) in _registry()
    cost = (WARM_COMPILE_SECONDS if warm else COLD_COMPILE_SECONDS)[graph]
    reason = (f"saves about {saving:.0f} s of {eager:.0f} s eager against a {cost:.0f} s "
              f"{'warm' if warm else 'cold'} compilation")
    return GraphPlan(graph, units, saving > MARGIN * cost, reason, "warm" if warm else "cold", eager, cost)


def plan_training(model: Any, step_seconds: float, remaining_steps: int, device: Any) -> GraphPlan:
    """Whether compiling the fine-tuning step pays for the ``remaining_steps`` of the job, each
    taking ``step_seconds`` eager (timed on the first :data:`PROBE_STEPS` steps)."""
    from hnf_cli.fields.compiled import compiler_available

    if remaining_steps <= 0:
        return GraphPlan("training", 0, False, "no steps left")
    if not compiler_available():
        return GraphPlan("training", remaining_steps, False, "no working C++ compiler")
    return _weigh("training", "training-gradient", model, remaining_steps, step_seconds * remaining_steps, device)
