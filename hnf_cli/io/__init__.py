"""Files in and out, with bounds: safe readers of foreign files, atomic writers, streamed points, caches."""
