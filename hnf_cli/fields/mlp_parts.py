"""Linear layers in PyTorch's weight-norm form and IDR's softplus MLP with skip connections, as
the foreign SDF networks (:mod:`~hnf_cli.fields.neus_sdf`, :mod:`~hnf_cli.fields.nerfstudio_sdf`,
:mod:`~hnf_cli.fields.neuralangelo_sdf`) hold them.

A weight-normed layer stores ``weight_g`` (out, 1) and ``weight_v`` (out, in) — what
``torch.nn.utils.weight_norm`` leaves in a state dict — and its weight is ``g v / |v|`` row by
row; a plain one stores ``weight`` (out, in). Both store ``bias`` (out,).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence

import torch
from torch import nn


def linear(fan_out: int, fan_in: int, weight_norm: bool) -> nn.Module:
    """A bare module holding one layer's parameters (zeros; ``weight_g`` ones) under the state-dict
    names of ``nn.Linear``, or of ``weight_norm(nn.Linear)`` when ``weight_norm``."""
    module = nn.Module()
    if weight_norm:
        module.weight_g = nn.Parameter(torch.ones(fan_out, 1))
        module.weight_v = nn.Parameter(torch.zeros(fan_out, fan_in))
    else:
        module.weight = nn.Parameter(torch.zeros(fan_out, fan_in))
    module.bias = nn.Parameter(torch.zeros(fan_out))
    return module


def linear_shapes(name: str, fan_out: int, fan_in: int, weight_norm: bool) -> dict[str, torch.Size]:
    """The state-dict names (under ``name.``) and shapes of :func:`linear`'s parameters."""
    if weight_norm:
        shapes = {f"{name}.weight_g": torch.Size([fan_out, 1]), f"{name}.weight_v": torch.Size([fan_out, fan_in])}
    else:
        shapes = {f"{name}.weight": torch.Size([fan_out, fan_in])}
    shapes[f"{name}.bias"] = torch.Size([fan_out])
    return shapes


def linear_weight(module: nn.Module, weight_norm: bool) -> torch.Tensor:
    """The (out, in) weight of a :func:`linear` module: ``g v / |v|`` (each row's norm) when
    ``weight_norm``, else its ``weight``."""
    if weight_norm:
        v = module.weight_v
        return module.weight_g * v / v.norm(dim=1, keepdim=True)
    return module.weight


def softplus_skip_sdf(inputs: torch.Tensor, layers: Sequence[nn.Module], weight_norm: bool,
                      skip_in: Collection[int], beta: float) -> torch.Tensor:
    """IDR's MLP (NeuS's ``SDFNetwork``, nerfstudio's ``SDFField``): (N, D) inputs -> (N,) SDF.

    Before each layer in ``skip_in`` the inputs are concatenated again and the whole divided by
    sqrt 2; hidden layers apply softplus(``beta``); only the last layer's first output (the
    SDF channel) is computed.
    """
    out = inputs
    last = len(layers) - 1
    for index, layer in enumerate(layers):
        if index in skip_in:
            out = torch.cat([out, inputs], dim=1) / math.sqrt(2)
        weight, bias = linear_weight(layer, weight_norm), layer.bias
        if index == last:
            return out @ weight[0] + bias[0]  # the SDF channel only
        out = nn.functional.softplus(out @ weight.T + bias, beta=beta)
    raise ValueError("an MLP needs at least one layer")
