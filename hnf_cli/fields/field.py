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
        if self.config.layout == "tcnn":
            from hnf_cli.fields.tcnn import tcnn_mlp
            self.mlp = tcnn_mlp(self.config)
            return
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

    def value_and_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Values and spatial gradients in closed form (no autograd through the points).

        The encoding's Jacobian comes in closed form (``encoding.value_and_slopes``); the MLP's
        is taken in reverse for a scalar field (the output's derivative with respect to the
        features, ``g <- g W`` layer by layer from the output, zeroed where a ReLU is off, then
        contracted with the encoding's Jacobian) and carried forward for a vector field
        (``J <- W J``). Both are ordinary differentiable ops, so the result equals
        ``torch.autograd.grad`` to float32 rounding, and a loss on the gradient needs only a
        first-order backward (which ``torch.compile`` can take).

        Reverse for a scalar field because its products have N rows, forward mode's N * m:
        measured on the default ngp field, 2^16 points, one thread, the MLP part took 0.078 s
        reverse against 0.24 s forward (eager), 0.036 s against 0.17 s (compiled).

        points : (N, m) in [-1, 1]^m. Returns values (N,) and gradients (N, m) for a scalar
        field, else (N, out_dim) and (N, out_dim, m).

        Examples
        --------
        >>> field = HybridField(FieldConfig(log2_table_size=10, levels=4, max_res=64))
        >>> x = torch.rand(5, 3) * 2 - 1
        >>> value, grad = field.value_and_gradient(x)
        >>> ad = torch.autograd.grad(field(x.requires_grad_()).sum(), x)[0]
        >>> bool(torch.allclose(grad, ad, atol=1e-6)), value.shape, grad.shape
        (True, torch.Size([5]), torch.Size([5, 3]))
        """
        # row 0 of the encoding's output: the features; row 1 + i: their derivative along x_i
        stacked = getattr(self.encoding, "value_and_slopes", None)
        if stacked is not None:
            h = stacked(points)  # (N, m + 1, C)
            z, slopes = h[:, 0], h[:, 1:]
        else:  # an encoding with only forward_with_gradient (tcnn layout)
            z, slopes = self.encoding.forward_with_gradient(points)
        if self.config.out_dim != 1:
            return self._forward_mode(z, slopes)
        # the value goes through each layer as in forward (same rounding); each layer's local
        # derivative is kept for the reverse sweep: (True, a Linear's weight) or (False, a slope)
        local: list[tuple[bool, torch.Tensor]] = []
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                local.append((True, layer.weight))
                z = layer(z)
            else:
                z, slope = _activation(layer, z)
                local.append((False, slope))
        adjoint: torch.Tensor | None = None  # d value / d (the current layer's output), (N, width)
        for is_weight, part in reversed(local):
            if adjoint is None:  # the output layer's (1, in) weight row starts the sweep
                adjoint = part.expand(z.shape[0], -1) if is_weight else part
            else:
                adjoint = adjoint @ part if is_weight else adjoint * part
        grad = (slopes * adjoint.unsqueeze(1)).sum(-1)  # (N, m, C) . (N, C)
        return z.squeeze(-1), grad

    def _forward_mode(self, z: torch.Tensor, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The MLP's values and Jacobian carried forward from the features ``z`` (N, C) and
        their derivatives ``grad`` (N, m, C): (N, out_dim), (N, out_dim, m)."""
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                z = layer(z)
                grad = grad @ layer.weight.T  # (N, m, in) @ (in, out)
            else:
                z, slope = _activation(layer, z)
                grad = grad * slope.unsqueeze(1)
        return z, grad.transpose(1, 2)

    def finest_cell(self) -> float | None:
        """Edge of the finest grid cell in the field's input frame (:mod:`hnf_cli.length_scales`).

        Native ngp / dense: level l has N_l cells across [-1, 1], so 2 / max N_l; triplane:
        ``max_res`` texels per side, max_res - 1 cells across [-1, 1]; tcnn layout: vertices
        1 / S_l apart on [0, 1] (tiny-cuda-nn's ``x S_l + 0.5``), twice that on [-1, 1] with the
        signed input map. None for a grid of a single vertex.

        >>> HybridField(FieldConfig(log2_table_size=10, levels=4, max_res=64)).finest_cell()
        0.03125
        """
        config = self.config
        if config.layout == "tcnn":
            from hnf_cli.fields.tcnn import level_scales

            scale = max(scale for scale, _ in level_scales(config))
            span = 2.0 if config.input_map == "signed" else 1.0
            return span / scale if scale > 0 else None
        cells = config.max_res - 1 if config.arch == "triplane" else max(config.resolutions())
        return 2.0 / cells if cells > 0 else None

    def grid_parameters(self) -> list[nn.Parameter]:
        return list(self.encoding.parameters())

    def mlp_parameters(self) -> list[nn.Parameter]:
        return list(self.mlp.parameters())


def _activation(layer: nn.Module, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An activation layer's output and slope at its input ``z`` (N, width): a tcnn activation's
    own derivative, or a ReLU's float mask of the units that are on (products of float and
    bool tensors take a slow path)."""
    slope = layer.derivative(z) if hasattr(layer, "derivative") else (z > 0).to(z.dtype)
    return layer(z), slope


def field_memory_bytes(config: FieldConfig) -> int:
    """Bytes of float32 weights that ``HybridField(config)`` allocates (grid tables + MLP).

    Computed from the config alone (no allocation), so any config can be sized before it
    is built.

    >>> field_memory_bytes(FieldConfig())  # the default hash grid: mostly 16 x 2^19 x 2 floats
    48816748
    """
    if config.layout == "tcnn":
        from hnf_cli.fields.tcnn import tcnn_parameter_count
        return 4 * tcnn_parameter_count(config)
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

    def value_and_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Values (original units) and gradients in the original frame (see
        :meth:`HybridField.value_and_gradient`): the scale cancels in the gradient."""
        value, grad = self.field.value_and_gradient(self.to_normalized(points))
        return value / self.scale, grad
