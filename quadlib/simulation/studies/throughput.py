"""Study throughput: runs per second of the same study executed serially in this process and on a Dask
LocalCluster (``python -m quadlib bench --only study`` reports it in ``results/bench.json``).

Both sides run the same :func:`quadlib.simulation.studies.kinds.execute_run` on the same points.  Both are
warmed up first with the runs of ``warm_up`` (imports, CasADi code generation, the JIT cache), outside the
timing: serially in this process, on the cluster on EVERY worker.  The Dask time is
:attr:`StudyReport.compute_s` (first submission to last result, Parquet writes included); the cluster's
start-up and warm-up are reported apart, and in an end-to-end rate.  The rows of the two sides are compared
(wall times aside): the same run function gives the same rows wherever it runs.

Other processes on the machine change both rates: the load averages are reported with the numbers, and so
are the cores each side actually got (CPU seconds of this process, resp. of the workers, per wall second).
With Linux's autogroup scheduling (``sched_autogroup``), the CPU is shared between SESSIONS: while other
sessions keep the cores busy, the workers (in this session) share this session's slice and the speed-up
stays near 1 whatever the worker count; measure on an otherwise idle machine.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from quadlib.core.validate import positive_int
from quadlib.simulation.studies.design import StudyDefinition
from quadlib.simulation.studies.engine import dask_client, run_study
from quadlib.simulation.studies.kinds import execute_run
from quadlib.simulation.studies.store import read_rows


def _execute_all(kind, points) -> int:
    """Execute ``points`` here (the warm-up; also sent to every worker)."""
    for p in points:
        execute_run(kind, p.run_id, p.factors, p.seed, False)
    return len(points)


def _comparable(rows) -> dict:
    return {r["run_id"]: {k: v for k, v in r.items() if k != "wall_time_s"} for r in rows}


def measure_throughput(definition: StudyDefinition, warm_up: StudyDefinition | None = None,
                       n_workers: int = 2, rounds: int = 2) -> dict:
    """Serial vs LocalCluster(``n_workers``) runs per second of ``definition`` (see the module docstring).

    ``rounds`` alternations of (serial, Dask) on the same started cluster, so that a change of the machine's
    load during the measurement hits both sides; the speed-up is total serial time / total Dask time.
    """
    n_workers = positive_int("n_workers", n_workers)
    rounds = positive_int("rounds", rounds)
    kind, runs = definition.kind, definition.runs()
    if warm_up is not None and warm_up.run_kind != definition.run_kind:
        raise ValueError(f"warm_up runs kind {warm_up.run_kind!r}, the study runs {definition.run_kind!r}")
    warm = warm_up.runs() if warm_up is not None else []
    n, per_round = len(runs), []
    load_start = list(os.getloadavg())
    _execute_all(kind, warm)
    t0 = time.perf_counter()
    with dask_client(n_workers=n_workers, dashboard_address=":0") as client:
        start_s = time.perf_counter() - t0
        client.run(_execute_all, kind, warm)
        warm_s = time.perf_counter() - t0 - start_s
        for _ in range(rounds):
            t1, cpu1 = time.perf_counter(), time.process_time()
            serial_rows = [execute_run(kind, p.run_id, p.factors, p.seed, False).row for p in runs]
            serial_s, serial_cpu_s = time.perf_counter() - t1, time.process_time() - cpu1
            cpu_before = client.run(time.process_time)
            with tempfile.TemporaryDirectory(prefix="quadlib-study-bench-") as tmp:
                report = run_study(definition, tmp, client=client, progress=False)
                dask_rows = read_rows(tmp).to_pylist()
            cpu_after = client.run(time.process_time)
            dask_cpu_s = sum(cpu_after[w] - cpu_before[w] for w in cpu_before if w in cpu_after)
            per_round.append({"serial_s": serial_s, "dask_compute_s": report.compute_s,
                              "speedup": serial_s / report.compute_s, "load_average_1min": os.getloadavg()[0],
                              "serial_cores_used": serial_cpu_s / serial_s,
                              "dask_cores_used": dask_cpu_s / report.compute_s,
                              "mean_run_wall_s_serial": sum(r["wall_time_s"] for r in serial_rows) / n,
                              "mean_run_wall_s_dask": sum(r["wall_time_s"] for r in dask_rows) / n,
                              "identical_rows": _comparable(serial_rows) == _comparable(dask_rows)})
    serial_s = sum(r["serial_s"] for r in per_round)
    cores = {side: sum(r[f"{side}_cores_used"] for r in per_round) / rounds for side in ("serial", "dask")}
    dask_s = sum(r["dask_compute_s"] for r in per_round)
    return {"study": definition.name, "run_kind": definition.run_kind, "n_runs": n,
            "factors": dict(definition.describe()["factors"]), "seeds": list(definition.seeds),
            "warm_up_runs": len(warm), "workers": n_workers, "threads_per_worker": 1, "cores": os.cpu_count(),
            "rounds": per_round, "serial_runs_per_s": rounds * n / serial_s, "dask_runs_per_s": rounds * n / dask_s,
            "speedup": serial_s / dask_s, "serial_cores_used": cores["serial"], "dask_cores_used": cores["dask"],
            "cluster_start_s": start_s, "cluster_warm_up_s": warm_s,
            "dask_end_to_end_runs_per_s": n / (start_s + warm_s + per_round[0]["dask_compute_s"]),
            "failed_runs": sum(not r["success"] for r in serial_rows),
            "identical_rows": all(r["identical_rows"] for r in per_round),
            "load_average_start": load_start, "load_average_end": list(os.getloadavg()),
            "sched_autogroup": _autogroup()}


def _autogroup(proc: Path = Path("/proc")) -> str | None:
    """Whether Linux shares the CPU between sessions (autogroups) rather than processes: then processes of
    other sessions bound what extra worker processes can gain (``None`` where the file is missing or empty)."""
    try:
        enabled = (proc / "sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
        group = (proc / "self/autogroup").read_text().split() if enabled else ["disabled"]
    except OSError:
        return None
    return group[0] if group else None          # some kernels (containers) give an empty file
