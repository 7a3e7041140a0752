"""The automatic ``--compile``: each graph is compiled only when its own work repays the
compilation ahead (cold or warm), reports say what was decided, and one graph serves every
batch size (no recompiles)."""

from __future__ import annotations

import pytest
import torch

from hnf_cli.fields import compile_policy, compiled
from hnf_cli.fields.compile_policy import (
    COLD_COMPILE_SECONDS,
    COMPILED_SPEEDUP,
    MARGIN,
    OPERATOR_COST,
    WARM_COMPILE_SECONDS,
    eager_seconds_per_evaluation,
    graph_key,
    plan_graphs,
    plan_training,
    record_compiled,
)
from hnf_cli.fields.field import HybridField
from hnf_cli.jobs.common import compile_report, is_compiled, maybe_compiled, operator_work
from tests.conftest import compile_test_config, small_config


@pytest.fixture
def field() -> HybridField:
    torch.manual_seed(0)
    return HybridField(compile_test_config()).eval().requires_grad_(False)


@pytest.fixture(autouse=True)
def fresh_cache(tmp_path, monkeypatch):
    """An empty registry (no graph compiled here yet) and a compiler that is found."""
    monkeypatch.setattr(compile_policy, "registry_path", lambda: tmp_path / "hnf-compiled-graphs.json")
    monkeypatch.setattr(compiled, "compiler_available", lambda: True)


SECONDS_PER_EVALUATION = 3e-6
"""The probe's result in the tests that weigh work against it: pinned, since the probe timed
twice on a loaded machine (another xdist worker beside it) can differ by more than a test's margin."""


@pytest.fixture
def pinned_probe(monkeypatch):
    monkeypatch.setattr(compile_policy, "eager_seconds_per_evaluation", lambda *args: SECONDS_PER_EVALUATION)


def _evaluations_for(field, graph: str, seconds: float) -> int:
    """Evaluations of ``graph`` that take about ``seconds`` eager in an operator (pinned probe)."""
    return int(seconds / (SECONDS_PER_EVALUATION * OPERATOR_COST[graph]))


def test_the_probe_times_the_field_itself(field):
    small = eager_seconds_per_evaluation(field, "forward", "cpu")
    large = eager_seconds_per_evaluation(HybridField(small_config("ngp")).eval().requires_grad_(False), "gradient",
                                         "cpu")
    assert 0 < small < 1e-3 and 0 < large < 1e-3


def _break_even(graph: str, cache_seconds: float) -> float:
    """Eager seconds at which compiling with ``cache_seconds`` ahead starts to pay."""
    return MARGIN * cache_seconds / (1 - 1 / COMPILED_SPEEDUP[graph])


def test_small_work_stays_eager_and_huge_work_compiles(field, pinned_probe):
    small = _evaluations_for(field, "forward", 0.1 * _break_even("forward", COLD_COMPILE_SECONDS["forward"]))
    huge = _evaluations_for(field, "forward", 10 * _break_even("forward", COLD_COMPILE_SECONDS["forward"]))
    plans = plan_graphs(field, {"forward": small, "gradient": 0}, "cpu")
    assert not plans["forward"].compile and plans["forward"].cache == "cold"
    assert not plans["gradient"].compile and plans["gradient"].reason == "not used by this job"
    assert plan_graphs(field, {"forward": huge}, "cpu")["forward"].compile


def test_work_smaller_than_its_timing_is_not_timed(field, monkeypatch):
    def no_probe(*args):
        raise AssertionError("probed")
    monkeypatch.setattr(compile_policy, "eager_seconds_per_evaluation", no_probe)
    monkeypatch.setattr(compiled, "compiler_available", no_probe)
    plan = plan_graphs(field, {"forward": 3 * compile_policy.PROBE_POINTS}, "cpu")["forward"]
    assert not plan.compile and plan.reason == "less work than timing it: eager"
    with pytest.raises(AssertionError, match="probed"):
        plan_graphs(field, {"forward": 3 * compile_policy.PROBE_POINTS + 1}, "cpu")


def test_a_graph_compiled_here_before_is_weighed_at_its_warm_cost(field, pinned_probe):
    # between the warm and the cold break-even: eager on a fresh machine, compiled once cached
    between = (_break_even("forward", WARM_COMPILE_SECONDS["forward"]) *
               _break_even("forward", COLD_COMPILE_SECONDS["forward"])) ** 0.5
    work = {"forward": _evaluations_for(field, "forward", between)}
    cold = plan_graphs(field, work, "cpu")["forward"]
    record_compiled(graph_key(field, "forward", "cpu"), 42.0)
    warm = plan_graphs(field, work, "cpu")["forward"]
    assert (cold.cache, cold.compile, cold.compile_seconds) == ("cold", False, COLD_COMPILE_SECONDS["forward"])
    assert (warm.cache, warm.compile, warm.compile_seconds) == ("warm", True, WARM_COMPILE_SECONDS["forward"])
    # the registry is keyed by graph: the gradient graph of the same field is still cold
    assert plan_graphs(field, {"gradient": 10**6}, "cpu")["gradient"].cache == "cold"


def test_graph_keys_tell_fields_graphs_and_devices_apart(field):
    other = HybridField(small_config("dense"))
    keys = {graph_key(field, "forward", "cpu"), graph_key(field, "gradient", "cpu"),
            graph_key(other, "forward", "cpu"), graph_key(field, "forward", "cuda:0")}
    assert len(keys) == 4 and graph_key(field, "forward", "cpu") == graph_key(field, "forward", "cpu")


def test_without_a_compiler_nothing_is_compiled(field, monkeypatch):
    monkeypatch.setattr(compiled, "compiler_available", lambda: False)
    plan = plan_graphs(field, {"forward": 10**12}, "cpu")["forward"]
    assert not plan.compile and plan.reason == "no working C++ compiler"
    assert plan_training(field, 1.0, 10**6, "cpu").reason == "no working C++ compiler"


def test_training_is_planned_from_the_timed_steps(field):
    cold = COLD_COMPILE_SECONDS["training"]
    steps = 1000
    assert not plan_training(field, 0.01, steps, "cpu").compile  # 10 s of steps cannot repay minutes
    assert plan_training(field, 10 * _break_even("training", cold) / steps, steps, "cpu").compile
    assert plan_training(field, 1.0, 0, "cpu").reason == "no steps left"


def test_maybe_compiled_follows_the_flags_and_the_plans(field):
    assert maybe_compiled(field, False, {"forward": 10**12}) is field
    forced = maybe_compiled(field, True, {"forward": 10})
    assert forced.graphs == {"forward", "gradient"} and compile_report(forced)["forward"]["reason"] == "--compile"
    auto = maybe_compiled(field, None, {"forward": 10**6, "gradient": 10**6})
    assert auto.graphs == set() and not is_compiled(auto)
    report = compile_report(auto)
    assert set(report) == {"forward", "gradient"} and not report["forward"]["compiled"]
    assert report["forward"]["cache"] == "cold" and "cold compilation" in report["forward"]["reason"]
    assert compile_report(field) == {}


def test_operator_work_puts_each_method_on_its_graph():
    assert operator_work("ad", 100, k=1) == {"gradient": 100}
    assert operator_work("polyfit", 100, k=128) == {"forward": 12800}
    assert set(operator_work("ad", 100, k=1, curvature=True)) == {"forward"}  # curvature AD: double backward, eager


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")
def test_varying_batch_sizes_compile_each_graph_once(field, monkeypatch):
    """Shrinking ray sets and last chunks hit one dynamic graph: after the first call of each
    graph a recompile would raise (``set_stance("fail_on_recompile")``) and show as a fallback."""
    monkeypatch.setattr(compile_policy, "record_compiled", lambda key, seconds: None)
    wrapped = maybe_compiled(field, True, {"forward": 1, "gradient": 1})
    generator = torch.Generator().manual_seed(0)

    def check(n: int) -> None:
        x = torch.rand(n, 3, generator=generator) * 1.8 - 0.9
        torch.testing.assert_close(wrapped(x), field(x), rtol=1e-5, atol=1e-6)
        _, gradient = wrapped.no_grad_value_and_gradient(x)
        torch.testing.assert_close(gradient, field.value_and_gradient(x)[1], rtol=1e-4, atol=1e-5)

    with torch.no_grad():
        check(4096)  # compiles both graphs
        with torch.compiler.set_stance("fail_on_recompile"):
            for n in (4095, 1000, 517, 33, 2):
                check(n)
    if wrapped.fallback_reason is not None and "ecompil" not in wrapped.fallback_reason:
        pytest.skip(f"torch.compile is unavailable here: {wrapped.fallback_reason}")
    assert wrapped.fallback_reason is None
    assert set(wrapped.compile_seconds) == {"forward", "gradient"}
    report = compile_report(wrapped)
    # a graph another test compiled in this process comes from torch's in-memory caches in
    # milliseconds, which the report rounds to 0.0: check the unrounded seconds
    assert report["forward"]["compiled"] and "compile_seconds_measured" in report["forward"]
    assert wrapped.compile_seconds["forward"] > 0
