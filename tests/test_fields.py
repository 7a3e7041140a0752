"""Encodings and fields: interpolation, hashing, double backward, all architectures."""

from __future__ import annotations

import math

import pytest
import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.config import ARCHITECTURES, FieldConfig
from hnf_cli.fields.encodings import HASH_PRIMES, MultiResolutionGrid, corner_indices, interpolate_grid
from hnf_cli.fields.field import HybridField
from tests.conftest import small_config


def test_paper_resolutions_and_dense_levels():
    cfg = FieldConfig.preset("ngp")
    res = cfg.resolutions()
    assert res[0] == 16 and res[-1] == 2048 and len(res) == 16
    growth = math.exp((math.log(2048) - math.log(16)) / 15)
    assert abs(growth - 1.3819) < 1e-4
    assert res[5] == math.floor(16 * growth**5)
    grid = MultiResolutionGrid(cfg)
    # levels whose (N+1)^3 fits in T = 2^19 are dense: 16, 22, 30, 42, 58; 80 is hashed (81^3 > 2^19)
    assert [size is None for size in grid.table_sizes[:6]] == [True] * 5 + [False]
    assert grid.tables[0].shape == (17**3, 2) and grid.tables[5].shape == (2**19, 2)


def test_dense_level_reproduces_trilinear_interpolation():
    res = 3
    table = torch.randn((res + 1) ** 3, 2, dtype=torch.float64)
    values = table.reshape(res + 1, res + 1, res + 1, 2)  # indexed [z, y, x]
    pts = torch.rand(200, 3, dtype=torch.float64) * 2 - 1
    got = interpolate_grid(table, pts, res, None)
    p = (pts + 1) / 2 * res
    i0 = p.floor().clamp(0, res - 1).long()
    f = p - i0
    expected = torch.zeros(200, 2, dtype=torch.float64)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                     * (f[:, 2] if dz else 1 - f[:, 2]))
                expected += w[:, None] * values[i0[:, 2] + dz, i0[:, 1] + dy, i0[:, 0] + dx]
    torch.testing.assert_close(got, expected)
    # at grid vertices the interpolant equals the stored value exactly
    vertex = torch.tensor([[2, 1, 0]], dtype=torch.float64)
    at = interpolate_grid(table, vertex / res * 2 - 1, res, None)
    torch.testing.assert_close(at[0], values[0, 1, 2])


def test_hash_indices_follow_the_formula():
    table_size = 2**19
    corner = torch.tensor([[0, 0, 0], [5, 7, 11], [2047, 1999, 1024], [123, 0, 2048]])
    index = corner_indices(corner.T, 2048, table_size)  # axis-major in, (8, N) out
    for row, (x, y, z) in enumerate(corner.tolist()):
        for c in range(8):
            bx, by, bz = c & 1, (c >> 1) & 1, (c >> 2) & 1
            h = ((x + bx) * HASH_PRIMES[0]) ^ ((y + by) * HASH_PRIMES[1]) ^ ((z + bz) * HASH_PRIMES[2])
            assert index[c, row].item() == (h % 2**32) % table_size


@pytest.mark.parametrize("arch", ARCHITECTURES)
@pytest.mark.parametrize("dim", [2, 3])
def test_field_shapes(arch, dim):
    field = HybridField(small_config(arch, dim))
    out = field(torch.rand(17, dim) * 2 - 1)
    assert out.shape == (17,)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_second_derivative_nonzero_and_matches_fd_of_first(arch):
    torch.manual_seed(0)
    field = HybridField(small_config(arch)).double()
    for p in field.encoding.parameters():
        p.data.uniform_(-1, 1)  # large features so that the field is far from flat
    x = (torch.rand(8, 3, dtype=torch.float64) * 1.6 - 0.8)

    def grad_at(pts, create_graph=False):
        pts = pts.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(field(pts).sum(), pts, create_graph=create_graph)
        return pts, g

    pts, g = grad_at(x, create_graph=True)
    # d/dy of df/dx: mixed derivatives are non-zero for multilinear interpolation
    (h_xy,) = torch.autograd.grad(g[:, 0].sum(), pts)
    assert h_xy[:, 1].abs().max() > 1e-6
    eps = 1e-6
    e_y = torch.tensor([0.0, eps, 0.0], dtype=torch.float64)
    fd = (grad_at(x + e_y)[1][:, 0] - grad_at(x - e_y)[1][:, 0]) / (2 * eps)
    torch.testing.assert_close(h_xy[:, 1], fd, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_double_backward_reaches_parameters(arch):
    field = HybridField(small_config(arch))
    x = (torch.rand(32, 3) * 2 - 1).requires_grad_(True)
    (g,) = torch.autograd.grad(field(x).sum(), x, create_graph=True)
    loss = (g.norm(dim=-1) - 1).pow(2).mean()
    loss.backward()
    grads = [p.grad for p in field.encoding.parameters()]
    assert all(gr is not None for gr in grads) and any(gr.abs().sum() > 0 for gr in grads)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_cuda_double_backward(arch):
    field = HybridField(small_config(arch)).cuda()
    x = (torch.rand(32, 3, device="cuda") * 2 - 1).requires_grad_(True)
    (g,) = torch.autograd.grad(field(x).sum(), x, create_graph=True)
    g.pow(2).sum().backward()
    assert field.mlp[0].weight.grad is not None


def test_config_validation():
    with pytest.raises(HnfUsageError, match="unknown architecture"):
        FieldConfig.preset("siren")
    with pytest.raises(HnfUsageError, match="dimension"):
        FieldConfig.preset("ngp", dim=4)
    with pytest.raises(HnfUsageError, match="unknown keys"):
        FieldConfig.from_dict({**FieldConfig().to_dict(), "wings": 2})
    assert FieldConfig.from_dict(FieldConfig().to_dict()) == FieldConfig()


def _sphere_sdf(x: torch.Tensor) -> torch.Tensor:
    return x.norm(dim=-1) - 0.5


def test_level_set_sampling_reaches_large_counts():
    """Many more points than 20 candidate batches yield (the `hnf normals --n 65536`
    failure on the bunny): the search goes on while the surface keeps yielding."""
    from hnf_cli.geometry.level_set import sample_zero_level_set

    # a sphere of radius 0.5 yields ~1.6% of 1024 candidates per batch: 2000 points need ~125 batches
    pts = sample_zero_level_set(_sphere_sdf, 2000, batch=1024, seed=3)
    assert pts.shape == (2000, 3)
    assert float((pts.norm(dim=-1) - 0.5).abs().max()) < 1e-4
    again = sample_zero_level_set(_sphere_sdf, 2000, batch=1024, seed=3)
    assert torch.equal(pts, again)


def test_level_set_sampling_refuses_a_field_without_surface():
    from hnf_cli.errors import HnfError
    from hnf_cli.geometry.level_set import sample_zero_level_set

    with pytest.raises(HnfError, match="zero level set"):
        sample_zero_level_set(lambda x: x.norm(dim=-1) + 1.0, 10, batch=256)
