"""An independent float64 reference of tiny-cuda-nn's grid encoding and bias-free MLP, written
from the definitions in issue 15 (a loop over levels in numpy), shared by the tcnn tests."""

from __future__ import annotations

import math

import numpy as np

PRIMES = {"CoherentPrime": [1, 2654435761, 805459861], "Prime": [1958374283, 2654435761, 805459861]}


def reference_encoding(x, params, *, dim, levels, features, base, scale_step, log2_t, grid="Hash",
                       interpolation="Linear", hash_type="CoherentPrime"):
    """tiny-cuda-nn's GridEncoding in float64, a loop over levels (issue 15's formulas)."""
    x = np.asarray(x, np.float64)
    out = np.zeros((len(x), levels * features))
    offset = 0
    for level in range(levels):
        scale = 2.0 ** (level * math.log2(scale_step)) * base - 1.0
        res = math.ceil(scale) + 1
        size = -(-res**dim // 8) * 8
        if grid == "Hash":
            size = min(size, 2**log2_t)
        elif grid == "Tiled":
            size = min(size, base**dim)
        pos = scale * x + 0.5
        corner = np.floor(pos).astype(np.int64)
        t = pos - corner
        if interpolation == "Smoothstep":
            t = t * t * (3 - 2 * t)

        def row(c, res=res, size=size):
            c = c.astype(np.uint64)
            if res**dim <= size or grid != "Hash":
                idx = sum(c[:, i] * np.uint64(res**i) for i in range(dim))
            else:
                idx = np.zeros(len(c), np.uint64)
                for i in range(dim):
                    idx ^= (c[:, i] * np.uint64(PRIMES[hash_type][i])) % np.uint64(2**32)
            return (idx % np.uint64(size)).astype(np.int64)

        table = params[offset * features:(offset + size) * features].reshape(size, features)
        if interpolation == "Nearest":
            out[:, level * features:(level + 1) * features] = table[row(corner)]
        else:
            for c in range(2**dim):
                bits = np.array([(c >> i) & 1 for i in range(dim)])
                w = np.prod(np.where(bits == 1, t, 1 - t), axis=1)
                out[:, level * features:(level + 1) * features] += w[:, None] * table[row(corner + bits)]
        offset += size
    return out, offset * features


def reference_mlp(z, matrices, act="ReLU"):
    for i, w in enumerate(matrices):
        z = z @ np.asarray(w, np.float64).T
        if i < len(matrices) - 1:
            z = np.maximum(z, 0) if act == "ReLU" else np.log1p(np.exp(10 * z)) / 10
    return z
