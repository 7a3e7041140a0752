"""The low-variance samplers of issue 32 and the defaults chosen from them.

Antithetic and spherical designs: exact pairs, unit variance, the same offsets whatever the
chunking or the first index; the default (sampler, k) of each fit, and that the files and
reports record it; the paper's ``--sampler iid --k 256`` still gives exactly the old output.
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.methods import FIT_SAMPLES, OperatorOptions, fit_samples
from hnf_cli.operators import make_sampler, polyfit_gradient
from hnf_cli.operators.sampling import SYMMETRIC_SAMPLERS, spherical_design
from tests.conftest import run_cli
from tests.reliability_support import tiny_field


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_field(tmp_path_factory)


@pytest.mark.parametrize("name", SYMMETRIC_SAMPLERS)
def test_symmetric_designs_are_exact_pairs_of_unit_variance(name):
    z = make_sampler(name, 64, 3, seed=4)(0, 3000)
    assert torch.equal(z[:, :32], -z[:, 32:]) if name != "spherical" else torch.allclose(
        z.sum(dim=1), torch.zeros(3000, 3, dtype=torch.float64), atol=1e-12)
    second = torch.einsum("nki,nkj->ij", z, z) / (z.shape[0] * z.shape[1])
    assert torch.allclose(second, torch.eye(3, dtype=torch.float64), atol=0.02)
    with pytest.raises(HnfUsageError, match="k must be even"):
        make_sampler(name, 63, 3, seed=0)


@pytest.mark.parametrize("name", SYMMETRIC_SAMPLERS)
def test_symmetric_designs_do_not_depend_on_chunks_or_first_index(name):
    whole = make_sampler(name, 16, 3, seed=9)(0, 40000)  # spans two seed blocks of 2^18 / 16 queries
    sampler = make_sampler(name, 16, 3, seed=9)
    assert torch.equal(torch.cat([sampler(0, 17000), sampler(17000, 40000)]), whole)
    assert torch.equal(make_sampler(name, 16, 3, seed=9, first_index=16380)(0, 20), whole[16380:16400])


def test_the_spherical_design_is_antipodal_with_unit_variance():
    for m in (2, 3, 4):
        d = spherical_design(32, m)
        assert torch.allclose(d[:16], -d[16:])
        assert abs(float((d**2).mean()) - 1.0) < 1e-12


def test_defaults_by_fit_and_the_papers_samples_one_option_away():
    assert fit_samples("linear") == ("sobol-antithetic", 128) == FIT_SAMPLES["linear"]
    assert fit_samples("quadratic") == ("sobol", 256)
    assert fit_samples("linear", k=65) == ("sobol", 65)  # pairs need an even k
    assert fit_samples("linear", "iid", 256) == ("iid", 256)
    assert OperatorOptions().resolved().k == 128 and OperatorOptions(degree=2).resolved().sampler == "sobol"
    assert OperatorOptions(method="gad").resolved() == OperatorOptions(method="gad", sampler="sobol", k=256)


def test_commands_record_the_samples_they_used(tiny, tmp_path, capsys):
    code, out, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "-o", tmp_path / "n.h5", "--json",
                              "-q"], capsys)
    assert code == 0, err
    assert (json.loads(out)["settings"]["sampler"], json.loads(out)["settings"]["k"]) == ("sobol-antithetic", 128)
    with h5py.File(tmp_path / "n.h5") as f:
        assert (f.attrs["sampler"], int(f.attrs["k"])) == ("sobol-antithetic", 128)
    code, out, err = run_cli(["curvature", tiny.checkpoint, "--points", tiny.points, "-o", tmp_path / "c.h5",
                              "--json", "-q"], capsys)
    assert code == 0, err
    assert (json.loads(out)["settings"]["sampler"], json.loads(out)["settings"]["k"]) == ("sobol", 256)


def test_the_papers_samples_give_the_old_default_output(tiny, tmp_path, capsys):
    """--sampler iid --k 256 is the fit every command ran before issue 32, value for value."""
    from hnf_cli.fields.checkpoint import load_checkpoint

    code, _, err = run_cli(["normals", tiny.checkpoint, "--points", tiny.points, "--sampler", "iid", "--k", "256",
                            "-o", tmp_path / "paper.h5", "-q"], capsys)
    assert code == 0, err
    ckpt = load_checkpoint(tiny.checkpoint)
    pts = torch.from_numpy((np.load(tiny.points) - np.asarray(ckpt.center)) * ckpt.scale).float()
    old = torch.nn.functional.normalize(polyfit_gradient(ckpt.field, pts, sigma=1e-2, k=256, sampler="iid", seed=0),
                                        dim=-1)
    with h5py.File(tmp_path / "paper.h5") as f:
        np.testing.assert_array_equal(f["normals"][:], old.double().numpy())
        assert (f.attrs["sampler"], int(f.attrs["k"])) == ("iid", 256)
