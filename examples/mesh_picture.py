"""Render a mesh written by `hnf mesh` twice, side by side: shaded with the vertex normals in
the file (polyfit by default) and with the mesh's own area-weighted vertex normals (what
other exporters write). Specular shading reflects a checkered sky, so normal noise shows.

    python examples/mesh_picture.py runs/mesh/bunny.ply docs/mesh-bunny.png [--resolution 384]

Ray casting of the mesh itself (hnf_cli.rendering), no field needed: this is the file a user
opens in MeshLab, seen with each set of normals.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from hnf_cli.evaluation.ground_truth import vertex_normals
from hnf_cli.rendering.camera import fit_distance_to_points, orbit_camera
from hnf_cli.rendering.figure import Panel, compose_figure
from hnf_cli.rendering.mesh_rays import cast_mesh_rays
from hnf_cli.rendering.shading import shade, to_image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mesh", type=Path, help="PLY written by `hnf mesh` (with nx ny nz)")
    parser.add_argument("output", type=Path, help="PNG to write")
    parser.add_argument("--resolution", type=int, default=384, help="panel size in pixels")
    parser.add_argument("--azimuth", type=float, default=30.0)
    parser.add_argument("--elevation", type=float, default=20.0)
    args = parser.parse_args()
    mesh = trimesh.load(args.mesh, process=False)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    raw = mesh.metadata["_ply_raw"]["vertex"]["data"]
    file_normals = np.column_stack([raw["nx"], raw["ny"], raw["nz"]]).astype(np.float64)
    own_normals = vertex_normals(vertices, faces)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    target = (lo + hi) / 2
    camera = orbit_camera(target, 1.0, args.azimuth, args.elevation, width=args.resolution, height=args.resolution)
    distance = fit_distance_to_points(vertices, camera)
    camera = orbit_camera(target, distance, args.azimuth, args.elevation, width=args.resolution,
                          height=args.resolution)
    origins, directions = camera.rays()
    panels = []
    for title, normals in (("vertex normals from the file (polyfit)", file_normals),
                           ("the mesh's own area-weighted normals", own_normals)):
        hits = cast_mesh_rays(vertices, faces, origins, directions, vertex_normals=normals)
        colours = shade(hits.normals[hits.hit], "specular", camera=camera, view=directions[hits.hit])
        panels.append(Panel(title=title, image=to_image(colours, hits.hit, camera.width, camera.height)))
    args.output.parent.mkdir(parents=True, exist_ok=True)
    compose_figure([panels], args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
