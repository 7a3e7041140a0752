"""A hybrid neural field: feature-grid encoding followed by a small ReLU MLP."""

from __future__ import annotations

import torch
from torch import nn

from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.encodings import build_encoding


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
