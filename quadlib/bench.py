"""Benchmarks of the NMPC backends (issue "fast NMPC"), in one process, on the chapter-4 scenario.

:func:`benchmark_single` runs the same closed loop (helix of section 4.5 with the square yaw signal,
X_0 = (0.3, 0.3, 0, ...), 50 ms control period, Table 4.4 weights) once per backend and reports solve-time
statistics and how far each closed loop departs from the IPOPT one.  :func:`benchmark_warm_start` compares
iterations and solve times with and without the warm start of (4.57)-(4.59).

Both return plain JSON-able dicts (no timestamps, no arrays).  Timing statistics exclude the first control
period (cold start, which also pays one-time solver memory set-up); it is reported separately as
``first_solve_ms``.  Times are wall-clock (``time.perf_counter``) and therefore machine- and load-dependent.
"""
from __future__ import annotations

import os
from dataclasses import replace

import casadi as ca
import numpy as np

from quadlib._validate import positive_int
from quadlib.model import N_STATES, State
from quadlib.nmpc import BACKENDS, NMPC, NMPCController, NMPCSettings
from quadlib.reference import chapter4_reference
from quadlib.sim import Result, run_closed_loop

#: Control period of the benchmark [s] (Table 4.4).
BENCH_DT = 0.05
_POSITION = [State.X, State.Y, State.Z]


def _x0() -> np.ndarray:
    """Section-4.5 initial condition: x = y = 0.3 m, everything else 0."""
    x = np.zeros(N_STATES)
    x[State.X] = x[State.Y] = 0.3
    return x


def _run(settings: NMPCSettings, steps: int) -> Result:
    reference = chapter4_reference()
    controller = NMPCController(NMPC(settings), reference)
    return run_closed_loop(controller, reference, _x0(), steps * settings.dt, settings.dt)


def _timing(result: Result) -> dict:
    t_ms = 1e3 * np.asarray(result.info["solve_time"], dtype=float)
    rest = t_ms[1:] if t_ms.size > 1 else t_ms
    it = np.asarray(result.info["iterations"], dtype=float)
    it_rest = it[1:] if it.size > 1 else it
    return {"median_ms": float(np.median(rest)), "p95_ms": float(np.percentile(rest, 95)),
            "max_ms": float(np.max(rest)), "first_solve_ms": float(t_ms[0]),
            "mean_iterations": float(np.mean(it_rest)), "max_iterations": int(np.max(it_rest)),
            "failures": int(result.counters.get("nmpc_failures", 0)),
            "fallbacks": int(result.counters.get("nmpc_fallbacks", 0))}


def _settings(backend: str, horizon: int, **kw) -> NMPCSettings:
    return replace(NMPCSettings(dt=BENCH_DT, horizon=horizon), backend=backend, **kw)


def benchmark_single(backends=BACKENDS, steps: int = 200, horizon: int = 100) -> dict:
    """Closed-loop benchmark of NMPC ``backends`` on the chapter-4 scenario (one process, sequentially).

    Parameters
    ----------
    backends : backend names of :data:`quadlib.nmpc.BACKENDS`; IPOPT (the thesis's solver) is always run,
        first, as the reference for the position difference and the speed-up
    steps : number of 50 ms control periods (200 = 10 s, which covers the yaw switch entering the horizon)
    horizon : N (Table 4.4: 100)

    Returns
    -------
    dict with ``scenario`` (description) and ``backends``: per backend ``median_ms``, ``p95_ms``, ``max_ms``
    (solve time per control period, first period excluded), ``first_solve_ms``, ``mean_iterations``,
    ``max_iterations`` (NLP iterations; RTI: SQP steps), ``failures``, ``fallbacks``,
    ``rms_position_diff_vs_ipopt_m`` (RMS over the samples of ||p_backend(t) - p_ipopt(t)|| [m]),
    ``speedup_vs_ipopt`` (IPOPT median time / backend median time) and ``rms_tracking_error_m`` (x, y, z).
    """
    steps = positive_int("steps", steps)
    horizon = positive_int("horizon", horizon)
    backends = tuple(backends)
    for b in backends:
        if b not in BACKENDS:
            raise ValueError(f"backends must be drawn from {list(BACKENDS)}, got {b!r}")
    order = ("ipopt",) + tuple(b for b in dict.fromkeys(backends) if b != "ipopt")
    runs = {b: _run(_settings(b, horizon), steps) for b in order}
    ref_pos = runs["ipopt"].x[:, _POSITION]
    ipopt_median = _timing(runs["ipopt"])["median_ms"]
    out = {}
    for b in order:
        r = runs[b]
        row = _timing(r)
        diff = np.linalg.norm(r.x[:, _POSITION] - ref_pos, axis=1)
        row["rms_position_diff_vs_ipopt_m"] = float(np.sqrt(np.mean(diff**2)))
        row["speedup_vs_ipopt"] = float(ipopt_median / row["median_ms"])
        err = r.x[:, _POSITION] - r.x_ref[:, _POSITION]
        row["rms_tracking_error_m"] = {name: float(v) for name, v in zip("xyz", np.sqrt(np.mean(err**2, axis=0)))}
        if b == "rti":
            row["qp_solver"] = _settings(b, horizon).rti_qp_solver
        out[b] = row
    return {"scenario": _scenario(steps, horizon),
            "backends": {b: out[b] for b in order if b in backends or b == "ipopt"},
            "reference_backend": "ipopt"}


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
        if b not in BACKENDS:
            raise ValueError(f"backends must be drawn from {list(BACKENDS)}, got {b!r}")
        out[b] = {name: _timing(_run(_settings(b, horizon, warm_start=warm), steps))
                  for name, warm in (("warm", True), ("cold", False))}
    return {"scenario": _scenario(steps, horizon), "backends": out}


def _scenario(steps: int, horizon: int) -> dict:
    return {"reference": "chapter-4 helix, square yaw (quadlib.reference.chapter4_reference)",
            "x0": _x0().tolist(), "dt_s": BENCH_DT, "steps": steps, "horizon": horizon,
            "weights": "Table 4.4 (Q = diag(1,...,1,0), R = I)", "casadi": ca.__version__,
            "cpu_count": os.cpu_count(), "timing": "wall clock per control period, first period excluded"}
