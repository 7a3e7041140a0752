"""Meshes (load, check, normalise), analytic shapes and SDF training pools."""
