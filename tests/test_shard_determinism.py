"""Per-query determinism: a slice of the queries given its global ``first_index`` draws the
samples the whole run draws, so chunks, shards and Dask tasks reproduce one run bit for bit."""

from __future__ import annotations

import pytest
import torch

from hnf_cli.fields.field import HybridField
from hnf_cli.operators import curvature, gradient, make_sampler
from tests.conftest import small_config


@pytest.fixture(scope="module")
def field_and_points():
    torch.manual_seed(0)
    return HybridField(small_config("ngp")), torch.rand(300, 3) * 2 - 1


def test_sampler_first_index_is_a_global_offset():
    whole = make_sampler("iid", 8, 3, seed=5)(0, 40)
    assert torch.equal(make_sampler("iid", 8, 3, seed=5, first_index=25)(0, 15), whole[25:])
    assert torch.equal(make_sampler("sobol", 8, 3, seed=5, first_index=3)(2, 9),
                       make_sampler("sobol", 8, 3, seed=5)(5, 12))


@pytest.mark.parametrize("method,kw", [("polyfit", dict(sigma=1e-2, k=64)), ("gad", dict(sigma=1e-2, k=16)),
                                       ("sfd", dict(h=1e-2, samples=4))])
def test_stochastic_gradients_do_not_depend_on_chunks_or_slices(field_and_points, method, kw):
    field, p = field_and_points
    whole = gradient(field, p, method, **kw)
    for chunk in (7, 64):
        assert torch.equal(gradient(field, p, method, chunk=chunk, **kw), whole)
    parts = [gradient(field, p[a:b], method, first_index=a, **kw) for a, b in ((0, 100), (100, 250), (250, 300))]
    assert torch.equal(torch.cat(parts), whole)
    # without first_index a slice draws the samples of queries 0.., i.e. other samples
    assert not torch.equal(gradient(field, p[100:250], method, **kw), whole[100:250])


def test_curvature_slices_reproduce_the_whole_run(field_and_points):
    field, p = field_and_points
    values, g = curvature(field, p, "mean", sigma=1e-2, k=64)
    parts = [curvature(field, p[a:b], "mean", sigma=1e-2, k=64, first_index=a, chunk=13) for a, b in ((0, 150),
                                                                                                       (150, 300))]
    assert torch.equal(torch.cat([v for v, _ in parts]), values)
    assert torch.equal(torch.cat([x for _, x in parts]), g)
