"""Sphere-traced pictures of a field's zero level set, shaded with each operator's normals.

The work behind ``hnf render``, as plain functions over arrays and tensors:

- :mod:`~hnf_cli.rendering.camera`: a pinhole camera on an orbit around a target
  (:func:`orbit_camera`), placed in the MESH frame (the checkpoint's source frame and
  units); :func:`fit_view` and :func:`fit_distance_to_points` find a target and distance
  that frame the field's surface;
- :mod:`~hnf_cli.rendering.tracing`: sphere tracing of the zero level set
  (:func:`sphere_trace`) in the field's normalised frame x_n = (x - center) * scale,
  bounded by the field's cube [-1, 1]^3, with a step scale below 1 (a neural SDF is not
  exactly a distance) and a safeguarded secant / false-position refinement of every hit
  to ``|f| <= tolerance``;
- :mod:`~hnf_cli.rendering.shading`: shading of unit normals (:func:`shade`): a normal
  map, a Lambertian light, or the mirror reflection of a procedural sky with a checker
  pattern (which shows normal noise most plainly);
- :mod:`~hnf_cli.rendering.mesh_rays`: a reference from a triangle mesh
  (:func:`cast_mesh_rays`): first hits and barycentrically interpolated vertex normals,
  and per-pixel angle errors (:func:`pixel_angle_errors`);
- :mod:`~hnf_cli.rendering.figure`: one PNG with a labelled panel per picture and colour
  bars for the error panels (:func:`compose_figure`).

Pixels are numbered row-major from the top-left corner: pixel ``(row, col)`` is ray
``row * width + col``.  Normals follow hnf's convention (outward = +grad of the SDF).
"""

from __future__ import annotations

from hnf_cli.rendering.camera import (
    MAX_RESOLUTION,
    MIN_RESOLUTION,
    UP_AXES,
    Camera,
    check_fov,
    fit_distance,
    fit_distance_to_points,
    fit_view,
    orbit_camera,
    parse_resolution,
    surface_samples,
    to_field_frame,
    up_vector,
)
from hnf_cli.rendering.figure import Panel, compose_figure, error_image, parse_background
from hnf_cli.rendering.mesh_rays import (
    MESH_BACKENDS,
    MeshHits,
    cast_mesh_rays,
    compared_pixels,
    error_stats,
    pixel_angle_errors,
)
from hnf_cli.rendering.shading import (
    SHADES,
    check_shade,
    decode_normal_map,
    environment,
    field_normals,
    headlight,
    shade,
    shade_diffuse,
    shade_normal_map,
    shade_specular,
    to_image,
)
from hnf_cli.rendering.tracing import TraceResult, ray_box, sphere_trace

__all__ = [
    "MAX_RESOLUTION", "MESH_BACKENDS", "MIN_RESOLUTION", "SHADES", "UP_AXES", "Camera", "MeshHits", "Panel",
    "TraceResult", "cast_mesh_rays", "check_fov", "check_shade",
    "compared_pixels", "compose_figure", "decode_normal_map", "environment", "error_image", "error_stats",
    "field_normals", "fit_distance", "fit_distance_to_points", "fit_view", "headlight", "orbit_camera",
    "parse_background", "parse_resolution", "pixel_angle_errors", "ray_box", "shade", "shade_diffuse",
    "shade_normal_map", "shade_specular", "sphere_trace", "surface_samples", "to_field_frame", "to_image",
    "up_vector",
]
