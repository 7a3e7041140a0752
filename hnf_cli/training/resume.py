"""Periodic resume states of long jobs (``hnf train`` / ``hnf finetune --resume``).

A resume state is a plain-data ``torch.save`` file next to the output
(``OUTPUT.resume``): weights, optimiser and random-generator states, the step reached
and the loss history, plus the job's settings. It is written atomically every
``--save-every`` steps, loaded with ``weights_only=True`` (no pickled code runs) and
deleted when the job completes. A resumed job recomputes what its seed determines
(the sample pool, the targets) and continues from the saved step, so it ends with the
same result as an uninterrupted run.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfError
from hnf_cli.io.limits import check_regular_file, check_torch_archive, memory_budget_bytes

__all__ = ["RESUME_FORMAT", "RESUME_VERSION", "check_resumed_weights", "load_resume_state", "remove_resume_state",
           "resume_path", "save_resume_state"]

RESUME_FORMAT = "hnf-resume"
RESUME_VERSION = 1


def resume_path(output: str | Path) -> Path:
    """Where the resume state of the job writing ``output`` lives."""
    output = Path(output)
    return output.with_name(output.name + ".resume")


def save_resume_state(path: str | Path, job: str, settings: dict[str, Any], state: dict[str, Any]) -> None:
    """Write a resume state atomically (temporary file in the same folder, then rename).

    Parameters
    ----------
    path
        Destination (see :func:`resume_path`).
    job
        ``train`` or ``finetune``; a state is only resumed by the same job.
    settings
        Plain data that must match exactly when resuming (config, input file hashes).
    state
        Tensors, numbers, lists and dicts only (optimiser ``state_dict``,
        ``generator.get_state()``, ...).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    payload = {"format": RESUME_FORMAT, "version": RESUME_VERSION, "job": job, "settings": settings,
               "state": state}
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_resume_state(path: str | Path, job: str, settings: dict[str, Any]) -> dict[str, Any] | None:
    """The saved state of ``job`` at ``path``, or None when there is none.

    Raises
    ------
    HnfError
        The file is unreadable, of another format/version/job, or was saved with
        different settings (resuming it would not reproduce an uninterrupted run).
    """
    path = Path(path)
    if not path.exists():
        return None
    check_regular_file(path, "resume state")  # a FIFO or device left at that name is refused unopened
    check_torch_archive(path, memory_budget_bytes(), "resume state", "delete it to start over")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same message
        raise HnfError(f"resume state {path} is unreadable ({type(exc).__name__}); delete it to start over") from None
    if not isinstance(payload, dict) or payload.get("format") != RESUME_FORMAT:
        raise HnfError(f"{path} is not an hnf resume state; delete it to start over")
    if payload.get("version") != RESUME_VERSION or payload.get("job") != job:
        raise HnfError(f"resume state {path} is from another hnf version or job ({payload.get('job')}, "
                       f"v{payload.get('version')}); delete it to start over")
    saved = payload.get("settings")
    if saved != settings:
        differing = sorted(k for k in set(saved or {}) | set(settings) if (saved or {}).get(k) != settings.get(k))
        raise HnfError(f"resume state {path} was saved with other settings ({', '.join(differing)}); rerun with "
                       "the same options or delete it to start over")
    return payload["state"]


def check_resumed_weights(weights: Any, module: torch.nn.Module, path: str | Path) -> None:
    """Raise :class:`HnfError` unless ``weights`` has exactly ``module``'s names and shapes."""
    from hnf_cli.fields.checkpoint import weights_mismatch

    mismatch = weights_mismatch(weights, {name: value.shape for name, value in module.state_dict().items()})
    if mismatch:
        raise HnfError(f"resume state {path} holds weights that do not match the field being trained "
                       f"({mismatch}; corrupt or crafted); delete it to start over")


def remove_resume_state(path: str | Path) -> None:
    """Delete a resume state once its job has completed."""
    Path(path).unlink(missing_ok=True)
