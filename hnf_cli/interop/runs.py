"""Training-run folders hnf reads directly: one registry of layouts, asked in order.

A layout is a framework's run folder as its trainer writes it (nerfstudio / sdfstudio,
Neuralangelo, instant-nsr-pl, NeuS, ...). Each reader module registers one
:class:`RunLayout`: ``find`` recognises the folder, its config or one of its checkpoints
(cheaply, from names and small files only: nothing is unpickled), ``read`` builds the
field. :func:`~hnf_cli.interop.sources.load_source` asks :func:`find_layout` first; a folder
that no layout recognises gets :func:`unrecognised_folder`'s one line, which names every
layout hnf looked for.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hnf_cli.errors import HnfError

__all__ = ["LAYOUTS", "RunLayout", "find_layout", "layout_of", "names_a_file", "unrecognised_folder"]


@dataclass(frozen=True)
class RunLayout:
    """One framework's run-folder layout."""

    format: str
    """The ``source.format`` recorded in reports and imported checkpoints (``nerfstudio``, ...)."""
    looks_for: str
    """What hnf looks for in such a folder, for the message of an unrecognised one."""
    find: Callable[[Path], Any]
    """``path`` -> something truthy when ``path`` is this layout's folder, config or checkpoint."""
    read: Callable[..., Any]
    """``(path, options: SourceOptions, max_memory_mb) -> Checkpoint``."""


def _nerfstudio() -> RunLayout:
    from hnf_cli.interop import nerfstudio

    def read(path: Path, options: Any, max_memory_mb: float | None) -> Any:
        scene_frame = options.frame is not None or options.frame_from_mesh is not None
        return nerfstudio.read_nerfstudio_run(path, step=options.step, scene_frame=scene_frame,
                                              max_memory_mb=max_memory_mb)

    return RunLayout("nerfstudio", "nerfstudio / sdfstudio (config.yml + nerfstudio_models/step-*.ckpt)",
                     nerfstudio.find_run, read)


def _neus() -> RunLayout:
    from hnf_cli.interop import neus

    def read(path: Path, options: Any, max_memory_mb: float | None) -> Any:
        scene_frame = options.frame is not None or options.frame_from_mesh is not None
        return neus.read_neus_run(path, step=options.step, config=options.config, scene_frame=scene_frame,
                                  max_memory_mb=max_memory_mb)

    return RunLayout("neus", "NeuS (checkpoints/ckpt_*.pth + recording/config.conf)", neus.find_run, read)


def _neuralangelo() -> RunLayout:
    from hnf_cli.interop import neuralangelo

    def read(path: Path, options: Any, max_memory_mb: float | None) -> Any:
        scene_frame = options.frame is not None or options.frame_from_mesh is not None
        return neuralangelo.read_neuralangelo_run(path, step=options.step, scene_frame=scene_frame,
                                                  max_memory_mb=max_memory_mb)

    return RunLayout("neuralangelo", neuralangelo.LOOKS_FOR, neuralangelo.find_run, read)


def _instant_nsr() -> RunLayout:
    from hnf_cli.interop import instant_nsr

    def read(path: Path, options: Any, max_memory_mb: float | None) -> Any:
        scene_frame = options.frame is not None or options.frame_from_mesh is not None
        return instant_nsr.read_instant_nsr_run(path, step=options.step, scene_frame=scene_frame,
                                                max_memory_mb=max_memory_mb)

    return RunLayout("instant-nsr-pl", "instant-nsr-pl (config/parsed.yaml + ckpt/epoch=*-step=*.ckpt)",
                     instant_nsr.find_run, read)


LAYOUT_FACTORIES: list[Callable[[], RunLayout]] = [_neuralangelo, _instant_nsr, _nerfstudio, _neus]
"""Each reader module's layout, built on first use (so importing this module imports no reader).
A new reader appends its factory here."""

_LAYOUTS: list[RunLayout] = []


def layouts() -> list[RunLayout]:
    """Every registered layout, in the order they are asked."""
    if len(_LAYOUTS) != len(LAYOUT_FACTORIES):
        _LAYOUTS[:] = [factory() for factory in LAYOUT_FACTORIES]
    return list(_LAYOUTS)


LAYOUTS = layouts
"""Alias: ``LAYOUTS()`` lists the layouts."""


def names_a_file(path: Path) -> bool:
    """Whether ``path`` exists as a name other than a folder (a FIFO, a device or a dangling
    symlink included): layouts recognise their files by name, and the reader's
    :func:`~hnf_cli.io.limits.check_regular_file` then names what is wrong with one."""
    try:
        path.lstat()
    except OSError:
        return False
    return not path.is_dir()


def find_layout(path: Path) -> RunLayout | None:
    """The layout that recognises ``path`` (a run folder, its config or a checkpoint), or None."""
    path = Path(path)
    for layout in layouts():
        if layout.find(path):
            return layout
    return None


def layout_of(fmt: str) -> RunLayout | None:
    """The layout whose format is ``fmt``, or None."""
    return next((layout for layout in layouts() if layout.format == fmt), None)


def unrecognised_folder(path: Path) -> HnfError:
    """The one-line error for a folder that no layout recognises (it names what was looked for)."""
    looked = "; ".join(layout.looks_for for layout in layouts())
    return HnfError(f"{path} is a folder, not a field file, and hnf does not recognise it as a training run (it "
                    f"looked for: {looked}); pass the .ckpt or other field file inside it, or a run folder of one "
                    "of these")


def load_trainer_checkpoint(path: Path, budget_bytes: int, what: str, fix: str, *, mmap: bool = False) -> Any:
    """A checkpoint a framework's trainer wrote, as plain data: ``torch.load(weights_only=True)``
    (memory-mapped with ``mmap``) after :func:`~hnf_cli.io.limits.check_regular_file` and
    :func:`~hnf_cli.io.limits.check_torch_archive` against ``budget_bytes``; a file that is unsafe
    (pickled objects) or damaged is one :class:`HnfError` naming ``what``, and nothing of it runs."""
    import torch

    from hnf_cli.errors import exception_reason
    from hnf_cli.io.limits import check_regular_file, check_torch_archive

    check_regular_file(path, what)
    check_torch_archive(path, budget_bytes, what, fix)
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as exc:  # noqa: BLE001 - unsafe (pickled objects) or damaged: either way not loaded
        raise HnfError(f"cannot load {what} {path} safely ({exception_reason(exc)}); {fix}") from None
