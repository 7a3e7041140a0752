"""tiny-cuda-nn JSON configs and flat parameter vectors <-> tcnn-layout hnf fields.

A tiny-cuda-nn model is a JSON config (an ``encoding`` and a ``network`` block) plus one flat
parameter vector. For a ``NetworkWithInputEncoding`` (what instant-ngp and
``tcnn.NetworkWithInputEncoding`` train) the vector holds the network's parameters first,
then the encoding's. The network part is its bias-free weight matrices, each row-major
``[out, in]``: input (``n_neurons x padded input``), ``n_hidden_layers - 1`` hidden
(``n_neurons x n_neurons``), output (``padded output x n_neurons``). The input is the
encoding's output padded with zeros to the network's alignment (16 for FullyFusedMLP, 8 or
16 for CutlassMLP), the output padded to 16 (8 tried too): padded columns meet zero inputs
and padded rows are never read, so they are dropped on import and written as zeros on export.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.config import TCNN_ACTIVATIONS, TCNN_HASHES, TCNN_INTERPOLATIONS, FieldConfig
from hnf_cli.fields.field import HybridField, field_memory_bytes
from hnf_cli.fields.tcnn import level_tables, mlp_shapes
from hnf_cli.io.limits import check_allocation, memory_budget_bytes

GRID_OTYPES = {"grid": None, "hashgrid": "Hash", "densegrid": "Dense", "tiledgrid": "Tiled"}
NETWORK_OTYPES = {"fullyfusedmlp": "FullyFusedMLP", "cutlassmlp": "CutlassMLP"}
INPUT_ALIGNMENTS = {"FullyFusedMLP": (16,), "CutlassMLP": (8, 16)}
OUTPUT_ALIGNMENTS = (16, 8)


def _pick(name: str, value: Any, allowed: tuple[str, ...], what: str) -> str:
    for option in allowed:
        if isinstance(value, str) and value.lower() == option.lower():
            return option
    raise HnfError(f"{what}: unknown {name} {value!r} (hnf reads {', '.join(allowed)})")


def _int(block: dict, key: str, default: int | None, what: str) -> int:
    value = block.get(key, default)
    if value is None:
        raise HnfError(f"{what}: the config has no {key}; pass the tiny-cuda-nn JSON config the field was "
                       "trained with (--config)")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or int(value) != value:
        raise HnfError(f"{what}: {key} must be an integer, got {value!r}")
    return int(value)


def field_config_from_tcnn(encoding: Any, network: Any, *, dim: int, out_dim: int = 1, input_map: str = "unit",
                           what: str = "tiny-cuda-nn config") -> FieldConfig:
    """The tcnn-layout :class:`FieldConfig` of a tiny-cuda-nn ``encoding`` and ``network``
    block (otypes Grid / HashGrid / DenseGrid / TiledGrid and FullyFusedMLP / CutlassMLP;
    tiny-cuda-nn's defaults where a key is absent, except the network's sizes).

    >>> field_config_from_tcnn({"otype": "HashGrid", "n_levels": 4}, {"otype": "FullyFusedMLP",
    ...     "n_neurons": 64, "n_hidden_layers": 2}, dim=3).grid_type
    'Hash'
    """
    if not isinstance(encoding, dict) or not isinstance(network, dict):
        raise HnfError(f"{what}: the encoding and network blocks must be JSON objects")
    otype = str(encoding.get("otype", "")).lower()
    if otype not in GRID_OTYPES:
        raise HnfError(f"{what}: unknown encoding otype {encoding.get('otype')!r}; hnf reads the grid encodings "
                       "(HashGrid, DenseGrid, TiledGrid, Grid)")
    grid_type = GRID_OTYPES[otype] or _pick("grid type", encoding.get("type", "Hash"), ("Hash", "Dense", "Tiled"),
                                            what)
    net_otype = str(network.get("otype", "")).lower()
    if net_otype not in NETWORK_OTYPES:
        raise HnfError(f"{what}: unknown network otype {network.get('otype')!r}; hnf reads FullyFusedMLP and "
                       "CutlassMLP")
    features = _int(encoding, "n_features_per_level", 2, what)
    levels = (_int(encoding, "n_features", None, what) // max(features, 1) if "n_features" in encoding
              else _int(encoding, "n_levels", 16, what))
    scale = encoding.get("per_level_scale", 2.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale):
        raise HnfError(f"{what}: per_level_scale must be a finite number, got {scale!r}")
    try:
        return FieldConfig(
            layout="tcnn", arch="ngp" if grid_type == "Hash" else "dense", dim=dim, out_dim=out_dim,
            levels=levels, features=features, log2_table_size=_int(encoding, "log2_hashmap_size", 19, what),
            base_resolution=_int(encoding, "base_resolution", 16, what), per_level_scale=float(scale),
            grid_type=grid_type,
            interpolation=_pick("interpolation", encoding.get("interpolation", "Linear"), TCNN_INTERPOLATIONS, what),
            hash=_pick("hash", encoding.get("hash", "CoherentPrime"), TCNN_HASHES, what),
            network=NETWORK_OTYPES[net_otype], hidden=_int(network, "n_neurons", None, what),
            layers=_int(network, "n_hidden_layers", None, what),
            activation=_pick("activation", network.get("activation", "ReLU"), TCNN_ACTIVATIONS, what),
            output_activation=_pick("output_activation", network.get("output_activation", "None"),
                                    TCNN_ACTIVATIONS, what),
            input_map=input_map,
        ).validated()
    except HnfUsageError as exc:
        raise HnfError(f"{what}: {exc}") from None


def tcnn_config_blocks(config: FieldConfig) -> dict[str, dict[str, Any]]:
    """The tiny-cuda-nn ``encoding`` and ``network`` blocks of a tcnn-layout config."""
    encoding = {"otype": "Grid", "type": config.grid_type, "n_levels": config.levels,
                "n_features_per_level": config.features, "log2_hashmap_size": config.log2_table_size,
                "base_resolution": config.base_resolution, "per_level_scale": config.per_level_scale,
                "interpolation": config.interpolation, "hash": config.hash}
    network = {"otype": config.network, "activation": config.activation,
               "output_activation": config.output_activation, "n_neurons": config.hidden,
               "n_hidden_layers": config.layers}
    return {"encoding": encoding, "network": network}


def network_count(config: FieldConfig, in_width: int, out_width: int) -> int:
    """Parameters of the padded network: input, hidden and output matrices."""
    return config.hidden * in_width + (config.layers - 1) * config.hidden**2 + out_width * config.hidden


def encoding_count(config: FieldConfig) -> int:
    return sum(rows for _, rows in level_tables(config)) * config.features


def _padded(width: int, alignment: int) -> int:
    return -(-width // alignment) * alignment


def network_paddings(config: FieldConfig, count: int) -> tuple[int, int] | None:
    """(padded input, padded output) widths whose network has ``count`` parameters, or None."""
    for a_in in INPUT_ALIGNMENTS[config.network]:
        for a_out in OUTPUT_ALIGNMENTS:
            widths = (_padded(config.encoding_width, a_in), _padded(config.out_dim, a_out))
            if network_count(config, *widths) == count:
                return widths
    return None


def unpack_network(config: FieldConfig, flat: np.ndarray, what: str) -> dict[str, torch.Tensor]:
    """``mlp.*.weight`` tensors of a tcnn field from the network's flat parameters."""
    widths = network_paddings(config, len(flat))
    if widths is None:
        expect = network_count(config, _padded(config.encoding_width, 16), _padded(config.out_dim, 16))
        raise HnfError(f"{what}: the network has {len(flat)} parameters but its config needs {expect}; the "
                       "weights do not belong to this config (pass the config they were trained with)")
    in_width, out_width = widths
    state, start = {}, 0
    shapes = mlp_shapes(config)
    for i, (rows, cols) in enumerate(shapes):
        full_rows = out_width if i == len(shapes) - 1 else rows
        full_cols = in_width if i == 0 else cols
        block = flat[start:start + full_rows * full_cols].reshape(full_rows, full_cols)
        state[f"mlp.{2 * i}.weight"] = torch.from_numpy(np.ascontiguousarray(block[:rows, :cols], np.float32))
        start += full_rows * full_cols
    return state


def unpack_params(config: FieldConfig, flat: np.ndarray, what: str) -> dict[str, torch.Tensor]:
    """The state dict of a tcnn field from a NetworkWithInputEncoding's flat parameters
    (network first, then the encoding)."""
    n_enc = encoding_count(config)
    if len(flat) < n_enc or network_paddings(config, len(flat) - n_enc) is None:
        expect = n_enc + network_count(config, _padded(config.encoding_width, 16), _padded(config.out_dim, 16))
        raise HnfError(f"{what}: {len(flat)} parameters, but the config describes {expect} "
                       f"({n_enc} for the encoding); the weights do not belong to this config")
    state = unpack_network(config, flat[:len(flat) - n_enc], what)
    state["encoding.params"] = torch.from_numpy(np.ascontiguousarray(flat[len(flat) - n_enc:], np.float32)
                                                ).reshape(-1, config.features)
    return state


def pack_network(field: HybridField) -> np.ndarray:
    """The network's flat float32 parameters, padded as FullyFusedMLP stores them (16)."""
    config = field.config
    in_width, out_width = _padded(config.encoding_width, 16), _padded(config.out_dim, 16)
    weights = [m.weight.detach().cpu().double().numpy() for m in field.mlp if isinstance(m, torch.nn.Linear)]
    parts = []
    for i, w in enumerate(weights):
        rows = out_width if i == len(weights) - 1 else w.shape[0]
        cols = in_width if i == 0 else w.shape[1]
        full = np.zeros((rows, cols), np.float32)
        full[:w.shape[0], :w.shape[1]] = w
        parts.append(full.ravel())
    return np.concatenate(parts)


def pack_params(field: HybridField) -> np.ndarray:
    """A NetworkWithInputEncoding's flat float32 parameters: network, then encoding."""
    grid = field.encoding.params.detach().cpu().numpy().astype(np.float32).ravel()
    return np.concatenate([pack_network(field), grid])


def with_input_map(field: HybridField, input_map: str, output_factor: float) -> HybridField:
    """A copy of a tcnn field with another input map and its output matrix times
    ``output_factor`` (a power of two: exact), to move it between [0, 1]^m and [-1, 1]^m.
    Needs output activation None."""
    from dataclasses import replace

    if field.config.output_activation != "None":
        raise HnfError(f"this tiny-cuda-nn field's output activation is {field.config.output_activation}; hnf "
                       "moves signed distance fields (output activation None) between [0, 1]^3 and [-1, 1]^3")
    state = {k: v.detach().clone() for k, v in field.state_dict().items()}
    last = max((k for k in state if k.startswith("mlp.")), key=lambda k: int(k.split(".")[1]))
    state[last] = state[last] * output_factor
    out = HybridField(replace(field.config, input_map=input_map))
    out.load_state_dict(state)
    return out.eval()


def build_field(config: FieldConfig, state: dict[str, torch.Tensor], what: str,
                max_memory_mb: float | None = None) -> HybridField:
    """A tcnn field holding ``state``; refuses NaN or infinite weights and fields over the
    memory budget."""
    check_allocation(f"{what}: field", field_memory_bytes(config), memory_budget_bytes(max_memory_mb),
                     "a corrupt or crafted config? raise the budget (HNF_MAX_MEMORY_MB) if it is real")
    bad = [name for name, value in state.items() if not bool(torch.isfinite(value).all())]
    if bad:
        raise HnfError(f"{what} holds NaN or infinite weights ({', '.join(bad[:3])}); the source field "
                       "diverged or the file is damaged: re-export it from a healthy training run")
    field = HybridField(config)
    try:
        field.load_state_dict(state)
    except RuntimeError as exc:
        raise HnfError(f"{what}: the weights do not match the config ({str(exc).splitlines()[0][:120]})") from None
    return field.eval()
