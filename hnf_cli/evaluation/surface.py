"""Surface quality of a field: marching-cubes mesh vs the reference mesh.

Chamfer distance = mean nearest distance from field-surface samples to reference
samples plus the reverse (normalised frame units); F-score at threshold tau = harmonic
mean of precision (field samples within tau of the reference) and recall (reference
samples within tau of the field surface). Both use area-uniform samples of each mesh.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from hnf_cli.geometry.mesh import sample_surface

DEFAULT_RESOLUTION = 256
DEFAULT_FSCORE_TAU = 0.005  # normalised units (the shape's longest half-extent is 0.9)


def marching_cubes_mesh(field: Callable[[torch.Tensor], torch.Tensor], resolution: int = DEFAULT_RESOLUTION,
                        device: torch.device | str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Zero level set of ``field`` as a triangle mesh (vertices in the normalised frame).

    The block-wise extraction of ``hnf mesh`` (:func:`hnf_cli.geometry.extraction.extract_surface`:
    bounded memory at any resolution, blocks far from the surface skipped), without snapping,
    so that the metrics judge the field's own marching-cubes surface as before.
    """
    from hnf_cli.geometry.extraction import extract_surface

    vertices, faces, _ = extract_surface(field, resolution, device=device)
    return vertices, faces


def chamfer_fscore(vertices_a: np.ndarray, faces_a: np.ndarray, vertices_b: np.ndarray, faces_b: np.ndarray, *,
                   samples: int = 2**17, tau: float = DEFAULT_FSCORE_TAU, seed: int = 0) -> dict[str, float]:
    """Chamfer distance and F-score between two meshes in the same frame (a = predicted)."""
    from scipy.spatial import cKDTree

    pa, _, _ = sample_surface(vertices_a, faces_a, samples, seed=seed)
    pb, _, _ = sample_surface(vertices_b, faces_b, samples, seed=seed + 1)
    d_ab = cKDTree(pb).query(pa, workers=-1)[0]
    d_ba = cKDTree(pa).query(pb, workers=-1)[0]
    precision = float((d_ab < tau).mean())
    recall = float((d_ba < tau).mean())
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"chamfer": float(d_ab.mean() + d_ba.mean()), "fscore": fscore, "precision": precision,
            "recall": recall, "tau": tau, "samples": samples}


def surface_metrics(field: Callable[[torch.Tensor], torch.Tensor], ref_vertices: np.ndarray, ref_faces: np.ndarray,
                    *, resolution: int = DEFAULT_RESOLUTION, tau: float = DEFAULT_FSCORE_TAU, samples: int = 2**17,
                    seed: int = 0, device: torch.device | str = "cpu") -> dict[str, float]:
    """Chamfer/F-score of the field's marching-cubes surface against a reference mesh
    given in the normalised frame; also records the resolution."""
    verts, faces = marching_cubes_mesh(field, resolution, device)
    metrics = chamfer_fscore(verts, faces, ref_vertices, ref_faces, samples=samples, tau=tau, seed=seed)
    return {**metrics, "resolution": resolution}
