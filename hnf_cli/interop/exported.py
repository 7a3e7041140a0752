"""Framework-neutral fields: ``torch.export`` programs (``.pt2``), TorchScript files and a
Python callable named by ``--field module:function``.

Each maps (N, m) float points to (N,) or (N, 1) values in its own coordinates; hnf wraps it
in :class:`ExternalField`, checks the output's shape and finiteness on probe batches of two
sizes (a program exported with a static batch size is refused with the fix) and serves it to
every operator
that needs only values (polyfit, FD, SFD) or autograd (AD, GAD). Such a field has no grid
hnf can fine-tune or convert.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from hnf_cli.errors import HnfError, HnfUsageError, exception_reason

PROBE_SIZES = (5, 7)


@dataclass(frozen=True)
class ExternalConfig:
    """What hnf knows of an external field: its input dimension and that it is external."""

    dim: int = 3
    out_dim: int = 1
    arch: str = "external"
    layout: str = "external"


class ExternalField(nn.Module):
    """A field hnf did not build: ``function(points) -> values``, (N, m) -> (N,)."""

    def __init__(self, function: Callable[[torch.Tensor], torch.Tensor], dim: int = 3):
        super().__init__()
        self.inner = function  # a module registers (so .to(device) moves it); a callable is kept as is
        self.config = ExternalConfig(dim=dim)

    def train(self, mode: bool = True) -> ExternalField:
        """Only this wrapper's flag: an exported program refuses ``train()`` / ``eval()``, and
        the source decides its own mode."""
        self.training = mode
        return self

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        try:
            out = self.inner(points.to(torch.float32))
        except (HnfError, MemoryError, KeyboardInterrupt):
            raise
        except Exception as exc:  # the program failed on this batch (the probe's passed): one line, not a traceback
            reason = exception_reason(exc)
            raise HnfError(f"the field failed on a batch of {len(points)} points ({type(exc).__name__}: {reason}); "
                           "it answered hnf's probe, so it fails only on some batches") from None
        if isinstance(out, (tuple, list)):
            out = out[0]
        return out.reshape(len(points)) if out.dim() == 2 else out


def check_output(field: ExternalField, what: str, fix: str) -> ExternalField:
    """Evaluate ``field`` on probe batches in [0, 1]^m (inside the domain of fields on [0, 1]^m
    and on [-1, 1]^m alike); refuse a wrong output shape, non-float or non-finite values."""
    for n in PROBE_SIZES:
        points = torch.rand(n, field.config.dim, generator=torch.Generator().manual_seed(n))
        try:
            with torch.no_grad():
                raw = field.inner(points)
        except Exception as exc:  # the user's program failed: one line, with the likely cause
            reason = exception_reason(exc)
            raise HnfError(f"{what} failed on a batch of {n} points of shape ({n}, {field.config.dim}) ({reason}); "
                           f"{fix}") from None
        if isinstance(raw, (tuple, list)) and raw:
            raw = raw[0]
        if not isinstance(raw, torch.Tensor) or not raw.is_floating_point():
            raise HnfError(f"{what} returned {type(raw).__name__}, not a float tensor; it must map (N, 3) points "
                           "to (N,) or (N, 1) values")
        if tuple(raw.shape) not in ((n,), (n, 1)):
            raise HnfError(f"{what} maps ({n}, {field.config.dim}) points to shape {tuple(raw.shape)}; hnf needs "
                           f"({n},) or ({n}, 1) signed distances (export only the SDF output)")
        bad = int((~torch.isfinite(raw)).sum())
        if bad:
            raise HnfError(f"{what} returned NaN or infinite values at {bad} of {n} probe points in [0, 1]^"
                           f"{field.config.dim}; hnf needs finite signed distances (is the field trained, and its "
                           "output the SDF?)")
    return field


def read_exported_program(path: Path, budget_bytes: int, trust_code: bool = False) -> ExternalField:
    """A ``torch.export`` program (``torch.export.save``), read without running code from the
    file unless ``trust_code`` (:mod:`hnf_cli.interop.pt2_archive`)."""
    from hnf_cli.interop.pt2_archive import read_pt2_program

    module = read_pt2_program(path, budget_bytes, trust_code=trust_code)
    return check_output(ExternalField(module), f"torch.export program {path}",
                        "export it with a dynamic batch dimension: torch.export.export(field, (x,), "
                        "dynamic_shapes={'x': {0: torch.export.Dim('n')}})")


def read_torchscript(path: Path, budget_bytes: int, trust_code: bool = False) -> ExternalField:
    """A TorchScript file (``torch.jit.save``), audited unless ``trust_code``
    (:mod:`hnf_cli.interop.torchscript_archive`)."""
    from hnf_cli.interop.torchscript_archive import read_torchscript_module

    module = read_torchscript_module(path, budget_bytes, trust_code=trust_code)
    module.eval()
    return check_output(ExternalField(module), f"TorchScript field {path}",
                        "script or trace a module taking (N, 3) points")


def read_python_field(spec: str) -> ExternalField:
    """``module:function``: imports ``module`` (the current folder first on the path) and
    calls ``function()``, which returns a module or callable mapping (N, 3) -> (N,).
    This runs the user's own code."""
    module_name, _, function_name = spec.partition(":")
    if not module_name or not function_name:
        raise HnfUsageError(f"--field must be MODULE:FUNCTION (e.g. my_fields:make_sdf), got {spec!r}")
    added = "" not in sys.path and "." not in sys.path
    if added:
        sys.path.insert(0, "")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise HnfUsageError(f"--field {spec}: cannot import {module_name} ({exc}); run hnf from the folder that "
                            "holds it or put it on PYTHONPATH") from None
    finally:
        if added:
            sys.path.remove("")
    factory = getattr(module, function_name, None)
    if not callable(factory):
        raise HnfUsageError(f"--field {spec}: {module_name} has no function {function_name}")
    made: Any = factory()
    if not callable(made):
        raise HnfError(f"--field {spec}: {function_name}() returned {type(made).__name__}, not a module or callable")
    if isinstance(made, nn.Module):
        made.eval()
    return check_output(ExternalField(made), f"--field {spec}", "return a callable taking (N, 3) points")
