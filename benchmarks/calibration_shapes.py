"""Meshes on which hnf's measured defaults are chosen, so that the shared meshes stay for reporting.

    python benchmarks/calibration_shapes.py --out runs/calibration-meshes

Writes four watertight OBJ meshes, none of them among ``../shared/meshes``:

- ``box``: a unit cube (sharp edges and corners, as fandisk has);
- ``capsule``: a cylinder with hemispherical caps (flat along one axis, curved across);
- ``thin-torus``: a torus of radii 0.6 / 0.12 (high curvature, unlike the demo torus's 0.55 / 0.25);
- ``bumpy-sphere``: an icosphere displaced along its normals by a sum of smooth random waves
  (features at several scales, as scanned shapes have; seed 7).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh


def bumpy_sphere(seed: int = 7) -> trimesh.Trimesh:
    """An icosphere with 12 random plane waves of wavelength 0.3-1.2 (amplitude <= 0.04 each)."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=0.8)
    v = sphere.vertices
    directions = rng.normal(size=(12, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    frequencies = rng.uniform(2 * np.pi / 1.2, 2 * np.pi / 0.3, 12)
    phases = rng.uniform(0, 2 * np.pi, 12)
    amplitudes = rng.uniform(0.01, 0.04, 12)
    bump = (amplitudes * np.sin((v @ directions.T) * frequencies + phases)).sum(axis=1)
    normals = v / np.linalg.norm(v, axis=1, keepdims=True)
    return trimesh.Trimesh(v + normals * bump[:, None], sphere.faces, process=False)


def calibration_meshes() -> dict[str, trimesh.Trimesh]:
    """The four calibration meshes by name."""
    return {
        # subdivided so that the cotangent mean curvature is 0 on the faces, not smeared from 8 corners
        "box": trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(
            *(lambda b: (b.vertices, b.faces))(trimesh.creation.box(extents=(1.0, 1.0, 1.0))), max_edge=0.02)),
        "capsule": trimesh.creation.capsule(height=1.0, radius=0.35, count=[64, 64]),
        "thin-torus": trimesh.creation.torus(major_radius=0.6, minor_radius=0.12, major_sections=128,
                                             minor_sections=48),
        "bumpy-sphere": bumpy_sphere(),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/calibration-meshes"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, mesh in calibration_meshes().items():
        assert mesh.is_watertight, name
        mesh.export(args.out / f"{name}.obj")
        print(f"{args.out / name}.obj: {len(mesh.vertices)} vertices, watertight")


if __name__ == "__main__":
    main()
