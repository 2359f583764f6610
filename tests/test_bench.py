"""Tests of the benchmark module (quadlib.reproduction.bench): JSON output, atomic writes, section contents.

No timing thresholds here (timed tests are flaky); the benchmark REPORTS speeds, the tests check that it
ran, measured what it claims and wrote valid JSON.
"""
import json
import math

import numpy as np
import pytest

from quadlib.control.nmpc import BACKENDS, NMPCSettings
from quadlib.reproduction import bench


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    rc = bench.main(quick=True, output=out)
    return rc, out


def test_quick_main_writes_valid_json_atomically(quick_run):
    rc, out = quick_run
    assert rc == 0
    data = json.loads(out.read_text())                                   # valid JSON
    assert not [p for p in out.parent.iterdir() if p.name != out.name]    # no temporary file left behind
    assert data["mode"] == "quick" and data["default_backend"] == NMPCSettings().backend
    m = data["machine"]
    assert m["cpu_count"] >= 1 and m["casadi"] and "load_average_end" in m
    assert data["long_run"] == {"skipped": "quick mode"}
    for name in ("single", "formation", "ga", "solve_overhead"):
        assert "error" not in data[name], data[name]
    assert data["solve_overhead"]["identical_repeats"] is True                # quadlib.reproduction.bench_solve


def test_quick_single_section_compares_every_variant_with_ipopt(quick_run):
    data = json.loads(quick_run[1].read_text())
    rows = data["single"]["backends"]
    assert list(rows) == list(bench.SINGLE_VARIANTS)                      # IPOPT first, as the reference
    assert rows["ipopt"]["speedup_vs_ipopt"] == 1.0 and rows["ipopt"]["rms_position_diff_vs_ipopt_m"] == 0.0
    for name, r in rows.items():
        assert r["failures"] == 0 and r["median_ms"] > 0 and r["p95_ms"] >= r["median_ms"], name
        assert r["rms_position_diff_vs_ipopt_m"] < 1e-3, name               # same closed loop
        assert r["first_control_diff_vs_ipopt"] < 1e-5, name                # same first optimum
        assert math.isclose(r["speedup_vs_ipopt"], rows["ipopt"]["median_ms"] / r["median_ms"])
    assert rows["rti"]["max_iterations"] == 1 and rows["rti"]["solver"]["qp_solver"] == "riccati"
    assert rows["rti:piqp"]["solver"]["qp_solver"] == "piqp"
    assert rows["sqp"]["solver"]["qp_stats"]["riccati_solves"] > 0


def test_quick_formation_and_ga_sections(quick_run):
    data = json.loads(quick_run[1].read_text())
    f = data["formation"]["backends"]
    assert list(f) == list(BACKENDS)
    for name, r in f.items():
        assert r["failures"] == 0 and r["real_time_factor"] > 0 and 0 < r["nmpc_share"] <= 1, name
        assert r["rms_position_diff_vs_ipopt_m"] < 1e-2, name
    g = data["ga"]
    assert g["population"] == 15
    for name in ("stable", "box_uniform"):
        assert g[name]["batched_simulations_per_s"] > 0 and g[name]["single_simulations_per_s"] > 0
        assert g[name]["max_rel_diff_batched_vs_single"] < 1e-9         # batching changes nothing
    assert g["stable"]["diverged"] == 0
    t = data["targets"]
    assert set(t) == {"fatrop_3x_at_ipopt_optimum", "rti_10x_within_1cm", "exact_backend_7x",
                      "formation_5x_real_time_default_backend"}
    assert all(isinstance(v["met"], bool) for v in t.values())


def test_write_json_atomic_keeps_the_old_file_when_serialisation_fails(tmp_path):
    path = tmp_path / "b.json"
    bench.write_json_atomic({"a": 1}, path)
    with pytest.raises(TypeError):
        bench.write_json_atomic({"a": object()}, path)
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["b.json"]
    assert path.stat().st_mode & 0o777 == 0o644


def test_evaluate_targets_thresholds():
    def row(speed, rms, du, fail=0):
        return {"speedup_vs_ipopt": speed, "rms_position_diff_vs_ipopt_m": rms, "first_control_diff_vs_ipopt": du,
                "failures": fail}
    single = {"backends": {"ipopt": row(1, 0, 0), "fatrop": row(2.9, 1e-10, 1e-9), "rti": row(25, 5e-3, 1e-8),
                           "sqp": row(8, 1e-10, 2e-5)}}
    t = bench.evaluate_targets(single, {"backends": {"rti": {"real_time_factor": 6.0}}}, "rti")
    assert not t["fatrop_3x_at_ipopt_optimum"]["met"]
    assert t["rti_10x_within_1cm"]["met"] and t["rti_10x_within_1cm"]["stretch_20x_met"]
    assert t["exact_backend_7x"]["backend"] == "fatrop" and not t["exact_backend_7x"]["met"]   # sqp: du > 1e-5
    f = t["formation_5x_real_time_default_backend"]
    assert f["met"] and not f["stretch_10x_met"]


def test_benchmark_ga_batched_equals_one_at_a_time():
    out = bench.benchmark_ga(population=3, t_final=0.2)
    assert out["population"] == 3 and out["steps_per_simulation"] == 20
    for name in ("stable", "box_uniform"):
        assert out[name]["max_rel_diff_batched_vs_single"] < 1e-9 and out[name]["batch_speedup"] > 0
    json.dumps(out)


def test_bad_variant_names_raise():
    with pytest.raises(ValueError, match="backends must be drawn from"):
        bench.benchmark_single(backends=("acados",), steps=2, horizon=5)
    with pytest.raises(ValueError, match="rti_qp_solver must be one of"):
        bench.benchmark_single(backends=("rti:gurobi",), steps=2, horizon=5)


def test_long_run_reports_memory_and_finiteness():
    out = bench.benchmark_long_run(t_final=0.5)
    assert out["finite"] and out["steps"] == 50
    assert out["result_arrays_mb"] > 0 and np.isfinite(out["peak_rss_mb"])
    json.dumps(out)
