"""benchmarks/summary.py assembles the `make bench` report from synthetic result files (no timings)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SUMMARY = Path(__file__).resolve().parents[1] / "benchmarks" / "summary.py"


@pytest.fixture(scope="module")
def summary():
    spec = importlib.util.spec_from_file_location("bench_summary", SUMMARY)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _versus(speedup: float, holds: bool, metric: str) -> dict:
    return {"names": {"reference": "reference iid k=256", "hnf_iid": "hnf iid k=256", "hnf_fast": "hnf sobol k=64"},
            "speedup": speedup, "field_speedup": 2.0, "sample_speedup": speedup / 2, "claim_holds_accuracy": holds,
            f"reference_{metric}": 0.85, f"chosen_{metric}": 0.84, "queries": 4096}


def _write(results: Path) -> None:
    results.mkdir(parents=True, exist_ok=True)
    ngp = {"arch": "ngp", "points": 16384, "eval_ratio": 1.5, "steps_per_s": 12.0, "ref_steps_per_s": 3.0,
           "step_ratio": 4.0, "ft_steps_per_s": 3.0, "ref_ft_steps_per_s": 2.0, "ft_ratio": 1.5}
    (results / "fields.json").write_text(json.dumps({"meta": {"date": "d", "threads": 2}, "rows": [ngp]}))
    speed = {"meta": {"date": "d", "threads": 2},
             "fit_overhead": {"rows": [{"sampler": "iid", "ratio": 1.10, "ratio_from_overhead": 1.02},
                                       {"sampler": "shared", "ratio": 1.20, "ratio_from_overhead": 1.01}]},
             "versus_reference": _versus(6.0, True, "ang_deg"),
             "curvature_versus_reference": _versus(6.0, False, "rre_mean")}
    (results / "operator_speed.json").write_text(json.dumps(speed))
    samples = {"meta": {"date": "d", "threads": 2, "points": 8192, "seeds": [0, 1, 2], "ks": [16, 64, 256],
                        "plot": str(results / "samples.png")},
               "analysis": {"reference_ang_deg": 0.85, "per_sampler": {"iid": {"k_min": 256},
                                                                      "sobol": {"k_min": 64}, "shared": {"k_min": 64}}}}
    (results / "samples.json").write_text(json.dumps(samples))
    (results / "samples.png").write_bytes(b"\x89PNG")
    runs = [{"n": 2**14, "budget_mb": 512, "working_mb": 200, "peak_mb": 500},
            {"n": 2**22, "budget_mb": 512, "working_mb": 210, "peak_mb": 650}]
    memory = {"meta": {"date": "d", "threads": 2, "operator_label": "polyfit shared k=16", "quick": True},
              "runs": runs, "analysis": {"small_n": 2**14, "large_n": 2**22, "peak_ratio": 1.3,
                                         "peak_ratio_without_io": 1.02, "same_within_tolerance": False,
                                         "all_under_budget": True}}
    (results / "memory.json").write_text(json.dumps(memory))
    (results / "samples.md").write_text("SAMPLES DETAIL TABLE\n")


def test_targets_from_synthetic_inputs(summary, tmp_path):
    _write(tmp_path)
    report = summary.build(tmp_path)
    met = {r["target"].split(":")[0]: r["met"] for r in report["targets"]}
    assert met["Training step, ngp, 2^14 points"] == "yes"
    assert met["Fine-tuning (double-backward) step, ngp, 2^14 points"] == "NO"
    assert met["Normals at the accuracy of the authors' set-up (reference field, iid k = 256, per-query least "
               "squares)"] == "yes"
    # fast enough but the accuracy criterion failed: not met
    assert met["Mean curvature at the accuracy of the authors' set-up (reference field, iid k = 256, per-query "
               "least squares)"] == "NO"
    assert met["Polynomial fit within 1.15x of the k field evaluations it needs (k = 256)"] == "NO"
    assert met["Samples"] == "yes"
    assert met["Accuracy-versus-k curve as a plot"] == "yes"
    memory = [r for r in report["targets"] if r["source"] == "memory.json"]
    assert [r["met"] for r in memory] == ["yes", "NO"]
    assert all("[smoke run]" in r["measured"] for r in memory)
    assert "1.02" in memory[1]["note"]


def test_missing_inputs_are_not_run(summary, tmp_path):
    _write(tmp_path)
    report = summary.build(tmp_path)
    e2e = next(r for r in report["targets"] if r["source"] == "end_to_end.json")
    assert e2e["measured"] == e2e["met"] == "not run"
    gpu = report["targets"][-1]
    assert gpu["met"] == "not run" and "no GPU" in gpu["note"]
    inputs = {r["file"]: r["date"] for r in report["inputs"]}
    assert inputs["end_to_end.json"] == inputs["operator_accuracy.json"] == "not run"
    assert inputs["fields.json"] == "d"


def test_empty_results_folder(summary, tmp_path):
    report = summary.build(tmp_path)
    assert {r["met"] for r in report["targets"]} == {"not run"}
    assert report["counts"]["not run"] == len(report["targets"])


def test_end_to_end_row_and_markdown(summary, tmp_path):
    _write(tmp_path)
    e2e = {"meta": {"date": "d", "quick": False}, "total_wall_seconds": 300.0,
           "steps": [{"name": "train", "wall_seconds": 160.0, "breakdown": {"training steps": 140.0, "other": 20.0}},
                     {"name": "normals", "wall_seconds": 40.0, "breakdown": {"normal operator": 30.0}},
                     {"name": "evaluate", "wall_seconds": 100.0}]}
    (tmp_path / "end_to_end.json").write_text(json.dumps(e2e))
    report = summary.build(tmp_path, quick=True)
    row = next(r for r in report["targets"] if r["source"] == "end_to_end.json")
    assert row["met"] == "reported"
    assert "train 160 s + normals 40 s + evaluate 100 s = 300 s" in row["measured"]
    assert "training steps 88%" in row["note"]
    text = summary.markdown(report, tmp_path)
    assert "SMOKE RUN" in text
    assert "| # | target | measured | met? | notes |" in text
    assert "SAMPLES DETAIL TABLE" in text
    assert "not run (no `end_to_end.md`)" in text


def test_main_writes_both_files(summary, tmp_path, capsys):
    _write(tmp_path)
    summary.main(["--results", str(tmp_path)])
    data = json.loads((tmp_path / "bench.json").read_text())
    assert len(data["targets"]) == 17 + len(summary.GRADIENT_TARGETS)  # gradients.json absent: "not run" rows
    assert (tmp_path / "bench.md").read_text().startswith("# Performance report")
    assert "Targets met" in capsys.readouterr().out


def test_compiled_speedup_counts_unless_compilation_fell_back(summary, tmp_path):
    _write(tmp_path)
    speed = json.loads((tmp_path / "operator_speed.json").read_text())
    slow = {**_versus(3.5, True, "ang_deg"), "compiled_speedup": 9.0, "compile_gain": 2.6, "compile_seconds": 20.0,
            "names": {"reference": "reference iid k=256", "hnf_iid": "hnf iid k=256", "hnf_fast": "hnf sobol k=128",
                      "hnf_compiled": "hnf --compile sobol k=128"}}
    speed["versus_reference"] = slow
    speed["curvature_versus_reference"] = {**slow, "compiled_fallback": "RuntimeError: no compiler",
                                           "reference_rre_mean": 0.3, "chosen_rre_mean": 0.3}
    (tmp_path / "operator_speed.json").write_text(json.dumps(speed))
    rows = {r["target"].split(" at ")[0]: r for r in summary.build(tmp_path)["targets"]}
    assert rows["Normals"]["met"] == "yes" and "with --compile 9.00x" in rows["Normals"]["measured"]
    assert "compiled 2.60x" in rows["Normals"]["note"]
    assert rows["Mean curvature"]["met"] == "NO"  # 3.5x without the compiler that failed


def test_compiled_training_step_counts(summary, tmp_path):
    _write(tmp_path)
    fields = json.loads((tmp_path / "fields.json").read_text())
    fields["rows"][0].update(step_ratio=2.4, compiled_step_ratio=4.2, compiled_steps_per_s=12.0,
                             compiled_ref_steps_per_s=2.9, compile_seconds=21.0, compiled_fallback=None)
    (tmp_path / "fields.json").write_text(json.dumps(fields))
    row = next(r for r in summary.build(tmp_path)["targets"] if r["target"].startswith("Training step"))
    assert row["met"] == "yes" and "with --compile 4.20x" in row["measured"] and "21 s" in row["note"]
    fields["rows"][0]["compiled_fallback"] = "RuntimeError: no compiler"
    (tmp_path / "fields.json").write_text(json.dumps(fields))
    row = next(r for r in summary.build(tmp_path)["targets"] if r["target"].startswith("Training step"))
    assert row["met"] == "NO"


def _compile_result(default_ratio: float, normals_default: tuple[float, float]) -> dict:
    def forward(eager_ms, compiled_ms, threads):
        return {"threads_used": threads, "points": 16384, "eager_ms": eager_ms, "compiled_ms": compiled_ms,
                "ratio": eager_ms / compiled_ms}
    return {"meta": {"date": "d", "n": 65536, "load_average": 0.1, "threads": "default and 1"},
            "rows": [{"threads": "default", "forward": forward(40.0, 40.0 / default_ratio, 2),
                      "normals_eager": {"wall_seconds": normals_default[0]},
                      "normals_compiled": {"wall_seconds": normals_default[1]}},
                     {"threads": "1", "forward": forward(60.0, 16.0, 1),
                      "normals_eager": {"wall_seconds": 66.0}, "normals_compiled": {"wall_seconds": 27.0}}]}


def test_compile_rows_and_the_guard_that_fails_make_bench(summary, tmp_path, capsys):
    _write(tmp_path)
    (tmp_path / "compile.json").write_text(json.dumps(_compile_result(4.0, (50.0, 25.0))))
    rows = [r for r in summary.build(tmp_path)["targets"] if r["source"] == "compile.json"]
    assert [r["met"] for r in rows] == ["yes", "yes", "yes"]
    assert "4.00x" in rows[0]["measured"] and "2.00x" in rows[1]["measured"]
    summary.main(["--results", str(tmp_path)])  # no guard missed: returns normally

    # the regression of the compile-threads issue: compiled 6x slower than eager at the default setting
    (tmp_path / "compile.json").write_text(json.dumps(_compile_result(1 / 6, (54.0, 430.0))))
    report = summary.build(tmp_path)
    rows = [r for r in report["targets"] if r["source"] == "compile.json"]
    assert [r["met"] for r in rows] == ["NO", "NO", "NO"]
    assert len(summary.guard_failures(report)) == 2
    with pytest.raises(SystemExit) as exit_info:
        summary.main(["--results", str(tmp_path)])
    assert exit_info.value.code == 1
    assert "FAILED (make bench)" in capsys.readouterr().err


def _mesh_run(err: float, own: float, wall: float, rss: float, reference: bool = True) -> dict:
    report = {"vertices": 1000, "watertight": True, "seconds": {"extract": 1.0, "total": wall}}
    if reference:
        report["reference"] = {"normal_error": {"ang_deg": err}, "mesh_normal_error": {"ang_deg": own}}
    return {"wall_seconds": wall, "peak_rss_mb": rss, "report": report}


def test_mesh_rows(summary, tmp_path):
    _write(tmp_path)
    data = {"meta": {"date": "d", "resolution": 256, "large": 512, "load_average": 0.2},
            "runs": {"polyfit 256^3": _mesh_run(0.73, 2.01, 44.0, 1100), "fd 256^3": _mesh_run(1.22, 2.01, 19.0, 900),
                     "polyfit 512^3": _mesh_run(0, 0, 109.0, 1590, reference=False)}}
    (tmp_path / "mesh.json").write_text(json.dumps(data))
    rows = [r for r in summary.build(tmp_path)["targets"] if r["source"] == "mesh.json"]
    assert [r["met"] for r in rows] == ["yes", "yes", "yes"]
    assert "0.36x" in rows[0]["measured"]
    data["runs"]["polyfit 256^3"] = _mesh_run(1.5, 2.01, 75.0, 1100)  # worse than FD and than 0.5x, too slow
    data["runs"]["polyfit 512^3"]["peak_rss_mb"] = 2500
    (tmp_path / "mesh.json").write_text(json.dumps(data))
    rows = [r for r in summary.build(tmp_path)["targets"] if r["source"] == "mesh.json"]
    assert [r["met"] for r in rows] == ["NO", "NO", "NO"]


def test_gradient_rows_take_the_best_of_eager_and_compiled(summary, tmp_path):
    def pair(ratio, ref=100.0):
        return {"reference_ms": ref, "ours_ms": ref / ratio, "ratio": ratio}

    rows = {"finetune: reference vs hnf eager": pair(2.5), "finetune: reference vs hnf compiled": pair(3.5),
            "eikonal: reference vs hnf eager": pair(2.0), "batched: forward": pair(3.2),
            "gather floor vs hnf compiled forward": pair(0.8, ref=10.0),
            "eikonal: hnf before (double backward) vs after (eager)": pair(1.5)}
    data = {"meta": {"load_average_start": [1.0, 1.0, 1.0], "quick": False}, "rows": rows}
    got = {r["target"]: r for r in summary.gradient_rows(data)}
    targets = [t for t, _, _ in summary.GRADIENT_TARGETS]
    assert got[targets[0]]["met"] == "yes" and "compiled 3.50x" in got[targets[0]]["measured"]
    assert got[targets[1]]["met"] == "NO"  # eager 2.0x, compiled not measured
    assert got[targets[2]]["met"] == "yes"
    assert got[targets[3]]["met"] == "not run"
    assert got[targets[5]]["met"] == "yes" and got[targets[5]]["measured"].startswith("1.25x the floor")
    assert got["eikonal step: hnf before (double backward) vs after (eager)"]["met"] == "reported"
    assert summary.gradient_rows(None)[0]["met"] == "not run"
