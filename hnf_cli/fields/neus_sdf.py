"""NeuS's ``SDFNetwork`` (Totoro97/NeuS ``models/fields.py``, from IDR), rebuilt in plain PyTorch.

What ``SDFNetwork.sdf(x)`` computes for points x of the model's frame (the unit sphere that
``cameras_sphere.npz``'s ``scale_mat`` maps onto the object):

1. ``x * scale`` (the conf's ``scale``: 1 in NeuS's DTU confs, 3 in ``thin_structure.conf``);
2. with ``multires = F > 0``, NeRF's positional encoding: ``[x, sin(2^0 x), cos(2^0 x), ...,
   sin(2^(F-1) x), cos(2^(F-1) x)]`` (frequency by frequency, sin before cos, each a block of
   the 3 axes), width ``3 + 6 F``;
3. ``n_layers + 1`` linear layers ``lin0 ..`` (weight norm: ``W = g v / |v|`` row by row, the
   ``weight_g`` / ``weight_v`` of ``torch.nn.utils.weight_norm``), Softplus(beta = 100) after
   all but the last; before each layer of ``skip_in`` the encoded input is concatenated again
   and the result divided by sqrt(2);
4. output channel 0 divided by ``scale`` is the SDF (the other ``d_out - 1`` channels are
   the colour network's features, not computed here).

hnf evaluates it at normalised points x_n: ``x = R x_n`` with ``frame_rotation`` R (the
identity unless the data's ``scale_mat`` rotates); the translation and scale of the frame are
the checkpoint's. There is no grid: :meth:`NeusSdf.finest_cell` is None (sigma keeps its fixed
default) and NeuS's normals are autodiff gradients, so there is no native numerical gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.checkpoint import ForeignLayout, settings_from_dict, settings_to_dict
from hnf_cli.fields.mlp_parts import linear, linear_shapes, softplus_skip_sdf

__all__ = ["NeusSdf", "NeusSdfConfig", "neus_parameter_shapes"]

IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class NeusSdfConfig:
    """The ``model.sdf_network`` settings of a NeuS conf that shape the SDF (saved in imported checkpoints)."""

    d_out: int = 257
    """Output channels: the SDF, then the features the colour network reads."""
    d_hidden: int = 256
    n_layers: int = 8
    skip_in: tuple[int, ...] = (4,)
    multires: int = 6
    """Frequencies of the positional encoding (0: none, the raw 3 coordinates)."""
    scale: float = 1.0
    """Input multiplied by it, SDF divided by it."""
    weight_norm: bool = True
    inside_outside: bool = False
    """Recorded only: it changes NeuS's initialisation, not how the SDF is computed."""
    softplus_beta: float = 100.0
    frame_rotation: tuple[float, ...] = IDENTITY
    """Row-major 3x3 rotation from hnf's normalised frame to the model's frame."""
    dim: int = 3
    out_dim: int = 1
    arch: str = "neus-sdf"
    layout: str = "neus"

    @property
    def grid_type(self) -> str:
        """No grid (``hnf import`` reports the grid type of every field)."""
        return "none"

    @property
    def input_width(self) -> int:
        return 3 + 6 * self.multires

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of lin0 .. lin{n_layers}, as ``SDFNetwork.__init__`` sizes them."""
        dims = [self.input_width] + [self.d_hidden] * self.n_layers + [self.d_out]
        return [(dims[layer + 1] - dims[0] if layer + 1 in self.skip_in else dims[layer + 1], dims[layer])
                for layer in range(len(dims) - 1)]

    def validated(self) -> NeusSdfConfig:
        """This config if its values are usable; else :class:`HnfUsageError` naming the key."""
        for name, low, high in (("d_out", 1, 4096), ("d_hidden", 1, 4096), ("n_layers", 0, 64),
                                ("multires", 0, 32)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise HnfUsageError(f"{name} must be an integer in {low}..{high}, got {value!r}")
        for name in ("scale", "softplus_beta"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 1e6:
                raise HnfUsageError(f"{name} must be a positive number, got {value!r}")
        if not all(isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= self.n_layers for s in self.skip_in):
            raise HnfUsageError(f"skip_in must be layer numbers in 1..n_layers ({self.n_layers}), got "
                                f"{list(self.skip_in)!r}")
        if self.skip_in and self.d_hidden <= self.input_width:
            raise HnfUsageError(f"d_hidden ({self.d_hidden}) must exceed the encoded input width "
                                f"({self.input_width}) for a skip connection")
        if not isinstance(self.weight_norm, bool) or not isinstance(self.inside_outside, bool):
            raise HnfUsageError("weight_norm and inside_outside must be booleans")
        if len(self.frame_rotation) != 9 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                    and math.isfinite(v) for v in self.frame_rotation):
            raise HnfUsageError("frame_rotation must be 9 finite numbers (a row-major 3x3 rotation)")
        if (self.dim, self.out_dim, self.arch, self.layout) != (3, 1, "neus-sdf", "neus"):
            raise HnfUsageError("a NeuS SDF is 3D with one output (dim 3, out_dim 1, arch neus-sdf, layout neus)")
        return self

    def to_dict(self) -> dict[str, Any]:
        return settings_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NeusSdfConfig:
        return settings_from_dict(cls, data)


def neus_parameter_shapes(config: NeusSdfConfig) -> dict[str, torch.Size]:
    """Weight names and shapes of :class:`NeusSdf`, as ``sdf_network_fine`` names them."""
    shapes = {}
    for layer, (fan_out, fan_in) in enumerate(config.layer_shapes()):
        shapes.update(linear_shapes(f"lin{layer}", fan_out, fan_in, config.weight_norm))
    return shapes


class NeusSdf(nn.Module):
    """NeuS's signed distance: (N, 3) normalised points -> (N,) (module doc)."""

    def __init__(self, config: NeusSdfConfig):
        super().__init__()
        self.config = config.validated()
        for layer, (fan_out, fan_in) in enumerate(config.layer_shapes()):
            setattr(self, f"lin{layer}", linear(fan_out, fan_in, config.weight_norm))
        self.register_buffer("rotation", torch.tensor(config.frame_rotation, dtype=torch.float32).reshape(3, 3),
                             persistent=False)
        self.register_buffer("frequencies", 2.0 ** torch.arange(config.multires, dtype=torch.float32),
                             persistent=False)

    def finest_cell(self) -> None:
        """No grid: None (the callers keep the fixed default sigma)."""
        return None

    def native_gradient(self) -> None:
        """NeuS's normals are autodiff gradients: no numerical gradient of its own."""
        return None

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3) scaled model points -> (N, 3 + 6 multires): x, then sin and cos per frequency."""
        pieces = [x]
        for frequency in self.frequencies:
            pieces += [torch.sin(x * frequency), torch.cos(x * frequency)]
        return torch.cat(pieces, dim=-1)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = points.to(torch.float32) @ self.rotation.T  # the model's frame
        inputs = self.encode(x * self.config.scale)
        layers = [getattr(self, f"lin{layer}") for layer in range(len(self.config.layer_shapes()))]
        sdf = softplus_skip_sdf(inputs, layers, self.config.weight_norm, self.config.skip_in, self.config.softplus_beta)
        return sdf / self.config.scale


def _describe(config: NeusSdfConfig) -> str:
    return (f"NeuS SDF (MLP {config.n_layers} x {config.d_hidden}, positional encoding {config.multires} "
            f"frequencies, scale {config.scale:g})")


LAYOUT = ForeignLayout(NeusSdfConfig, NeusSdf, neus_parameter_shapes, _describe)
"""How a checkpoint holds this network (``config["layout"]``, :data:`hnf_cli.fields.checkpoint.FOREIGN_LAYOUTS`)."""
