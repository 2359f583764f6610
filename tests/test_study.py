"""Parameter studies (quadlib.simulation.studies): designs, run kinds, the Parquet store, Dask execution.

One 2-worker LocalCluster (made by the same ``dask_client`` the command line uses) serves the whole module.
Runs of the test run kinds are closures, so Dask ships them to the workers by value; they count their calls
by leaving one file each in a folder.
"""
import json
import os
import socket
import stat
import uuid
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from quadlib.cli import main as cli_main
from quadlib.simulation.studies import (RUN_KINDS, FactorSpec, Levels, MetricSpec, Range, RunKind, RunOutput,
                                        SchedulerUnreachableError, StoreMismatchError, StudyDefinition, StudyStore,
                                        dask_client, execute_run, get_study, read_definition, read_rows, read_series,
                                        register_run_kind, run_study)
from quadlib.simulation.studies.engine import SCHEDULER_ENV
from quadlib.simulation.studies.formation_kind import FORMATION
from quadlib.simulation.studies.store import ROWS, SERIES


@pytest.fixture(scope="module")
def client():
    with dask_client(n_workers=2, dashboard_address=":0") as c:
        yield c


@pytest.fixture
def counting_kind(tmp_path):
    """A cheap run kind: value = level * (seed + 1); mode 'raise' raises, 'diverge' reports divergence.  Each
    call leaves a file in ``calls`` (counted across the worker processes): ``.calls()``, ``.reset_calls()``."""
    calls = tmp_path / "calls"
    calls.mkdir()

    def run(factors, seed, keep_series):
        (calls / uuid.uuid4().hex).touch()
        if factors["mode"] == "raise":
            raise RuntimeError(f"injected failure at level {factors['level']}")
        value = float(factors["level"] * (seed + 1))
        series = {"t_s": np.arange(3.0), "value": np.full(3, value)} if keep_series else None
        return RunOutput(metrics={"value": value, "doubled": int(2 * value)}, diverged=factors["mode"] == "diverge",
                         series=series)

    kind = register_run_kind(RunKind(
        name=f"counting-{uuid.uuid4().hex[:6]}", version="1", run=run,
        factors=(FactorSpec("level", "int", 1, low=0, high=100), FactorSpec("mode", "choice", "ok",
                                                                           levels=("ok", "raise", "diverge"))),
        metrics=(MetricSpec("value"), MetricSpec("doubled", "int64")), series=("t_s", "value")))
    yield SimpleNamespace(kind=kind, name=kind.name, calls=lambda: len(list(calls.iterdir())),
                          reset_calls=lambda: [p.unlink() for p in calls.iterdir()])
    RUN_KINDS.pop(kind.name)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ARROW = {"string": pa.string(), "bool": pa.bool_(), "float64": pa.float64(), "int64": pa.int64()}


# --- the real run kind on a 2-worker LocalCluster ------------------------------------------------------------

def test_quick_formation_study_on_two_workers(client, tmp_path):
    definition = get_study("formation", quick=True)
    runs = definition.runs()
    report = run_study(definition, tmp_path / "store", client=client, progress=False)
    assert report.n_workers == 2 and report.complete and report.n_lost == 0
    assert report.n_executed == len(runs) == 6 and report.n_already_stored == 0

    table = read_rows(tmp_path / "store")
    assert table.num_rows == len(runs)
    assert [(f.name, f.type) for f in table.schema] == [(n, ARROW[t]) for n, t in FORMATION.columns()]
    rows = {r["run_id"]: r for r in table.to_pylist()}
    assert set(rows) == {r.run_id for r in runs}
    for point in runs:                                                   # factors as columns, as designed
        row = rows[point.run_id]
        assert {k: row[k] for k in point.factors} == point.factors and row["seed"] == point.seed
    assert {r["controller"] for r in rows.values()} == {"pd", "nmpc"}
    assert {(r["controller"], r["follower_reference"]) for r in rows.values()} == {
        ("pd", "naive"), ("nmpc", "prediction"), ("nmpc", "naive")}         # PD followers always use 'naive'
    for r in rows.values():
        assert r["success"] and r["outcome"] == "ok" and r["error"] is None, r
        assert 0 < r["formation_error_median_m"] <= r["formation_error_p95_m"] <= r["formation_error_max_m"] < 2.0
        assert 0 < r["tracking_error_rms_m"] <= r["tracking_error_max_m"]
        assert 1.0 < r["min_distance_m"] <= np.sqrt(2) + 1e-9              # start: F1, F2 at 1.41 m from L
        assert r["wall_time_s"] > 0 and r["nmpc_fallbacks"] >= 0
    # more GPS noise, worse leader tracking (same seed, same controller)
    by = {(r["controller"], r["follower_reference"], r["gps_noise_scale"]): r for r in rows.values()}
    assert by[("pd", "naive", 5.0)]["tracking_error_rms_m"] > by[("pd", "naive", 1.0)]["tracking_error_rms_m"]

    info = read_definition(tmp_path / "store")
    assert info["definition_hash"] == definition.definition_hash
    assert table.schema.metadata[b"quadlib.study.definition_hash"] == definition.definition_hash.encode()
    for f in (tmp_path / "store" / ROWS).iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o644 and f.suffix == ".parquet"


def test_a_run_is_a_pure_function_and_its_series_are_stored(client, tmp_path):
    definition = StudyDefinition("pd-series", "formation", {"controller": ("pd",), "estimator": (True,),
                                                             "t_final": (0.5,)}, seeds=(0, 1), keep_series=True)
    run_study(definition, tmp_path / "s", client=client, progress=False)
    rows = read_rows(tmp_path / "s").to_pylist()
    series = read_series(tmp_path / "s")
    assert series.column_names == ["run_id", *FORMATION.series]
    for r in rows:
        mine = series.filter(pc.equal(series["run_id"], r["run_id"]))
        assert mine.num_rows == 51                                          # 0.5 s at 0.01 s, both ends
        assert np.isclose(mine["min_distance_m"][0].as_py(), np.sqrt(2))       # F1, F2 start 1.41 m from L
        assert np.isclose(min(mine["min_distance_m"].to_pylist()), r["min_distance_m"])
    assert rows[0]["tracking_error_rms_m"] != rows[1]["tracking_error_rms_m"]   # seeds draw different noise
    point = next(p for p in definition.runs() if p.run_id == rows[0]["run_id"])
    again = execute_run(FORMATION, point.run_id, point.factors, point.seed, False).row   # in this process
    assert {k: v for k, v in again.items() if k != "wall_time_s"} == {k: v for k, v in rows[0].items()
                                                                       if k != "wall_time_s"}


def test_local_cluster_workers_are_single_threaded_processes(client):
    workers = client.scheduler_info()["workers"]
    assert len(workers) == 2 and all(w["nthreads"] == 1 for w in workers.values())
    env = client.run(lambda: (os.getpid(), os.environ.get("OMP_NUM_THREADS"), os.environ.get("OPENBLAS_NUM_THREADS")))
    assert len({pid for pid, _, _ in env.values()} | {os.getpid()}) == 3      # two processes besides this one
    assert all(omp == "1" and blas == "1" for _, omp, blas in env.values())


# --- failures, resume, interruption ------------------------------------------------------------------------

def test_a_failing_run_is_a_row_not_an_aborted_study(client, tmp_path, counting_kind):
    definition = StudyDefinition("fail", counting_kind.name, {"level": (1, 2, 3), "mode": ("ok", "raise", "diverge")})
    report = run_study(definition, tmp_path / "s", client=client, progress=False, flush_rows=2)
    assert report.complete and report.n_executed == 9 and report.n_failed == 6
    rows = read_rows(tmp_path / "s").to_pylist()
    assert len(rows) == 9
    for r in rows:
        if r["mode"] == "raise":
            assert r["success"] is False and r["outcome"] == "error"
            assert r["error"].startswith(f"RuntimeError: injected failure at level {r['level']}")
            assert r["value"] is None and r["doubled"] is None              # no metrics from a failed run
        elif r["mode"] == "diverge":
            assert r["success"] is False and r["outcome"] == "diverged" and r["value"] == r["level"]
        else:
            assert r["success"] is True and r["outcome"] == "ok" and r["doubled"] == 2 * r["level"]
    assert len(list((tmp_path / "s" / ROWS).glob("part-*.parquet"))) == 5    # 9 rows, partitions of 2


def test_an_interrupted_study_leaves_a_consistent_store_and_resumes(client, tmp_path, counting_kind):
    definition = StudyDefinition("resume", counting_kind.name, {"level": tuple(range(10))}, seeds=(0, 1))
    store = tmp_path / "s"
    received = []

    def interrupt_after_seven(record):
        received.append(record.row["run_id"])
        if len(received) == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(definition, store, client=client, progress=False, flush_rows=3, on_record=interrupt_after_seven)
    stored = read_rows(store).column("run_id").to_pylist()
    assert sorted(stored) == sorted(received)                        # what was received is stored, exactly once
    assert not [p for p in (store / ROWS).iterdir() if not p.name.startswith("part-")]   # no temporary file

    counting_kind.reset_calls()
    report = run_study(definition, store, client=client, progress=False)
    assert report.n_already_stored == 7 and report.n_executed == 13 and report.complete
    assert counting_kind.calls() == 13                               # the stored runs were not run again
    rows = read_rows(store).to_pylist()
    assert len(rows) == 20 and len({r["run_id"] for r in rows}) == 20
    assert sorted((r["level"], r["seed"]) for r in rows) == [(lv, s) for lv in range(10) for s in (0, 1)]

    counting_kind.reset_calls()
    report = run_study(definition, store, scheduler=f"tcp://127.0.0.1:{_free_port()}", progress=False)
    assert report.n_executed == 0 and report.n_workers == 0 and counting_kind.calls() == 0   # no cluster needed


def test_opening_a_store_removes_what_a_killed_writer_left(tmp_path, counting_kind):
    definition = StudyDefinition("crash", counting_kind.name, {"level": (1, 2)}, keep_series=True)
    records = [execute_run(counting_kind.kind, p.run_id, p.factors, p.seed, True) for p in definition.runs()]
    with StudyStore.open(tmp_path / "s", definition) as store:
        store.write_partition(records[:1])
    (tmp_path / "s" / ROWS / ".part-00002-dead.parquet.x1.tmp").write_bytes(b"half a file")
    pq.write_table(pa.table({"run_id": ["x"], "t_s": [0.0], "value": [0.0]},
                            schema=store.series_schema), tmp_path / "s" / SERIES / "part-00002-dead.parquet")
    with StudyStore.open(tmp_path / "s", definition) as store:
        assert store.stored_run_ids() == {records[0].row["run_id"]}
        store.write_partition(records[1:])
    assert sorted(p.name for p in (tmp_path / "s" / ROWS).iterdir())[0].startswith("part-00001")
    assert len(list((tmp_path / "s" / ROWS).iterdir())) == 2 and len(list((tmp_path / "s" / SERIES).iterdir())) == 2
    assert read_rows(tmp_path / "s").num_rows == 2 and read_series(tmp_path / "s").num_rows == 6


def test_a_store_is_locked_while_written(tmp_path, counting_kind):
    definition = StudyDefinition("lock", counting_kind.name, {"level": (1,)})
    with StudyStore.open(tmp_path / "s", definition):
        with pytest.raises(ValueError, match="being written by another process"):
            StudyStore.open(tmp_path / "s", definition)


# --- bad input ---------------------------------------------------------------------------------------------

def test_a_store_of_another_definition_is_refused(tmp_path, counting_kind):
    first = StudyDefinition("a", counting_kind.name, {"level": (1, 2)})
    records = [execute_run(counting_kind.kind, p.run_id, p.factors, p.seed, False) for p in first.runs()]
    with StudyStore.open(tmp_path / "s", first) as store:
        store.write_partition(records)
    before = sorted(p.name for p in (tmp_path / "s" / ROWS).iterdir())
    other = StudyDefinition("a", counting_kind.name, {"level": (1, 2)}, seeds=(0, 1))
    with pytest.raises(StoreMismatchError, match=f"another study definition .*hash {first.definition_hash}.*"
                                                 f"hash {other.definition_hash}"):
        run_study(other, tmp_path / "s", scheduler=f"tcp://127.0.0.1:{_free_port()}", progress=False)
    assert sorted(p.name for p in (tmp_path / "s" / ROWS).iterdir()) == before and counting_kind.calls() == 2
    # a partition of another definition slipped into the store: the store is mixed and refused
    with StudyStore.open(tmp_path / "t", other) as store:
        store.write_partition([execute_run(counting_kind.kind, p.run_id, p.factors, p.seed, False) for p in other.runs()])
    part = next((tmp_path / "t" / ROWS).iterdir())
    os.replace(part, tmp_path / "s" / ROWS / "part-00009-foreign.parquet")
    with pytest.raises(StoreMismatchError, match="mixed"):
        StudyStore.open(tmp_path / "s", first)
    (tmp_path / "u").mkdir()
    (tmp_path / "u" / "notes.txt").write_text("mine")
    with pytest.raises(StoreMismatchError, match="no quadlib study store"):
        StudyStore.open(tmp_path / "u", first)


def test_a_store_written_by_other_code_is_refused_not_resumed(tmp_path, counting_kind, monkeypatch):
    from quadlib.core import fingerprint
    from quadlib.simulation.studies import store as store_module

    definition = StudyDefinition("code", counting_kind.name, {"level": (1, 2)})
    runs = definition.runs()
    with StudyStore.open(tmp_path / "s", definition) as store:
        store.write_partition([execute_run(counting_kind.kind, p.run_id, p.factors, p.seed, False) for p in runs[:1]])
    written_by = fingerprint.code_fingerprint()
    assert json.loads((tmp_path / "s" / "_study.json").read_text())["code_fingerprint"] == written_by
    monkeypatch.setattr(store_module, "code_fingerprint", lambda: "0123456789abcdef")     # the code was edited
    with pytest.raises(StoreMismatchError, match=rf"computed by other code \(code fingerprint {written_by}, this "
                                                 rf"code 0123456789abcdef.*not resumed"):
        run_study(definition, tmp_path / "s", scheduler=f"tcp://127.0.0.1:{_free_port()}", progress=False)
    assert counting_kind.calls() == 1                                  # nothing ran, nothing was added
    # a partition of other code slipped into a store of this code: mixed, refused
    with StudyStore.open(tmp_path / "t", definition) as store:
        store.write_partition([execute_run(counting_kind.kind, p.run_id, p.factors, p.seed, False) for p in runs[1:]])
    monkeypatch.setattr(store_module, "code_fingerprint", lambda: written_by)
    os.replace(next((tmp_path / "t" / ROWS).iterdir()), tmp_path / "s" / ROWS / "part-00009-other-code.parquet")
    with pytest.raises(StoreMismatchError, match="with code '0123456789abcdef'.*mixed"):
        StudyStore.open(tmp_path / "s", definition)


def test_the_code_fingerprint_follows_the_source_files(tmp_path, monkeypatch):
    from quadlib.core import fingerprint

    package = tmp_path / "quadlib"
    (package / "sub").mkdir(parents=True)
    (package / "a.py").write_text("x = 1\n")
    (package / "sub" / "data.json").write_text("{}")
    (package / "notes.txt").write_text("not code")
    monkeypatch.setattr(fingerprint, "PACKAGE_DIR", package)

    def fresh() -> str:
        fingerprint.code_fingerprint.cache_clear()
        return fingerprint.code_fingerprint()
    try:
        first = fresh()
        (package / "notes.txt").write_text("edited, still not code")
        assert fresh() == first
        (package / "sub" / "data.json").write_text('{"k": 1}')
        second = fresh()
        (package / "a.py").write_text("x = 2\n")
        assert len({first, second, fresh()}) == 3
    finally:
        fingerprint.code_fingerprint.cache_clear()


def test_unknown_factor_level_and_run_kind_are_refused():
    with pytest.raises(ValueError, match=r"unknown factor 'wind' for run kind 'formation'; its factors are "
                                         r"\['controller', 'follower_reference'"):
        StudyDefinition("x", "formation", {"wind": (1.0,)})
    with pytest.raises(ValueError, match=r"factor 'controller': level 'lqr' is not allowed; allowed: one of "
                                         r"\('pd', 'nmpc'\)"):
        StudyDefinition("x", "formation", {"controller": ("pd", "lqr")})
    with pytest.raises(ValueError, match=r"factor 'gps_noise_scale': level -1.0 is not allowed; allowed: a number "
                                         r"in \[0, 100\]"):
        StudyDefinition("x", "formation", {"gps_noise_scale": (1.0, -1.0)})
    with pytest.raises(ValueError, match="factor 'estimator': level 'yes'"):
        StudyDefinition("x", "formation", {"estimator": ("yes",)})
    with pytest.raises(ValueError, match="factor 't_final': level 1000"):
        StudyDefinition("x", "formation", {"t_final": Range(1.0, 1000.0)}, design="sample", n_samples=2)
    with pytest.raises(ValueError, match="a Range needs design='sample'"):
        StudyDefinition("x", "formation", {"gps_noise_scale": Range(1.0, 5.0)})
    with pytest.raises(ValueError, match="unknown run kind 'wind'; registered run kinds: .*'formation'"):
        StudyDefinition("x", "wind", {})
    with pytest.raises(ValueError, match="unknown study 'nope'; defined studies"):
        get_study("nope")


def test_an_empty_design_is_refused():
    with pytest.raises(ValueError, match="empty design: factor 'controller' has no levels"):
        StudyDefinition("x", "formation", {"controller": ()})
    with pytest.raises(ValueError, match="empty design: StudyDefinition.seeds holds no seed"):
        StudyDefinition("x", "formation", {"controller": ("pd",)}, seeds=())
    with pytest.raises(ValueError, match="n_samples"):
        StudyDefinition("x", "formation", {"gps_noise_scale": Range(1.0, 2.0)}, design="sample", n_samples=0)
    with pytest.raises(ValueError, match="levels repeat"):
        StudyDefinition("x", "formation", {"controller": ("pd", "pd")})


def test_an_unreachable_scheduler_is_a_clear_error_naming_it(tmp_path, monkeypatch, counting_kind):
    definition = StudyDefinition("x", counting_kind.name, {"level": (1,)})
    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(SchedulerUnreachableError, match=f"cannot reach the Dask scheduler at '{address}' within 1 s"):
        run_study(definition, tmp_path / "s", scheduler=address, connect_timeout=1.0, progress=False)
    assert not (tmp_path / "s").exists()                                  # nothing created
    monkeypatch.setenv(SCHEDULER_ENV, address)
    with pytest.raises(SchedulerUnreachableError, match=address):
        run_study(definition, tmp_path / "s", connect_timeout=1.0, progress=False)
    assert counting_kind.calls() == 0


def test_cli_study_lists_and_reports_errors(capsys):
    assert cli_main(["study", "--list"]) == 0
    assert "formation" in capsys.readouterr().out
    assert cli_main(["study", "nope"]) == 1
    assert "unknown study 'nope'" in capsys.readouterr().err
    address = f"tcp://127.0.0.1:{_free_port()}"
    assert cli_main(["study", "formation", "--quick", "--scheduler", address, "--connect-timeout", "1",
                     "--output", "/nonexistent/x"]) == 1
    assert f"cannot reach the Dask scheduler at '{address}' within 1 s" in capsys.readouterr().err
    assert cli_main(["study", "formation", "--workers", "0", "--output", "/nonexistent/x"]) == 1
    assert "n_workers must be an integer >= 1, got 0" in capsys.readouterr().err


# --- designs -----------------------------------------------------------------------------------------------

def test_a_random_sample_is_seeded_and_stays_within_its_ranges():
    def sample(seed):
        return StudyDefinition("s", "formation", {"controller": Levels(("pd", "nmpc")), "estimator": (True,),
                                                   "gps_noise_scale": Range(2.0, 30.0)},
                               design="sample", n_samples=12, sample_seed=seed, seeds=(0, 1))
    a, b, c = sample(0), sample(0), sample(1)
    assert [p.run_id for p in a.runs()] == [p.run_id for p in b.runs()] and a.definition_hash == b.definition_hash
    assert a.definition_hash != c.definition_hash and a.runs() != c.runs()
    runs = a.runs()
    assert len(runs) == 24 and len({r.run_id for r in runs}) == 24
    assert all(2.0 <= r.factors["gps_noise_scale"] <= 30.0 for r in runs)
    assert {r.factors["controller"] for r in runs} == {"pd", "nmpc"}
    assert all(r.factors["ahrs_noise_scale"] == 1.0 and r.factors["t_final"] == 60.0 for r in runs)   # defaults


def test_a_grid_is_the_product_of_its_levels_and_each_point_runs_once(counting_kind):
    d = StudyDefinition("g", counting_kind.name, {"level": (1, 2, 3), "mode": ("ok", "raise")}, seeds=(4, 5))
    runs = d.runs()
    assert sorted((r.factors["level"], r.factors["mode"], r.seed) for r in runs) == sorted(
        (lv, m, s) for lv in (1, 2, 3) for m in ("ok", "raise") for s in (4, 5))
    formation = StudyDefinition("f", "formation", {"controller": ("pd", "nmpc"),
                                                   "follower_reference": ("prediction", "naive")})
    assert len(formation.runs()) == 3                                     # PD x prediction is PD x naive
    assert json.loads(json.dumps(d.describe())) == d.describe()


# --- an existing cluster, and the throughput benchmark ------------------------------------------------------

def test_the_same_study_runs_on_an_existing_cluster_given_by_address(tmp_path, counting_kind, monkeypatch):
    import subprocess
    import sys

    from distributed import Client

    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers",
                                       "1", "--nthreads", "1", "--no-dashboard"], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with Client(address, timeout=60) as c:
            c.wait_for_workers(1, timeout=60)
        monkeypatch.setenv(SCHEDULER_ENV, address)                         # the environment variable's path
        definition = StudyDefinition("remote", counting_kind.name, {"level": (1, 2, 3)}, seeds=(0, 1))
        report = run_study(definition, tmp_path / "s", progress=False)
        assert report.scheduler == address and report.n_workers == 1 and report.complete
        assert read_rows(tmp_path / "s").num_rows == 6 and counting_kind.calls() == 6

        # a run function from a module the worker lacks: the task fails there, it is no row of the study
        (tmp_path / "only_here").mkdir()
        (tmp_path / "only_here" / "quadlib_test_only_here.py").write_text(
            "from quadlib.simulation.studies import RunOutput\n\n\ndef run(factors, seed, keep_series):\n"
            "    return RunOutput(metrics={'value': 1.0})\n")
        monkeypatch.syspath_prepend(str(tmp_path / "only_here"))
        from quadlib_test_only_here import run as run_only_here
        missing = register_run_kind(RunKind(name=f"missing-{uuid.uuid4().hex[:6]}", version="1", run=run_only_here,
                                            factors=(FactorSpec("level", "int", 1, low=0, high=9),),
                                            metrics=(MetricSpec("value"),)))
        try:
            lost = run_study(StudyDefinition("lost", missing.name, {"level": (1, 2)}), tmp_path / "lost",
                             progress=False)
        finally:
            RUN_KINDS.pop(missing.name)
        assert lost.n_lost == 2 and lost.n_executed == 0 and not lost.complete
        assert not list((tmp_path / "lost" / ROWS).glob("part-*"))
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)


def test_the_throughput_benchmark_compares_serial_and_dask_on_the_same_rows(counting_kind):
    from quadlib.simulation.studies.throughput import measure_throughput

    definition = StudyDefinition("tp", counting_kind.name, {"level": (1, 2, 3)}, seeds=(0, 1))
    out = measure_throughput(definition, StudyDefinition("warm", counting_kind.name, {"level": (9,)}),
                             n_workers=2, rounds=1)
    assert out["n_runs"] == 6 and out["workers"] == 2 and out["identical_rows"] and out["failed_runs"] == 0
    assert out["speedup"] == out["rounds"][0]["serial_s"] / out["rounds"][0]["dask_compute_s"]
    assert counting_kind.calls() == 1 + 2 + 6 + 6                # warm-up here and on both workers, then both sides


def test_without_bokeh_the_dashboard_is_said_to_be_unavailable(monkeypatch):
    from quadlib.simulation.studies import engine

    class Client:
        dashboard_link = "http://127.0.0.1:8787/status"

        def scheduler_info(self, n_workers=-1):
            return {"services": {"dashboard": 8787}}

    assert engine.dashboard_of(Client(), local=True) == Client.dashboard_link
    monkeypatch.setattr(engine, "dashboard_available", lambda: False)
    assert engine.dashboard_of(Client(), local=True).startswith("unavailable (bokeh is not installed")
    assert engine.dashboard_of(Client(), local=False) == Client.dashboard_link   # the cluster's own business


def test_a_level_given_as_a_bare_value_or_a_bad_name_is_refused():
    with pytest.raises(ValueError, match=r"factor 'controller': give its levels as a sequence \(e.g. \('pd',\)\)"):
        StudyDefinition("x", "formation", {"controller": "pd"})
    with pytest.raises(ValueError, match="StudyDefinition.name must be"):
        StudyDefinition("../elsewhere", "formation", {})



def test_the_autogroup_probe_survives_a_missing_or_empty_proc_file(tmp_path):
    from quadlib.simulation.studies.throughput import _autogroup

    assert _autogroup(tmp_path) is None                                     # no /proc files at all
    (tmp_path / "sys/kernel").mkdir(parents=True)
    (tmp_path / "self").mkdir()
    (tmp_path / "sys/kernel/sched_autogroup_enabled").write_text("0\n")
    assert _autogroup(tmp_path) == "disabled"
    (tmp_path / "sys/kernel/sched_autogroup_enabled").write_text("1\n")
    (tmp_path / "self/autogroup").write_text("")                            # seen on the CI machine
    assert _autogroup(tmp_path) is None
    (tmp_path / "self/autogroup").write_text("/autogroup-463 nice 0\n")
    assert _autogroup(tmp_path) == "/autogroup-463"


def test_the_cli_log_handler_writes_to_the_current_stderr_not_a_closed_one(monkeypatch):
    """CI printed 'Logging error ... I/O operation on closed file': the handler kept the stream of the test
    that first ran the CLI (pytest's capture, closed afterwards)."""
    import io
    import logging
    import sys

    from quadlib import cli

    logger = logging.getLogger("quadlib")
    before, level = list(logger.handlers), logger.level
    for h in before:                                  # a CLI test before this one may have added its handler
        logger.removeHandler(h)
    first = io.StringIO()
    monkeypatch.setattr(sys, "stderr", first)
    try:
        cli._show_library_messages("stderr")
        first.close()
        second = io.StringIO()
        monkeypatch.setattr(sys, "stderr", second)
        logging.getLogger("quadlib.simulation.studies").info("study x: 3 runs to do")
        assert second.getvalue() == "study x: 3 runs to do\n"
    finally:
        for h in logger.handlers[:]:
            logger.removeHandler(h)
        for h in before:
            logger.addHandler(h)
        logger.setLevel(level)


def test_the_reproduce_log_drops_dask_info_chatter_but_keeps_its_warnings_and_ours():
    import logging

    from quadlib.cli import _quiet_cluster

    def record(name, level):
        return logging.LogRecord(name, level, __file__, 1, "m", (), None)

    assert not _quiet_cluster(record("distributed.scheduler", logging.INFO))
    assert _quiet_cluster(record("distributed.nanny", logging.WARNING))
    assert _quiet_cluster(record("quadlib.reproduction.jobs", logging.INFO))
