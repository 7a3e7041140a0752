"""A hybrid neural field: feature-grid encoding followed by a small ReLU MLP."""

from __future__ import annotations

import torch
from torch import nn

from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.encodings import build_encoding, grid_tables


class HybridField(nn.Module):
    """Hybrid neural field over the normalised cube [-1, 1]^m.

    ``forward`` maps points (N, m) to values (N,) for a scalar field (``out_dim == 1``),
    else (N, out_dim).
    """

    def __init__(self, config: FieldConfig):
        super().__init__()
        self.config = config.validated()
        self.encoding = build_encoding(self.config)
        layers: list[nn.Module] = []
        width = self.config.encoding_width
        for _ in range(self.config.layers):
            layers += [nn.Linear(width, self.config.hidden), nn.ReLU()]
            width = self.config.hidden
        layers.append(nn.Linear(width, self.config.out_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        out = self.mlp(self.encoding(points))
        return out.squeeze(-1) if self.config.out_dim == 1 else out

    def grid_parameters(self) -> list[nn.Parameter]:
        return list(self.encoding.parameters())

    def mlp_parameters(self) -> list[nn.Parameter]:
        return list(self.mlp.parameters())


def field_memory_bytes(config: FieldConfig) -> int:
    """Bytes of float32 weights that ``HybridField(config)`` allocates (grid tables + MLP).

    Computed from the config alone (no allocation), so any config can be sized before it
    is built.

    >>> field_memory_bytes(FieldConfig())  # the default hash grid: mostly 16 x 2^19 x 2 floats
    48816748
    """
    grid = sum(rows for rows, _ in grid_tables(config)) * config.features
    widths = [config.encoding_width] + [config.hidden] * config.layers + [config.out_dim]
    mlp = sum(fan_in * fan_out + fan_out for fan_in, fan_out in zip(widths[:-1], widths[1:]))
    return 4 * (grid + mlp)


def parameter_shapes(config: FieldConfig) -> dict[str, torch.Size]:
    """Name -> shape of every weight of ``HybridField(config)``, built on the ``meta``
    device (shapes only, no storage). Size the config with :func:`field_memory_bytes` first.

    >>> parameter_shapes(FieldConfig(arch="dense", levels=1, min_res=4, max_res=4))["encoding.tables.0"]
    torch.Size([125, 2])
    """
    with torch.device("meta"):
        module = HybridField(config)
    return {name: value.shape for name, value in module.state_dict().items()}


class NormalizedField(nn.Module):
    """A field expressed in the original (mesh) frame.

    With x_n = (x - center) * scale, returns ``field(x_n) / scale``: a signed distance in
    the original units, whose gradient w.r.t. x equals the normalised field's gradient.
    """

    def __init__(self, field: HybridField, center: torch.Tensor, scale: float):
        super().__init__()
        self.field = field
        self.register_buffer("center", center.to(torch.float32))
        self.scale = float(scale)

    def to_normalized(self, points: torch.Tensor) -> torch.Tensor:
        return (points - self.center.to(points.dtype)) * self.scale

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.field(self.to_normalized(points)) / self.scale
