"""The root folder of hnf's on-disk caches (mesh ground truth, compiled field graphs)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_root"]


def cache_root() -> Path:
    """``$HNF_CACHE_DIR`` when set, else ``$XDG_CACHE_HOME/hnf``, else ``~/.cache/hnf``.

    Each cache is a subfolder (``ground_truth``, ``inductor``); nothing is created here.

    >>> import os
    >>> os.environ["HNF_CACHE_DIR"] = "/tmp/hnf-cache"
    >>> str(cache_root() / "inductor")
    '/tmp/hnf-cache/inductor'
    >>> del os.environ["HNF_CACHE_DIR"]
    """
    root = os.environ.get("HNF_CACHE_DIR")
    if root:
        return Path(root).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "hnf"
