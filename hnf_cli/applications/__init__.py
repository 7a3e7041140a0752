"""Applications of the operators beyond surface normals: the reusable cores of the
examples under ``examples/``."""
