"""Benchmarks (issue "fast NMPC"): NMPC backends, the NMPC formation, GA population evaluation, a long run.

Everything runs in ONE process, sequentially, so that speed ratios compare like with like on the same
machine under the same load.  ``python -m quadlib bench [--quick]`` (or ``make bench``) calls :func:`main`,
which prints tables and writes ``results/bench.json``.

* :func:`benchmark_single` -- the chapter-4 closed loop (helix of section 4.5 with the square yaw signal,
  X_0 = (0.3, 0.3, 0, ...), 50 ms control period, Table 4.4 weights, N = 100) once per backend: solve-time
  statistics, iterations, failures, how far each closed loop departs from the IPOPT one, and the speed-up
  IPOPT median / backend median.
* :func:`benchmark_formation` -- the three-quadrotor EKF-based NMPC formation of section 5.3
  (``FormationScenario.thesis(controller='nmpc', estimator=True)``) per backend: wall time, real-time
  factor (simulated seconds per wall-clock second) and NMPC solve times.
* :func:`benchmark_ga` -- closed-loop simulations per second of the GA's population evaluation
  (``quadlib.tuning.ga.total_cost`` on a (15, 8) gain array), batched versus one gain set at a time.
* :func:`benchmark_long_run` -- a 10-minute simulated PD formation flight with EKFs: no numerical blow-up,
  memory (resident set size before/after, peak).
* :func:`benchmark_warm_start` -- iterations and solve times with and without the warm start (4.57)-(4.59).
* :mod:`quadlib.reproduction.bench_solve` -- one default-backend ``NMPC.solve`` against its Riccati kernel call (the
  Python overhead of a solve; ``python -m quadlib bench --only solve``).
* :func:`benchmark_study` -- study throughput (runs/s): the same formation runs serially in this process and on
  a 2-worker Dask LocalCluster (``python -m quadlib bench --only study`` updates only this section).

All results are plain JSON-able dicts (no timestamps, no arrays).  Solve times are the wall time of
``NMPC.solve`` (the same measure for every backend: checks, warm start, solver, result); statistics exclude
the first control period (cold start), reported separately as ``first_solve_ms``.  Wall-clock numbers are
machine- and load-dependent; the ratios are the point.
"""
from __future__ import annotations

import json
import logging
import os
import platform
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np

from quadlib.control.nmpc import BACKENDS, MIN_HORIZON, NMPC, THESIS_BACKEND, NMPCController, NMPCSettings
from quadlib.core.io import atomic_write_text
from quadlib.core.jit import jit_cache_dir
from quadlib.core.validate import positive, positive_int
from quadlib.simulation.closed_loop import Result, run_closed_loop
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.vehicle.model import State
from quadlib.vehicle.reference import chapter4_reference

#: Control period of the NMPC benchmarks [s] (Table 4.4).
BENCH_DT = 0.05
_POSITION = [State.X, State.Y, State.Z]
#: Closed-loop variants of the single-quadrotor benchmark: ``backend`` or ``backend:rti_qp_solver``
#: (``'rti:piqp'`` is the RTI with the general sparse QP solver PIQP, the previous implementation).
SINGLE_VARIANTS = ("ipopt", "fatrop", "rti", "sqp", "rti:piqp")
#: Sizes of the full and the quick (CI) benchmark.
FULL = {"single_steps": 200, "horizon": 100, "formation_t_final": 10.0, "ga_population": 15, "ga_t_final": 10.0,
        "long_run_t_final": 600.0}
QUICK = {"single_steps": 20, "horizon": 20, "formation_t_final": 0.5, "ga_population": 15, "ga_t_final": 1.0,
         "long_run_t_final": None}
#: Sizes of the study-throughput benchmark (:func:`benchmark_study`).
STUDY_FULL = {"t_final": 5.0, "n_seeds": 6}
STUDY_QUICK = {"t_final": 0.5, "n_seeds": 2}
#: Target of the study throughput on 2 cores: LocalCluster(2 workers) runs/s over serial runs/s.
STUDY_TARGET_SPEEDUP = 1.8
#: Targets of the issue (ratios against IPOPT measured in the same process, N = 100).
TARGETS = {"fatrop_speedup": 3.0, "rti_speedup": 10.0, "rti_speedup_stretch": 20.0, "rti_rms_m": 0.01,
           "exact_speedup": 7.0, "first_control_diff": 1e-5, "formation_rtf": 5.0, "formation_rtf_stretch": 10.0}

#: The benchmark's terminal report (the command line shows INFO messages of the 'quadlib' logger).
log = logging.getLogger(__name__)


def _settings(spec: str, horizon: int, **kw) -> NMPCSettings:
    """Settings of a variant ``'backend'`` or ``'backend:rti_qp_solver'`` at the benchmark's dt."""
    backend, _, qp = spec.partition(":")
    if backend not in BACKENDS:
        raise ValueError(f"backends must be drawn from {list(BACKENDS)} (optionally 'backend:qp_solver'), "
                         f"got {spec!r}")
    if qp:
        kw["rti_qp_solver"] = qp
    return replace(NMPCSettings(dt=BENCH_DT, horizon=horizon), backend=backend, **kw)


def _run(settings: NMPCSettings, steps: int) -> tuple[Result, NMPC]:
    reference = chapter4_reference()
    nmpc = NMPC(settings)
    result = run_closed_loop(NMPCController(nmpc, reference), reference, chapter4_x0(), steps * settings.dt, settings.dt)
    return result, nmpc


def _stats_ms(t_ms: np.ndarray) -> dict:
    return {"median_ms": float(np.median(t_ms)), "p95_ms": float(np.percentile(t_ms, 95)),
            "max_ms": float(np.max(t_ms))}


def _timing(result: Result) -> dict:
    t_ms = 1e3 * np.asarray(result.info["solve_time"], dtype=float)
    rest = t_ms[1:] if t_ms.size > 1 else t_ms
    it = np.asarray(result.info["iterations"], dtype=float)
    it_rest = it[1:] if it.size > 1 else it
    return {**_stats_ms(rest), "first_solve_ms": float(t_ms[0]),
            "mean_iterations": float(np.mean(it_rest)), "max_iterations": int(np.max(it_rest)),
            "failures": int(result.counters.get("nmpc_failures", 0)),
            "fallbacks": int(result.counters.get("nmpc_fallbacks", 0))}


def _solver_info(nmpc: NMPC) -> dict:
    """What ran, as the backend describes it: QP solver, compiled or not, QP statistics (RTI/SQP), warm
    retries (NLP backends)."""
    return {"backend": nmpc.settings.backend, **nmpc.backend.describe()}


def _order(backends) -> tuple[str, ...]:
    backends = tuple(dict.fromkeys(backends))
    for b in backends:
        _settings(b, MIN_HORIZON)                         # validates the name
    return (THESIS_BACKEND,) + tuple(b for b in backends if b != THESIS_BACKEND)


def benchmark_single(backends=BACKENDS, steps: int = 200, horizon: int = 100) -> dict:
    """Closed-loop benchmark of NMPC ``backends`` on the chapter-4 scenario (one process, sequentially).

    Parameters
    ----------
    backends : names of :data:`quadlib.control.nmpc.BACKENDS`, or ``'backend:qp_solver'`` variants (e.g.
        ``'rti:piqp'``); IPOPT (the thesis's solver) is always run, first, as the reference for the position
        difference and the speed-up
    steps : number of 50 ms control periods (200 = 10 s, which covers the yaw switch entering the horizon)
    horizon : N (Table 4.4: 100)

    Returns
    -------
    dict with ``scenario`` (description) and ``backends``: per variant ``median_ms``, ``p95_ms``, ``max_ms``
    (solve time per control period, first period excluded), ``first_solve_ms``, ``mean_iterations``,
    ``max_iterations`` (NLP iterations; RTI/SQP: SQP steps), ``failures``, ``fallbacks``,
    ``rms_position_diff_vs_ipopt_m`` (RMS over the samples of ||p_backend(t) - p_ipopt(t)|| [m]),
    ``max_position_diff_vs_ipopt_m``, ``first_control_diff_vs_ipopt`` (max |u_backend(0) - u_ipopt(0)| of the
    first, cold solve), ``speedup_vs_ipopt`` (IPOPT median time / backend median time),
    ``rms_tracking_error_m`` (x, y, z) and ``solver`` (what ran, see :func:`_solver_info`).
    """
    steps = positive_int("steps", steps)
    horizon = positive_int("horizon", horizon)
    order = _order(backends)
    runs = {b: _run(_settings(b, horizon), steps) for b in order}
    ref = runs[THESIS_BACKEND][0]
    ref_pos = ref.x[:, _POSITION]
    ipopt_median = _timing(ref)["median_ms"]
    out = {}
    for b in order:
        r, nmpc = runs[b]
        row = _timing(r)
        diff = np.linalg.norm(r.x[:, _POSITION] - ref_pos, axis=1)
        row["rms_position_diff_vs_ipopt_m"] = float(np.sqrt(np.mean(diff**2)))
        row["max_position_diff_vs_ipopt_m"] = float(np.max(diff))
        row["first_control_diff_vs_ipopt"] = float(np.max(np.abs(r.u[0] - ref.u[0])))
        row["speedup_vs_ipopt"] = float(ipopt_median / row["median_ms"])
        err = r.x[:, _POSITION] - r.x_ref[:, _POSITION]
        row["rms_tracking_error_m"] = {name: float(v) for name, v in zip("xyz", np.sqrt(np.mean(err**2, axis=0)))}
        row["solver"] = _solver_info(nmpc)
        out[b] = row
    return {"scenario": _scenario(steps, horizon), "backends": out, "reference_backend": THESIS_BACKEND}


def benchmark_warm_start(backends=BACKENDS, steps: int = 60, horizon: int = 100) -> dict:
    """Iterations and solve times with and without the warm start (4.57)-(4.59), per backend.

    Returns ``{"scenario": ..., "backends": {b: {"warm": {...}, "cold": {...}}}}`` with the statistics of
    :func:`benchmark_single` (``mean_iterations``, ``median_ms``, ...) for ``warm_start=True`` / ``False``.
    Without warm start every problem starts from the cold guess (RTI: iterates the SQP to convergence).
    """
    steps = positive_int("steps", steps)
    horizon = positive_int("horizon", horizon)
    out = {}
    for b in backends:
        out[b] = {name: _timing(_run(_settings(b, horizon, warm_start=warm), steps)[0])
                  for name, warm in (("warm", True), ("cold", False))}
    return {"scenario": _scenario(steps, horizon), "backends": out}


def benchmark_formation(backends=BACKENDS, t_final: float = 10.0, horizon: int = 100, seed: int = 0) -> dict:
    """The three-quadrotor EKF-based NMPC formation (section 5.3) once per backend.

    ``FormationScenario.thesis(controller='nmpc', estimator=True, t_final=t_final,
    nmpc=NMPCSettings(horizon=horizon, backend=b))``, same seed (same noise) for every backend.  Per backend:
    ``wall_s`` (the simulation loop, :attr:`FormationResult.wall_time_s`), ``setup_s`` (building the three
    controllers), ``real_time_factor`` = simulated seconds / ``wall_s``, ``step_ms`` (wall time per control
    period), NMPC ``median_solve_ms`` / ``p95_solve_ms`` over all agents and periods (first excluded),
    ``nmpc_share`` (fraction of the loop spent in ``NMPC.solve``), ``failures`` and
    ``rms_position_diff_vs_ipopt_m`` (all agents).
    """
    from quadlib.simulation.formation import FormationScenario, run_formation

    t_final = positive("t_final", t_final)
    horizon = positive_int("horizon", horizon)
    out, ref_x = {}, None
    for b in _order(backends):
        sc = FormationScenario.thesis(controller="nmpc", estimator=True, t_final=t_final, seed=seed,
                                      nmpc=_settings(b, horizon))
        t0 = time.perf_counter()
        res = run_formation(sc)
        total = time.perf_counter() - t0
        st = res.solve_time[1:] if res.solve_time.shape[0] > 1 else res.solve_time
        st_ms = 1e3 * st[np.isfinite(st)]
        pos = res.x[..., _POSITION]
        if ref_x is None:
            ref_x = pos
        diff = np.linalg.norm(pos - ref_x, axis=-1)
        out[b] = {"wall_s": float(res.wall_time_s), "setup_s": float(total - res.wall_time_s),
                  "real_time_factor": float(t_final / res.wall_time_s),
                  "step_ms": float(1e3 * res.wall_time_s / sc.n_steps),
                  "median_solve_ms": float(np.median(st_ms)), "p95_solve_ms": float(np.percentile(st_ms, 95)),
                  "nmpc_share": float(np.nansum(res.solve_time) / res.wall_time_s),
                  "failures": int(np.sum(res.solve_success == 0)),
                  "rms_position_diff_vs_ipopt_m": float(np.sqrt(np.mean(diff**2)))}
    return {"scenario": {"formation": "FormationScenario.thesis(controller='nmpc', estimator=True)",
                         "agents": 3, "t_final_s": t_final, "dt_s": BENCH_DT, "horizon": horizon, "seed": seed,
                         "timing": "wall clock of the simulation loop (controllers built before)"},
            "backends": out}


def benchmark_ga(population: int = 15, t_final: float = 10.0, seed: int = 0) -> dict:
    """Closed-loop simulations per second of the GA population evaluation, batched vs one at a time.

    ``quadlib.tuning.ga.total_cost`` on ``(population, 8)`` gain arrays on the chapter-4 scenario over ``t_final``
    seconds, once as one batch (how the GA evaluates a generation) and once gain set by gain set:

    * ``stable`` (the headline): gains within +-30 % of the thesis's Table 4.3 (seeded), i.e. a population
      like the GA's later generations, where every closed loop stays bounded;
    * ``box_uniform``: gains uniform in the GA's search box (like its first generation); some closed loops
      diverge, the batch then fails and ``cost_terms`` re-simulates every gain set alone (reported as is).

    Each reports simulations per second, the batch speed-up, how many gain sets diverged (penalty cost) and
    the largest relative difference between the two evaluations.
    """
    from quadlib.control.pd import PDGains
    from quadlib.tuning.ga import GAConfig

    population = positive_int("population", population)
    config = GAConfig(t_final=positive("t_final", t_final))
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(config.lower), np.asarray(config.upper)
    thesis = PDGains.thesis_table_4_3().as_array()
    stable = thesis * rng.uniform(0.7, 1.3, (population, thesis.size))
    box = lo + (hi - lo) * rng.random((population, lo.size))
    return {"population": population, "t_final_s": config.t_final, "dt_s": config.dt,
            "steps_per_simulation": int(round(config.t_final / config.dt)),
            "stable": _ga_speed(stable, config), "box_uniform": _ga_speed(box, config)}


def _ga_speed(gains: np.ndarray, config) -> dict:
    from quadlib.tuning.ga import DIVERGED_COST, total_cost

    reference, x0 = chapter4_reference(), chapter4_x0()
    total_cost(gains[:2], reference, x0, replace(config, t_final=10 * config.dt))      # warm-up (builds)
    t0 = time.perf_counter()
    batched = total_cost(gains, reference, x0, config)
    t_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    single = np.concatenate([total_cost(g[None, :], reference, x0, config) for g in gains])
    t_single = time.perf_counter() - t0
    rel = np.abs(batched - single) / np.maximum(1.0, np.abs(single))
    n = gains.shape[0]
    return {"batched_s": t_batch, "one_at_a_time_s": t_single, "batched_simulations_per_s": n / t_batch,
            "single_simulations_per_s": n / t_single, "batch_speedup": t_single / t_batch,
            "diverged": int(np.sum(single >= DIVERGED_COST)), "max_rel_diff_batched_vs_single": float(np.max(rel))}


def benchmark_study(t_final: float = 5.0, n_seeds: int = 6, workers: int = 2) -> dict:
    """Study throughput (runs/s): the same formation runs (PD and NMPC, EKF on, ``n_seeds`` seeds of
    ``t_final`` s each) serially in this process and on a LocalCluster of ``workers`` single-threaded
    processes (:func:`quadlib.simulation.studies.throughput.measure_throughput`), and the speed-up."""
    from quadlib.simulation.studies import StudyDefinition
    from quadlib.simulation.studies.throughput import measure_throughput

    factors = {"controller": ("pd", "nmpc"), "estimator": (True,)}
    study = StudyDefinition("bench-throughput", "formation", {**factors, "t_final": (positive("t_final", t_final),)},
                            seeds=tuple(range(positive_int("n_seeds", n_seeds))))
    warm_up = StudyDefinition("bench-warm-up", "formation", {**factors, "t_final": (0.5,)}, seeds=(1000,))
    out = measure_throughput(study, warm_up, workers)
    out.update(target_speedup=STUDY_TARGET_SPEEDUP, target_met=out["speedup"] >= STUDY_TARGET_SPEEDUP)
    return out


def _print_study(res: dict) -> None:
    st = res.get("study", {})
    if "speedup" in st:
        load = st["load_average_start"][0], st["load_average_end"][0]
        log.info(f"\n(e) study throughput, {st['n_runs']} formation runs: serial {st['serial_runs_per_s']:.3f} runs/s, "
              f"LocalCluster({st['workers']}) {st['dask_runs_per_s']:.3f} runs/s = {st['speedup']:.2f}x "
              f"(target {st['target_speedup']}x: {'MET' if st['target_met'] else 'not met'}), identical rows "
              f"{st['identical_rows']}, cores used {st['serial_cores_used']:.2f} vs {st['dask_cores_used']:.2f}, "
              f"load {load[0]:.2f} -> {load[1]:.2f}")
    elif "error" in st:
        log.info(f"\nsection study FAILED: {st['error']}")


def study_main(quick: bool = False, output: Path | None = None) -> int:
    """``python -m quadlib bench --only study``: measure :func:`benchmark_study` and update (only) the
    ``study`` section of ``results/bench.json`` (or ``output``)."""
    def measure(res: dict) -> bool:
        ok = _section(res, "study", benchmark_study, **(STUDY_QUICK if quick else STUDY_FULL))
        res["study"]["mode"] = "quick" if quick else "full"
        return ok
    res, ok, path = update_section(output, "study", measure)
    _print_study(res)
    log.info(f"\nwrote {path}")
    return 0 if ok else 1


def _rss_mb() -> float:
    """Current resident set size [MB] (Linux /proc; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


def benchmark_long_run(t_final: float = 600.0, seed: int = 0) -> dict:
    """A long PD formation flight with EKFs (``FormationScenario.thesis('pd', estimator=True)``).

    Reports whether every true and estimated state stayed finite, the largest formation error and EKF
    event counts, the wall time, and memory: resident set size before/after and the process peak, next to
    the size of the result's arrays (what the run is expected to keep).
    """
    from quadlib.simulation.formation import FormationScenario, run_formation

    t_final = positive("t_final", t_final)
    sc = FormationScenario.thesis("pd", estimator=True, t_final=t_final, seed=seed)
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    res = run_formation(sc)
    wall = time.perf_counter() - t0
    rss1 = _rss_mb()
    arrays = [getattr(res, f) for f in ("t", "x", "u", "x_ref", "v_ref", "formation_error", "relative_position",
                                         "distances", "solve_time", "solve_iterations", "solve_cost",
                                         "solve_success", "x_hat", "P_diag", "z", "formation_error_est")]
    nbytes = sum(a.nbytes for a in arrays if a is not None)
    finite = bool(np.isfinite(res.x).all() and np.isfinite(res.x_hat).all() and np.isfinite(res.P_diag).all())
    e = np.linalg.norm(res.formation_error[..., :2], axis=-1)
    half = res.t >= t_final / 2
    return {"t_final_s": t_final, "dt_s": sc.dt, "steps": sc.n_steps, "wall_s": wall,
            "real_time_factor": t_final / wall, "finite": finite,
            "max_formation_error_m": float(np.max(e)), "max_formation_error_second_half_m": float(np.max(e[half])),
            "max_altitude_m": float(np.max(np.abs(res.x[..., State.Z]))),
            "ekf_counters": {a: {k: v for k, v in c.items() if not k.startswith("nmpc")}
                             for a, c in res.counters.items()},
            "rss_before_mb": rss0, "rss_after_mb": rss1, "rss_growth_mb": rss1 - rss0,
            "peak_rss_mb": _peak_rss_mb(), "result_arrays_mb": nbytes / 2**20}


def _scenario(steps: int, horizon: int) -> dict:
    return {"reference": "chapter-4 helix, square yaw (quadlib.vehicle.reference.chapter4_reference)",
            "x0": chapter4_x0().tolist(), "dt_s": BENCH_DT, "steps": steps, "horizon": horizon,
            "weights": "Table 4.4 (Q = diag(1,...,1,0), R = I)", "casadi": ca.__version__,
            "cpu_count": os.cpu_count(), "timing": "wall clock of NMPC.solve per control period, first excluded"}


def machine_info() -> dict:
    """Where the numbers were measured (no timestamps)."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu_count": os.cpu_count(), "usable_cpus": usable, "machine": platform.machine(),
            "processor": platform.processor() or platform.machine(), "system": platform.system(),
            "python": platform.python_version(), "casadi": ca.__version__, "numpy": np.__version__,
            "threads_env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                           "MKL_NUM_THREADS")},
            "jit_cache": str(jit_cache_dir()), "load_average_start": list(os.getloadavg())}


# --- main ------------------------------------------------------------------------------------------------

def evaluate_targets(single: dict, formation: dict, default_backend: str) -> dict:
    """The issue's targets, from the measured numbers (see :data:`TARGETS`)."""
    T, rows = TARGETS, single["backends"]
    out = {}
    if "fatrop" in rows:
        f = rows["fatrop"]
        speed, du = f["speedup_vs_ipopt"], f["first_control_diff_vs_ipopt"]
        out["fatrop_3x_at_ipopt_optimum"] = {"speedup": speed, "first_control_diff": du,
                                             "met": speed >= T["fatrop_speedup"] and du <= T["first_control_diff"]}
    if "rti" in rows:
        speed, rms = rows["rti"]["speedup_vs_ipopt"], rows["rti"]["rms_position_diff_vs_ipopt_m"]
        out["rti_10x_within_1cm"] = {"speedup": speed, "rms_m": rms,
                                     "met": speed >= T["rti_speedup"] and rms <= T["rti_rms_m"],
                                     "stretch_20x_met": speed >= T["rti_speedup_stretch"] and rms <= T["rti_rms_m"]}
    exact = {b: rows[b] for b in ("fatrop", "sqp") if b in rows
             and rows[b]["first_control_diff_vs_ipopt"] <= T["first_control_diff"] and rows[b]["failures"] == 0}
    if exact:
        best = max(exact, key=lambda b: exact[b]["speedup_vs_ipopt"])
        out["exact_backend_7x"] = {"backend": best, "speedup": exact[best]["speedup_vs_ipopt"],
                                   "rms_m": exact[best]["rms_position_diff_vs_ipopt_m"],
                                   "met": exact[best]["speedup_vs_ipopt"] >= T["exact_speedup"]}
    if default_backend in formation.get("backends", {}):
        rtf = formation["backends"][default_backend]["real_time_factor"]
        out["formation_5x_real_time_default_backend"] = {"backend": default_backend, "real_time_factor": rtf,
                                                         "met": rtf >= T["formation_rtf"],
                                                         "stretch_10x_met": rtf >= T["formation_rtf_stretch"]}
    return out


def _section(results: dict, name: str, fn, *args, **kw) -> bool:
    t0 = time.perf_counter()
    try:
        results[name] = fn(*args, **kw)
        ok = True
    except Exception as exc:  # noqa: BLE001 - a broken section is reported, the others still run
        results[name] = {"error": f"{type(exc).__name__}: {exc}"}
        ok = False
    results[name]["section_wall_s"] = time.perf_counter() - t0
    return ok


def _print_tables(res: dict) -> None:
    log.info(f"\n== quadlib bench ({res['mode']}) -- casadi {res['machine']['casadi']}, "
          f"{res['machine']['usable_cpus']} CPUs, load {res['machine']['load_average_start'][0]:.2f}")
    s = res.get("single", {})
    if "backends" in s:
        sc = s["scenario"]
        log.info(f"\n(a) chapter-4 closed loop, N = {sc['horizon']}, {sc['steps']} periods of {sc['dt_s'] * 1e3:.0f} ms")
        log.info(f"{'backend':10s} {'median':>8s} {'p95':>8s} {'max':>8s} {'iters':>6s} {'fail':>4s} "
              f"{'rms dp [m]':>10s} {'du0':>8s} {'speed-up':>8s}  [ms]")
        for b, r in s["backends"].items():
            log.info(f"{b:10s} {r['median_ms']:8.3f} {r['p95_ms']:8.3f} {r['max_ms']:8.3f} {r['mean_iterations']:6.2f} "
                  f"{r['failures']:4d} {r['rms_position_diff_vs_ipopt_m']:10.1e} "
                  f"{r['first_control_diff_vs_ipopt']:8.1e} {r['speedup_vs_ipopt']:7.1f}x")
    f = res.get("formation", {})
    if "backends" in f:
        log.info(f"\n(b) 3-quadrotor EKF + NMPC formation, {f['scenario']['t_final_s']:g} s simulated, "
              f"N = {f['scenario']['horizon']}")
        log.info(f"{'backend':10s} {'wall [s]':>9s} {'RTF':>7s} {'step [ms]':>9s} {'solve med':>9s} {'NMPC %':>7s} "
              f"{'fail':>4s}")
        for b, r in f["backends"].items():
            log.info(f"{b:10s} {r['wall_s']:9.2f} {r['real_time_factor']:6.2f}x {r['step_ms']:9.2f} "
                  f"{r['median_solve_ms']:9.3f} {100 * r['nmpc_share']:6.1f}% {r['failures']:4d}")
    g = res.get("ga", {})
    if "stable" in g:
        log.info(f"\n(c) GA population evaluation ({g['population']} gain sets, {g['t_final_s']:g} s closed loops)")
        for name in ("stable", "box_uniform"):
            r = g[name]
            log.info(f"  {name:12s} batched {r['batched_simulations_per_s']:7.1f} sims/s, one at a time "
                  f"{r['single_simulations_per_s']:6.1f} sims/s ({r['batch_speedup']:.1f}x), "
                  f"diverged {r['diverged']}")
    lr = res.get("long_run", {})
    if "wall_s" in lr:
        log.info(f"\n(d) long PD formation run, {lr['t_final_s']:g} s: finite={lr['finite']}, "
              f"wall {lr['wall_s']:.1f} s, max formation error {lr['max_formation_error_second_half_m']:.3f} m "
              f"(2nd half), RSS {lr['rss_before_mb']:.0f} -> {lr['rss_after_mb']:.0f} MB "
              f"(result arrays {lr['result_arrays_mb']:.0f} MB)")
    elif "skipped" in lr:
        log.info(f"\n(d) long run: skipped ({lr['skipped']})")
    for name in ("single", "formation", "ga", "long_run"):
        if "error" in res.get(name, {}):
            log.info(f"\nsection {name} FAILED: {res[name]['error']}")
    if res.get("targets"):
        log.info("\ntargets" + (" (quick mode: not the target configuration)" if res["mode"] == "quick" else ""))
        for name, t in res["targets"].items():
            extra = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                              for k, v in t.items() if k != "met")
            log.info(f"  {'MET ' if t['met'] else 'not '} {name}: {extra}")


def update_section(output: Path | None, label: str, measure) -> tuple[dict, bool, Path]:
    """results/bench.json (or ``output``) with one section filled by ``measure(results) -> ok``: (results, ok, path)."""
    from quadlib.core.paths import RESULTS_DIR

    path = Path(output) if output is not None else RESULTS_DIR / "bench.json"
    res = json.loads(path.read_text()) if path.exists() else {"mode": f"{label} only", "machine": machine_info()}
    ok = measure(res)
    write_json_atomic(res, path)
    return res, ok, path


def write_json_atomic(obj: dict, path: Path) -> Path:
    """Write ``obj`` as JSON to ``path`` with the package's atomic writer (:func:`quadlib.core.io.atomic_write_text`)."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=True) + "\n")


def main(quick: bool = False, output: Path | None = None) -> int:
    """Run every benchmark in this process, print tables, write ``results/bench.json`` (or ``output``).

    Quick mode (CI) uses N = 20, 20 control periods, a 0.5 s formation and 1 s GA simulations and skips the
    long run.  Returns 0 when every section ran (targets not met are reported, not errors), 1 otherwise.
    """
    from quadlib.core.paths import RESULTS_DIR

    cfg = QUICK if quick else FULL
    default_backend = NMPCSettings().backend
    res: dict = {"mode": "quick" if quick else "full", "machine": machine_info(), "config": dict(cfg),
                 "default_backend": default_backend}
    ok = _section(res, "single", benchmark_single, SINGLE_VARIANTS, cfg["single_steps"], cfg["horizon"])
    ok &= _section(res, "formation", benchmark_formation, BACKENDS, cfg["formation_t_final"], cfg["horizon"])
    ok &= _section(res, "ga", benchmark_ga, cfg["ga_population"], cfg["ga_t_final"])
    if cfg["long_run_t_final"] is None:
        res["long_run"] = {"skipped": "quick mode"}
    else:
        ok &= _section(res, "long_run", benchmark_long_run, cfg["long_run_t_final"])
    if quick:
        res["study"] = {"skipped": "quick mode (python -m quadlib bench --only study --quick)"}
    else:
        ok &= _section(res, "study", benchmark_study, **STUDY_FULL)
    from quadlib.reproduction import bench_formation, bench_solve        # formation speed (issue 15)
    ok &= bench_formation.run_section(res, quick)
    ok &= bench_solve.run_section(res, quick)
    if "backends" in res["single"]:
        res["targets"] = evaluate_targets(res["single"], res["formation"], default_backend)
    res["machine"]["load_average_end"] = list(os.getloadavg())
    path = write_json_atomic(res, Path(output) if output is not None else RESULTS_DIR / "bench.json")
    _print_tables(res)
    _print_study(res)
    bench_formation.print_section(res["formation_speed"])
    bench_solve.print_section(res["solve_overhead"])
    log.info(f"\nwrote {path}")
    return 0 if ok else 1


def main_ga(quick: bool = False, output: Path | None = None, seeds: int = 5) -> int:
    """``python -m quadlib bench ga``: the PD tuners at the thesis's budget (15 x 15) over ``seeds`` seeds,
    written to ``results/ga_comparison.json`` (``quadlib.tuning.comparison.compare_tuners``).

    Quick mode: 3 x 4 budget, 2 seeds, 2 s simulations (a smoke run of the same code).
    """
    from quadlib.core.paths import RESULTS_DIR
    from quadlib.tuning.comparison import compare_tuners
    from quadlib.tuning.ga import GAConfig

    config = GAConfig(generations=3, population=4, t_final=2.0) if quick else GAConfig()
    t0 = time.perf_counter()
    res = compare_tuners(seeds=range(2 if quick else positive_int("seeds", seeds)), config=config)
    res["mode"] = "quick" if quick else "full"
    res["wall_time_s"] = time.perf_counter() - t0
    path = write_json_atomic(res, Path(output) if output is not None else RESULTS_DIR / "ga_comparison.json")
    log.info(f"Table 4.3 gains under the same cost: J_G = {res['thesis_gains_JG']:.4f}; "
          f"budget {res['budget_evaluations']} evaluations, seeds {res['seeds']}")
    for method, m in res["methods"].items():
        log.info(f"  {method:8s} J_G mean {m['mean']:.4f} +- {m['std']:.4f} (min {m['min']:.4f}, max {m['max']:.4f}), "
              f"{m['n_beating_thesis_gains']}/{len(m['final_JG'])} seeds at or below Table 4.3")
    log.info(f"best: {res['best_method']}\nwrote {path}")
    return 0
