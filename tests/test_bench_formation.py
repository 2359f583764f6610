"""Tests of the formation-speed benchmark (quadlib.reproduction.bench_formation): what it measures and writes.

No timing thresholds (the benchmark reports speeds); the tests check that both the engine and its baseline ran,
that they computed the same trajectories, and that the section is merged into an existing bench.json.
"""
import json

import numpy as np
import pytest

from quadlib.cli import main as cli_main
from quadlib.reproduction import bench_formation as bf


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    out.write_text(json.dumps({"mode": "full", "single": {"kept": True}, "study": {"kept": 1}}))
    rc = cli_main(["bench", "--only", "formation", "--quick", "--output", str(out)])
    return rc, out


def test_section_is_merged_into_the_existing_file(written):
    rc, out = written
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["single"] == {"kept": True} and data["study"] == {"kept": 1} and data["mode"] == "full"
    assert not [p for p in out.parent.iterdir() if p.name != out.name]     # atomic: no temporary file left
    assert data["formation_speed"]["mode"] == "quick" and "error" not in data["formation_speed"]


def test_engine_and_baseline_ran_the_same_formation(written):
    s = json.loads(written[1].read_text())["formation_speed"]
    rows = [s["thesis"], s["swarm"], *s["scaling"]]
    assert s["thesis"]["engine"]["agents"] == 3 and s["swarm"]["engine"]["agents"] == 1 + bf.QUICK["swarm_followers"]
    assert [r["followers"] for r in s["scaling"]] == list(bf.QUICK["scaling_followers"])
    for r in rows:
        e, b = r["engine"], r["baseline"]
        assert r["max_state_difference"] == 0.0                           # the same computation, batched
        assert e["agents"] == b["agents"] and e["steps"] == b["steps"] and e["nmpc_failures"] == 0
        for run in (e, b):
            assert run["loop_s"] > 0 and run["setup_s"] > 0 and run["cpu_s"] > 0
            assert run["rtf_without_setup"] == pytest.approx(run["t_final_s"] / run["loop_s"])
            assert run["rtf_with_setup"] == pytest.approx(run["t_final_s"] / run["total_s"])
            assert 0 < run["nmpc_solve_per_agent_period_ms"] < run["per_agent_period_ms"]
        assert r["speedup_total"] == pytest.approx(b["total_s"] / e["total_s"])
    warm = s["thesis"]["engine_warm"]                                      # the same run with its builds cached
    assert warm["agents"] == 3 and warm["rtf_cpu_with_setup"] == pytest.approx(warm["t_final_s"] / warm["cpu_s"])
    t = s["targets"]
    assert t["thesis_30x_without_setup"]["met"] == (t["thesis_30x_without_setup"]["real_time_factor"] >= 30.0)
    assert t["swarm_2x_with_setup"]["met"] == (t["swarm_2x_with_setup"]["real_time_factor"] >= 2.0)
    assert len(s["load_average_start"]) == 3


def test_swarm_scenario_puts_each_follower_off_its_slot_of_a_v():
    sc = bf.swarm_scenario(5, 1.0)
    assert len(sc.followers) == 5 and all(f.controller == "nmpc" for f in sc.followers) and sc.estimator
    offsets = np.asarray(sc.geometry.offsets)
    starts = np.array([f.x0[:2] for f in sc.followers])
    np.testing.assert_allclose(starts - offsets, bf.SWARM_START_OFFSET)
    assert not sc.record_horizons
    with pytest.raises(ValueError, match="n_followers"):
        bf.swarm_scenario(0, 1.0)
