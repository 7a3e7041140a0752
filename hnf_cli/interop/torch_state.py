"""tiny-cuda-nn PyTorch module states and the paper authors' ``hnf-derivatives`` checkpoints.

Both are ``torch.save`` files of tensors and plain values, read with
``torch.load(weights_only=True)`` only:

- a ``tcnn.Encoding`` / ``tcnn.Network`` / ``tcnn.NetworkWithInputEncoding`` state: each
  module's one flat ``params`` tensor (fp16 or fp32), named ``params`` or ``PREFIX.params``,
  plus the JSON config it was built with (``--config``: ``encoding`` and ``network`` blocks,
  optional ``n_input_dims``, ``n_output_dims``; hnf's own export adds an ``hnf`` block with
  the input map and mesh frame). One tensor is a NetworkWithInputEncoding (network first,
  then encoding); two are an encoding and a network told apart by their sizes.
- an ``hnf-derivatives`` checkpoint (``models/tcnn_ingp.py`` of the authors' code): a dict with
  ``net``, the state of a module whose ``encoder`` (float32 ``tcnn.Encoding``) is fed
  ``(x + 1) / 2`` and whose ``backbone`` is a ``tcnn.Network`` (``backbone.params``) or a
  bias-free ``nn.Linear`` stack with ReLUs (``backbone.0.weight``, ``backbone.2.weight``, ...).
  Without ``--config`` the authors' defaults are assumed (HashGrid, 16 levels x 2 features,
  2^19 rows, base resolution 16, finest 2048), and checked against the weights' sizes.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint
from hnf_cli.interop.tcnn_config import (
    build_field,
    encoding_count,
    field_config_from_tcnn,
    network_paddings,
    unpack_network,
    unpack_params,
)
from hnf_cli.io.limits import check_regular_file
from hnf_cli.io.safe_json import parse_json

AUTHORS_ENCODING = {"otype": "HashGrid", "type": "Hash", "n_levels": 16, "n_features_per_level": 2,
                    "log2_hashmap_size": 19, "base_resolution": 16, "per_level_scale": (2048 / 16) ** (1 / 15),
                    "interpolation": "Linear"}
"""The encoding ``models/tcnn_ingp.py`` builds from the authors' configs (max_res 2048)."""


MAX_CONFIG_BYTES = 2**20
"""Largest ``--config`` file read (tiny-cuda-nn configs are a few hundred bytes)."""


def read_json_config(path: Path | None, what: str) -> dict[str, Any] | None:
    """The JSON object of ``--config``, or None when no config was given."""
    if path is None:
        return None
    path = Path(path)
    if not path.exists():
        raise HnfUsageError(f"--config {path} does not exist; pass the tiny-cuda-nn JSON config of {what}")
    size = check_regular_file(path, "--config")  # a folder, device or FIFO is refused unopened
    if size > MAX_CONFIG_BYTES:
        raise HnfError(f"--config {path} is {size} bytes, far larger than a tiny-cuda-nn config; pass "
                       "the JSON config the field was trained with")
    data = parse_json(path.read_bytes(), f"--config {path}", fix="pass the tiny-cuda-nn JSON config")
    if not isinstance(data, dict):
        raise HnfError(f"--config {path} is not a JSON object with encoding and network blocks")
    return data


def _flat(tensor: Any, name: str, what: str) -> np.ndarray:
    if not isinstance(tensor, torch.Tensor) or not tensor.is_floating_point():
        raise HnfError(f"{what}: {name} is not a float tensor")
    return tensor.detach().reshape(-1).to(torch.float32).numpy()


def _hnf_block(config: dict[str, Any]) -> tuple[str, list[float] | None, float | None]:
    block = config.get("hnf") if isinstance(config.get("hnf"), dict) else {}
    center = block.get("center")
    scale = block.get("scale")
    valid = isinstance(center, list) and isinstance(scale, (int, float)) and scale > 0
    return (block.get("input_map", "unit"), [float(c) for c in center] if valid else None,
            float(scale) if valid else None)


def read_tcnn_state(state: dict[str, Any], path: Path, config: dict[str, Any] | None,
                    max_memory_mb: float | None = None) -> Checkpoint:
    """A tiny-cuda-nn module state (see the module doc) as a tcnn-layout checkpoint."""
    what = f"tiny-cuda-nn state {path}"
    if config is None:
        raise HnfUsageError(f"{path} holds tiny-cuda-nn parameters but no config; pass the JSON config the "
                            "module was built with: --config CONFIG.json (encoding and network blocks)")
    params = {k: v for k, v in state.items() if k == "params" or k.endswith(".params")}
    input_map, center, scale = _hnf_block(config)
    fc = field_config_from_tcnn(config.get("encoding"), config.get("network"), dim=int(config.get("n_input_dims", 3)),
                                out_dim=int(config.get("n_output_dims", 1)), input_map=input_map, what=what)
    if len(params) == 1:
        flat_state = unpack_params(fc, _flat(next(iter(params.values())), "params", what), what)
    elif len(params) == 2:
        n_enc = encoding_count(fc)
        named = {k: _flat(v, k, what) for k, v in params.items()}
        enc = [k for k, v in named.items() if len(v) == n_enc]
        if len(enc) != 1:
            raise HnfError(f"{what}: neither of {sorted(named)} has the {n_enc} parameters the encoding config "
                           "needs; the weights do not belong to this config")
        net = next(k for k in named if k != enc[0])
        flat_state = unpack_network(fc, named[net], what)
        flat_state["encoding.params"] = torch.from_numpy(named[enc[0]].copy()).reshape(-1, fc.features)
    else:
        raise HnfError(f"{what}: expected one or two tiny-cuda-nn 'params' tensors, found {len(params)}")
    field = build_field(fc, flat_state, what, max_memory_mb)
    return Checkpoint(field=field, center=center or [0.0] * fc.dim, scale=scale or 1.0,
                      source={"kind": "import", "format": "tcnn-state"})


def _linear_stack(net: dict[str, Any], what: str) -> list[torch.Tensor]:
    keys = sorted((k for k in net if re.fullmatch(r"backbone\.\d+\.weight", k)), key=lambda k: int(k.split(".")[1]))
    if any(re.fullmatch(r"backbone\.\d+\.bias", k) for k in net):
        raise HnfError(f"{what}: the backbone has biases; tiny-cuda-nn-style networks are bias-free")
    return [net[k] for k in keys]


def read_authors_checkpoint(data: dict[str, Any], path: Path, config: dict[str, Any] | None,
                            max_memory_mb: float | None = None) -> Checkpoint:
    """An ``hnf-derivatives`` checkpoint (see the module doc) as a tcnn-layout checkpoint on
    [-1, 1]^3 (``input_map="signed"``), values as the authors' ``forward`` computes them."""
    what = f"hnf-derivatives checkpoint {path}"
    net = data["net"]
    if not isinstance(net, dict) or "encoder.params" not in net:
        raise HnfError(f"{what}: 'net' has no encoder.params; is it a models/tcnn_ingp.py checkpoint?")
    config = config or {}
    encoding = config.get("encoding", AUTHORS_ENCODING)
    enc_flat = _flat(net["encoder.params"], "encoder.params", what)
    stack = _linear_stack(net, what)
    activation = config.get("network", {}).get("activation", "ReLU")
    if stack:
        shapes = [tuple(w.shape) for w in stack]
        network = {"otype": "FullyFusedMLP", "activation": activation, "output_activation": "None",
                   "n_neurons": shapes[0][0], "n_hidden_layers": len(stack) - 1}
        dim_in = shapes[0][1]
    elif "backbone.params" in net:
        network = config.get("network") or _infer_network(enc_flat, _flat(net["backbone.params"], "backbone", what),
                                                          encoding, activation, what)
        dim_in = None
    else:
        raise HnfError(f"{what}: 'net' has neither backbone.params (tcnn.Network) nor backbone.N.weight (nn.Linear)")
    fc = field_config_from_tcnn(encoding, network, dim=int(config.get("n_input_dims", 3)), input_map="signed",
                                what=what)
    if len(enc_flat) != encoding_count(fc) or (dim_in is not None and dim_in != fc.encoding_width):
        raise HnfError(f"{what}: encoder.params holds {len(enc_flat)} parameters but the encoding config needs "
                       f"{encoding_count(fc)}; pass the config it was trained with (--config CONFIG.json)")
    if stack:
        state = {f"mlp.{2 * i}.weight": w.detach().to(torch.float32).clone() for i, w in enumerate(stack)}
    else:
        state = unpack_network(fc, _flat(net["backbone.params"], "backbone.params", what), what)
    state["encoding.params"] = torch.from_numpy(enc_flat.copy()).reshape(-1, fc.features)
    field = build_field(fc, state, what, max_memory_mb)
    return Checkpoint(field=field, center=[0.0] * fc.dim, scale=1.0,
                      source={"kind": "import", "format": "hnf-derivatives"})


def _infer_network(enc_flat: np.ndarray, net_flat: np.ndarray, encoding: dict[str, Any], activation: str,
                   what: str) -> dict[str, Any]:
    """The FullyFusedMLP block whose size matches ``net_flat`` (widths 64, 128, 32, 16, 256 tried)."""
    for width in (64, 128, 32, 16, 256):
        for layers in range(1, 9):
            network = {"otype": "FullyFusedMLP", "activation": activation, "output_activation": "None",
                       "n_neurons": width, "n_hidden_layers": layers}
            fc = field_config_from_tcnn(encoding, network, dim=3, what=what)
            if network_paddings(fc, len(net_flat)) is not None:
                return network
    raise HnfError(f"{what}: cannot tell the network's width and depth from its {len(net_flat)} parameters; pass "
                   "--config CONFIG.json with its network block")
