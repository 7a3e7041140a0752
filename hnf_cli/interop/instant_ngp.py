"""instant-ngp SDF snapshots: ``.msgpack`` (msgpack) and ``.ingp`` (zlib-compressed msgpack).

instant-ngp's ``save_snapshot`` writes its network config (``encoding``, ``network``, ...)
with a ``snapshot`` object added: ``mode`` ("Sdf", "Nerf", ...), ``version``, and the
trainer's ``n_params``, ``params_type`` ("__half" or "float") and ``params_binary`` (the
flat parameters of a NetworkWithInputEncoding, network first), plus ``aabb`` and other
render state. The field maps [0, 1]^3 (instant-ngp's normalisation of the mesh into the
unit cube) to signed distances in the same unit.
"""

from __future__ import annotations

import zlib
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError
from hnf_cli.fields.checkpoint import Checkpoint
from hnf_cli.interop.tcnn_config import (
    build_field,
    field_config_from_tcnn,
    pack_params,
    tcnn_config_blocks,
    unpack_params,
    with_input_map,
)
from hnf_cli.io.limits import check_allocation, check_regular_file, memory_budget_bytes

PARAM_TYPES = {"__half": np.float16, "half": np.float16, "float": np.float32}
SNAPSHOT_VERSION = 1


def snapshot_kind(head: bytes) -> str | None:
    """``"ingp"`` for a zlib stream, ``"msgpack"`` for a msgpack map, else None (from the
    first bytes of a file)."""
    if len(head) >= 2 and head[0] & 0x0F == 8 and (head[0] << 8 | head[1]) % 31 == 0:
        return "ingp"
    if head[:1] and (0x80 <= head[0] <= 0x8F or head[0] in (0xDE, 0xDF)):
        return "msgpack"
    return None


def read_snapshot_object(path: Path, max_memory_mb: float | None = None) -> dict[str, Any]:
    """The decoded msgpack object of a snapshot (decompressed first if zlib)."""
    import msgpack

    budget = memory_budget_bytes(max_memory_mb)
    fix = "re-save it from instant-ngp (Snapshot > Save)"
    size = check_regular_file(path, "instant-ngp snapshot")  # a device or FIFO is refused unopened
    check_allocation(f"instant-ngp snapshot {path}", size, budget, "raise HNF_MAX_MEMORY_MB if the file is real")
    data = path.read_bytes()
    if snapshot_kind(data[:2]) == "ingp":
        inflater = zlib.decompressobj()
        try:
            data = inflater.decompress(data, budget)
        except zlib.error as exc:
            raise HnfError(f"instant-ngp snapshot {path} is corrupt or truncated (zlib: {exc}); {fix}") from None
        if inflater.unconsumed_tail:
            raise HnfError(f"instant-ngp snapshot {path} inflates past the memory budget; raise HNF_MAX_MEMORY_MB "
                           "if it is real")
        if not inflater.eof:
            raise HnfError(f"instant-ngp snapshot {path} is truncated (the zlib stream ends early); {fix}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several types: all mean "not a whole snapshot"
        raise HnfError(f"instant-ngp snapshot {path} is corrupt or truncated ({type(exc).__name__}); {fix}") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("snapshot"), dict):
        raise HnfError(f"{path} is not an instant-ngp snapshot (no 'snapshot' object); {fix}")
    return obj


def read_instant_ngp(path: Path, max_memory_mb: float | None = None) -> Checkpoint:
    """An instant-ngp SDF snapshot as a tcnn-layout checkpoint in the unit-cube frame.

    Refuses NeRF (and image / volume) snapshots, unknown otypes, a parameter count that
    does not match the config and NaN weights, each with a one-line :class:`HnfError`.
    """
    obj = read_snapshot_object(path, max_memory_mb)
    snap = obj["snapshot"]
    mode = snap.get("mode", "Nerf" if "density_grid_binary" in snap else "Sdf")
    if mode != "Sdf":
        raise HnfError(f"{path} is an instant-ngp {mode} snapshot; hnf reads signed distance fields only "
                       "(train instant-ngp on a mesh to get an Sdf snapshot)")
    what = f"instant-ngp snapshot {path}"
    config = field_config_from_tcnn(obj.get("encoding"), obj.get("network"), dim=3, what=what)
    params_type = snap.get("params_type", "__half")
    if not isinstance(params_type, str) or params_type not in PARAM_TYPES:
        raise HnfError(f"{what}: unknown params_type {params_type!r} (hnf reads __half and float)")
    binary = snap.get("params_binary")
    if not isinstance(binary, (bytes, bytearray)):
        raise HnfError(f"{what} has no params_binary; was it saved without weights?")
    dtype = np.dtype(PARAM_TYPES[params_type])
    if len(binary) % dtype.itemsize:
        raise HnfError(f"{what}: params_binary ({len(binary)} bytes) is not a whole number of {params_type}; "
                       "the file is damaged")
    flat = np.frombuffer(binary, dtype=dtype).astype(np.float32)
    declared = snap.get("n_params")
    if isinstance(declared, int) and declared != len(flat):
        raise HnfError(f"{what}: n_params says {declared} but params_binary holds {len(flat)}; the file is damaged")
    field = build_field(config, unpack_params(config, flat, what), what, max_memory_mb)
    aabb = snap.get("aabb")
    source = {"kind": "import", "format": "instant-ngp", "params_type": params_type,
              "aabb": aabb if isinstance(aabb, (dict, list)) else None}
    frame = _hnf_frame(obj.get("hnf"))
    center, scale = frame if frame is not None else ([0.0, 0.0, 0.0], 1.0)
    return Checkpoint(field=field, center=center, scale=scale, source=source)


def _hnf_frame(block: Any) -> tuple[list[float], float] | None:
    """The mesh frame hnf recorded when it wrote the snapshot (``hnf.center``, ``hnf.scale``)."""
    if not isinstance(block, dict):
        return None
    try:
        center = [float(c) for c in block["center"]]
        scale = float(block["scale"])
    except (KeyError, TypeError, ValueError):
        return None
    return (center, scale) if len(center) == 3 and scale > 0 else None


def snapshot_object(checkpoint: Checkpoint) -> dict[str, Any]:
    """An instant-ngp SDF snapshot object of a tcnn-layout checkpoint (float parameters).

    instant-ngp's field lives on [0, 1]^3 with distances in that unit; a field trained by
    hnf (``input_map="signed"``, [-1, 1]^3) is rewritten for it: the input map becomes
    ``unit`` and the output matrix is halved (exact in floating point; needs output
    activation None). ``hnf`` records the mesh frame so that ``hnf import`` restores it.
    """
    field = checkpoint.field
    config = field.config
    center, scale = list(checkpoint.center), float(checkpoint.scale)
    if config.input_map == "signed":
        field = with_input_map(field, "unit", 0.5)  # distances in [0, 1] units: half, exactly
        # u = (x_n + 1) / 2 with x_n = (x - c) s: u = (x - (c - 1/s)) (s / 2)
        center, scale = [c - 1.0 / scale for c in center], scale / 2.0
    params = pack_params(field)
    blocks = tcnn_config_blocks(field.config)
    return {**blocks, "snapshot": {
        "version": SNAPSHOT_VERSION, "mode": "Sdf", "params_type": "float", "n_params": int(params.size),
        "params_binary": params.astype("<f4").tobytes(), "aabb": {"min": [0.0, 0.0, 0.0], "max": [1.0, 1.0, 1.0]}},
        "hnf": {"center": center, "scale": scale}}


def write_snapshot_bytes(checkpoint: Checkpoint, compressed: bool = False) -> bytes:
    """The bytes of a ``.msgpack`` (or, ``compressed``, ``.ingp``) snapshot."""
    import msgpack

    data = msgpack.packb(snapshot_object(checkpoint), use_bin_type=True)
    return zlib.compress(data) if compressed else data
