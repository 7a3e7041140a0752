"""A straightforward reference hybrid field, for speed comparisons only.

One Python loop per level; each level builds its 2^d corner offsets, hashes them with
per-corner products, weights them with ``torch.where(...).prod``, and sums. Training
uses plain (non-fused, non-foreach) Adam over every table entry. It computes the same
function as :class:`hnf_cli.fields.HybridField` given the same weights (checked by the
benchmark before timing).
"""

from __future__ import annotations

import itertools

import torch
from torch import nn

from hnf_cli.fields.config import FieldConfig
from hnf_cli.fields.encodings import HASH_PRIMES


class ReferenceField(nn.Module):
    def __init__(self, config: FieldConfig):
        super().__init__()
        self.config = config
        self.d = config.dim
        if config.arch == "triplane":
            self.levels = [(config.max_res - 1, None, axes) for axes in
                           (((0, 1), (1, 2), (0, 2)) if config.dim == 3 else ((0, 1),))]
            rows = [config.max_res**2] * len(self.levels)
        else:
            size = 2**config.log2_table_size
            self.levels = []
            rows = []
            for res in config.resolutions():
                hashed = config.arch == "ngp" and (res + 1) ** config.dim > size
                self.levels.append((res, size if hashed else None, tuple(range(config.dim))))
                rows.append(size if hashed else (res + 1) ** config.dim)
        self.tables = nn.ParameterList([nn.Parameter(torch.zeros(r, config.features)) for r in rows])
        width = config.features if config.arch == "triplane" else config.levels * config.features
        layers: list[nn.Module] = []
        for _ in range(config.layers):
            layers += [nn.Linear(width, config.hidden), nn.ReLU()]
            width = config.hidden
        layers.append(nn.Linear(width, config.out_dim))
        self.mlp = nn.Sequential(*layers)

    def _level(self, x: torch.Tensor, table: torch.Tensor, res: int, size: int | None) -> torch.Tensor:
        d = x.shape[1]
        offsets = torch.tensor(list(itertools.product((0, 1), repeat=d)), device=x.device).flip(-1)  # bit 0 = axis 0
        pos = (x + 1) / 2 * res
        low = torch.floor(pos).clamp(0, res - 1)
        frac = pos - low
        corners = low.long()[:, None, :] + offsets[None]  # (N, 2^d, d)
        if size is None:
            stride = torch.tensor([(res + 1) ** i for i in range(d)], device=x.device)
            index = (corners * stride).sum(-1)
        else:
            hashed = corners * torch.tensor(HASH_PRIMES[:d], device=x.device)
            index = hashed[..., 0]
            for i in range(1, d):
                index = index ^ hashed[..., i]
            index = index & (size - 1)
        weights = torch.where(offsets[None].bool(), frac[:, None, :], 1 - frac[:, None, :]).prod(-1)
        return (table[index] * weights[..., None]).sum(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = [self._level(x[:, list(axes)], table, res, size)
                 for table, (res, size, axes) in zip(self.tables, self.levels)]
        enc = sum(feats) if self.config.arch == "triplane" else torch.cat(feats, -1)
        return self.mlp(enc).squeeze(-1)

    def load_from(self, field: nn.Module) -> ReferenceField:
        """Copy the weights of an hnf HybridField with the same config."""
        tables = list(field.encoding.parameters())
        for mine, theirs in zip(self.tables, tables):
            mine.data.copy_(theirs.data)
        self.mlp.load_state_dict(field.mlp.state_dict())
        return self
