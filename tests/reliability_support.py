"""Shared pieces of the reliability suite (test_bad_inputs, test_faults, test_determinism).

One tiny field, trained once per test session, with the mesh it was trained on and a few
query points near its surface; and a listing of a folder that includes hidden files (the
temporary outputs ``.NAME.tmp-*``), so a test can prove that nothing was left behind.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CENTER = np.array([1.0, 0.0, -1.0])
RADIUS = 2.0


@dataclass(frozen=True)
class TinyField:
    checkpoint: Path
    mesh: Path
    points: Path  # (64, 3) .npy, on the sphere in the mesh frame
    folder: Path


_CACHE: dict[str, TinyField] = {}


def tiny_field(tmp_path_factory) -> TinyField:
    """A 6-level hash-grid field fitted to an off-centre icosphere (about 2 s, once per session)."""
    key = str(tmp_path_factory.getbasetemp())
    if key in _CACHE:
        return _CACHE[key]
    import torch
    import trimesh

    from hnf_cli.fields.checkpoint import Checkpoint, file_sha256, save_checkpoint
    from hnf_cli.fields.field import HybridField
    from hnf_cli.geometry.mesh import load_mesh, normalization_transform
    from hnf_cli.geometry.sdf_samples import mesh_pool
    from hnf_cli.training.train import TrainConfig, train_sdf
    from tests.conftest import small_config

    folder = tmp_path_factory.mktemp("tiny-field")
    mesh_path = folder / "ball.obj"
    ball = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS)
    ball.apply_translation(CENTER)
    ball.export(mesh_path)
    mesh = load_mesh(mesh_path)
    center, scale = normalization_transform(mesh.vertices)
    pool = mesh_pool(mesh, center, scale, 2**14, 1024, seed=0)
    torch.manual_seed(0)
    field = HybridField(small_config("ngp"))
    train_sdf(field, pool, TrainConfig(steps=80, batch=2048))
    ckpt = folder / "ball.ckpt"
    save_checkpoint(Checkpoint(field=field, center=[float(c) for c in center], scale=float(scale),
                               source={"kind": "mesh", "path": str(mesh_path), "sha256": file_sha256(mesh_path)}),
                    ckpt)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(64, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = folder / "points.npy"
    np.save(points, CENTER + RADIUS * d)
    _CACHE[key] = TinyField(ckpt, mesh_path, points, folder)
    return _CACHE[key]


def listing(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones included) with its bytes."""
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            path = Path(root) / name
            out[str(path.relative_to(folder))] = path.read_bytes()
    return out


def temp_files(folder: Path) -> list[str]:
    """Names of leftover temporary outputs (``.NAME.tmp-PID-RANDOM.EXT``) under ``folder``."""
    return sorted(name for name in listing(folder) if ".tmp-" in name)
