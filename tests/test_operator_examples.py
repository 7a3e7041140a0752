"""The public operators' docstrings carry an ``Examples`` block, and it runs (doctest).

Found through the public namespace ``hnf_cli.operators`` (not module paths), so the check
follows the operators wherever they live. Each block is run with empty globals: it must
import what it uses, as a reader copying it would.
"""

from __future__ import annotations

import doctest
import io

import pytest

import hnf_cli.operators as ops

# exported but not operators: the chunking engine, a validator, a result type, constants
NOT_OPERATORS = {"check_points", "chunk_size", "run_chunked", "Derivatives",
                 "CURVATURE_METHODS", "CURVATURE_QUANTITIES", "GRADIENT_METHODS", "METHODS", "SAMPLERS"}
# imported by hnf_cli.operators for the dispatchers but missing from its __all__
ALSO_PUBLIC = {"stochastic_finite_difference_gradient"}
OPERATORS = sorted((set(ops.__all__) - NOT_OPERATORS) | ALSO_PUBLIC)


def test_the_operator_list_is_not_empty():
    assert {"polyfit_gradient", "autodiff_gradient", "finite_difference_gradient", "mean_curvature",
            "gradient", "curvature"} <= set(OPERATORS)


@pytest.mark.parametrize("name", OPERATORS)
def test_operator_examples_run(name: str):
    obj = getattr(ops, name)
    assert "Examples\n" in (obj.__doc__ or ""), f"{name}'s docstring has no Examples block"
    tests = doctest.DocTestFinder(recurse=False).find(obj, name, globs={})
    assert sum(len(t.examples) for t in tests) >= 2, f"{name}'s Examples block has (almost) no examples"
    out = io.StringIO()
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    for t in tests:
        runner.run(t, out=out.write)
    assert runner.failures == 0, out.getvalue()
