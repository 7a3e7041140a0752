"""Faster no-grad evaluation of a field through ``torch.compile`` (opt-in: ``--compile``).

The sampling operators (polynomial fit, GAD, FD, SFD) spend almost all their time
evaluating the field without gradients, so compiling that forward pass is the largest
single speed lever on a CPU. Measured on the bunny NGP field, one thread, 2^16 points:
eager 0.29 s, compiled 0.07 s (4.1x), after a one-off compilation of about 20 s
(a few seconds once inductor's on-disk cache is warm: kept under the hnf cache root,
:func:`graph_cache_dir`, so a second run skips most of it). ``dynamic=True`` compiles one
graph for every batch size, so the operators' last, shorter chunk costs nothing extra.

Autodiff normals and GAD ask :meth:`CompiledField.no_grad_value_and_gradient` first: the
field's spatial gradient in closed form (:meth:`HybridField.value_and_gradient`), compiled.
Anything else that needs gradients runs the plain module: the wrapper only takes the
compiled path when autograd is off, or neither the points nor the weights require
gradients. ``training=True`` (``hnf train --compile``, ``hnf finetune --compile``) also
compiles forward passes that build a graph for one plain backward: a training step at 2^14
points measured 0.084 s compiled vs 0.225 s eager (one thread), and
:meth:`CompiledField.value_and_gradient`, so that the losses on the gradient (eikonal,
gradient matching: :func:`hnf_cli.training.losses.values_and_gradient`) train through a
compiled first-order backward. torch.compile cannot differentiate twice: a double-backward
loss must call the plain module.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["CompiledField", "compile_field", "compiler_available", "graph_cache_dir"]


def graph_cache_dir() -> Path:
    """Where inductor keeps compiled graphs: ``$TORCHINDUCTOR_CACHE_DIR`` when set, else
    ``inductor`` under the hnf cache root (:func:`hnf_cli.io.cache.cache_root`)."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    from hnf_cli.io.cache import cache_root

    given = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    # inductor writes its own default (a temporary folder) into the variable once it has looked
    if given and os.path.abspath(given) != os.path.abspath(default_cache_dir()):
        return Path(given).expanduser()
    return cache_root() / "inductor"


def _use_graph_cache() -> None:
    """Point inductor's on-disk caches (FX graph cache, generated kernels) at
    :func:`graph_cache_dir`, so a second run loads the graphs instead of compiling them again
    (inductor reads the variable whenever it looks for its cache)."""
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(graph_cache_dir())
    import torch._inductor.config

    torch._inductor.config.fx_graph_cache = True


@functools.cache
def compiler_available() -> bool:
    """Whether a C++ compiler that inductor can use (``$CXX``, else ``c++``/``g++``/``clang++``)
    builds a trivial program here: the condition of the automatic ``--compile``. Checked once
    per process (about 0.1-0.5 s)."""
    candidates = [os.environ["CXX"]] if os.environ.get("CXX") else ["c++", "g++", "clang++"]
    for name in candidates:
        path = shutil.which(name)
        if path is None:
            continue
        with tempfile.TemporaryDirectory() as folder:
            try:
                done = subprocess.run([path, "-x", "c++", "-", "-o", str(Path(folder) / "probe")],
                                      input="int main() { return 0; }\n", capture_output=True, text=True,
                                      timeout=60, check=False)
            except (OSError, subprocess.SubprocessError):
                continue
            if done.returncode == 0:
                return True
    return False


class CompiledField(nn.Module):
    """A field whose gradient-free forward passes go through ``torch.compile``.

    Parameters
    ----------
    field
        The field (e.g. :class:`~hnf_cli.fields.field.HybridField`); kept as ``.field``,
        its weights are shared, not copied.
    training
        Also compile passes that need gradients (for a plain backward only).

    Notes
    -----
    If compilation fails (no C++ compiler, an unsupported device), the wrapper warns
    once and evaluates the plain module from then on; results are the same either way
    (checked equal to float32 rounding in the tests).
    """

    def __init__(self, field: nn.Module, training: bool = False, graphs: tuple[str, ...] = ("forward", "gradient"),
                 plans: dict[str, Any] | None = None, device: Any = "cpu"):
        super().__init__()
        self.field = field
        self.training_graphs = training
        self.graphs = frozenset(graphs)
        """The graphs compiled (:data:`~hnf_cli.fields.compile_policy.GRAPHS`); the others run eager."""
        self.plans = plans or {}
        """Why each graph is compiled or not (:func:`~hnf_cli.fields.compile_policy.plan_graphs`)."""
        self.compile_seconds: dict[str, float] = {}
        """Per compiled graph, its first call's seconds (the compilation, nearly all of it)."""
        self.device = device
        self._compiled: Any = None
        self._compiled_gradient: Any = None
        self.fallback_reason: str | None = None

    def _first_call(self, graph: str, call: Any, *args: Any) -> Any:
        """``call(*args)``, timed and recorded as the graph's compilation when it is its first."""
        if graph in self.compile_seconds:
            return call(*args)
        started = time.perf_counter()
        out = call(*args)
        self.compile_seconds[graph] = time.perf_counter() - started
        from hnf_cli.fields.compile_policy import graph_key, record_compiled

        recorded = f"training-{graph}" if self.training_graphs else graph  # training graphs differ
        record_compiled(graph_key(self.field, recorded, self.device), self.compile_seconds[graph])
        return out

    @property
    def config(self) -> Any:
        return self.field.config

    def _needs_graph(self, points: torch.Tensor) -> bool:
        if self.training_graphs or not torch.is_grad_enabled():
            return False
        return points.requires_grad or any(p.requires_grad for p in self.field.parameters())

    def no_grad_value_and_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Values and spatial gradients through the compiled closed form
        (:meth:`HybridField.value_and_gradient`), or None where there is none (another
        module, a failed compilation): the autodiff operators then use autograd.

        Measured on the default ngp field, 2^14 points, two threads: 50.9 ms against 107.7 ms
        for eager autograd (2.1x); equal to it to float32 rounding.
        """
        if self.fallback_reason is not None or not hasattr(self.field, "value_and_gradient") or len(points) < 2 \
                or "gradient" not in self.graphs:
            return None
        if self._compiled_gradient is None:
            _use_graph_cache()
            self._compiled_gradient = torch.compile(self.field.value_and_gradient, dynamic=True)
        try:
            with torch.no_grad():
                return self._first_call("gradient", self._compiled_gradient, points.detach().clone())
        except Exception as exc:  # noqa: BLE001 - any compiler failure: fall back to autograd, same results
            self._give_up(exc)
            return None

    def value_and_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The field's values and spatial gradients (:meth:`HybridField.value_and_gradient`),
        compiled where :meth:`forward` would be (no graph needed, or ``training=True``: a loss on
        the gradient then trains through a compiled first-order backward). A module without a
        closed form gets autograd's gradient (``create_graph=True``), a failed compilation the
        plain module's closed form."""
        closed_form = getattr(self.field, "value_and_gradient", None)
        if closed_form is None:
            x = points.detach().requires_grad_(True)
            with torch.enable_grad():
                values = self.field(x)
                (grad,) = torch.autograd.grad(values.sum(), x, create_graph=True)
            return values, grad
        if self.fallback_reason is not None or self._needs_graph(points) or len(points) < 2 \
                or "gradient" not in self.graphs:
            return closed_form(points)
        if self._compiled_gradient is None:
            _use_graph_cache()
            self._compiled_gradient = torch.compile(closed_form, dynamic=True)
        try:
            return self._first_call("gradient", self._compiled_gradient, points.detach().clone())
        except Exception as exc:  # noqa: BLE001 - any compiler failure: fall back, same results
            self._give_up(exc)
            return closed_form(points)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if self.fallback_reason is not None or self._needs_graph(points) or len(points) < 2 \
                or "forward" not in self.graphs:
            return self.field(points)
        if self._compiled is None:
            _use_graph_cache()
            self._compiled = torch.compile(self.field, dynamic=True)
        if points._is_view():
            # dynamo guards on a view's base size: a chunk sliced from a larger tensor after a
            # whole tensor (or the reverse) recompiled the graph, doubling the one-off cost
            points = points.clone()
        try:
            return self._first_call("forward", self._compiled, points)
        except Exception as exc:  # noqa: BLE001 - any compiler failure: fall back, same results
            self._give_up(exc)
            return self.field(points)

    def compile_report(self) -> dict[str, Any]:
        """Per graph: compiled or not, why, and (compiled) the seconds its compilation took."""
        out = {}
        for graph, plan in self.plans.items():
            entry = plan.report() if hasattr(plan, "report") else dict(plan)
            entry["compiled"] = graph in self.graphs and self.fallback_reason is None
            if graph in self.compile_seconds:
                entry["compile_seconds_measured"] = round(self.compile_seconds[graph], 2)
            out[graph] = entry
        if self.fallback_reason is not None:
            out["fallback"] = self.fallback_reason
        return out

    def _give_up(self, exc: Exception) -> None:
        """Record why compilation failed and warn once; the plain module serves from then on."""
        self.fallback_reason = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        warnings.warn(f"torch.compile failed ({self.fallback_reason}); evaluating the field without it",
                      RuntimeWarning, stacklevel=3)


def compile_field(field: nn.Module, training: bool = False, graphs: tuple[str, ...] = ("forward", "gradient"),
                  plans: dict[str, Any] | None = None, device: Any = "cpu") -> CompiledField:
    """Wrap ``field`` so that its no-grad evaluations are compiled (see the module doc).

    Parameters
    ----------
    field
        Any torch module mapping ``(N, m)`` points to values.
    training
        Also compile forward passes that build an autograd graph (plain backward only).

    Returns
    -------
    CompiledField
        Same call signature and results; an already wrapped field is returned as is.
    """
    if isinstance(field, CompiledField):
        return field
    return CompiledField(field, training, graphs=graphs, plans=plans, device=device)
