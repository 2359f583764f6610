"""NMPC solve overhead (issue 15, item 4): one ``'rti'`` NMPC solve against its compiled Riccati kernel, one process.

The default backend's solve is one call of the compiled Riccati kernel
(:class:`quadlib.control.nmpc.riccati.RiccatiKernel`) plus the Python around it: the checks of the feedback
state and the reference, the warm start (4.57)-(4.59), the parameter vector, the active-set test, the
finite-output checks and the :class:`~quadlib.control.nmpc.core.NMPCSolution`.  :func:`benchmark_solve` times,
interleaved in rounds in this process, ``NMPC.solve`` repeated at one state of the chapter-4 closed loop (the
warm start restored before every call, so that every call does the same work) and the kernel call alone; the
difference is the Python overhead of a solve.

``python -m quadlib bench --only solve [--quick]`` merges the section ``solve_overhead`` into
``results/bench.json``.  :func:`compare_checkouts` (``python -m quadlib.reproduction.bench_solve --against DIR``)
compares this checkout with another one (e.g. ``git worktree add --detach /tmp/mainref main``): worker processes
of the two alternate, each measuring :func:`benchmark_solve` and the thesis's 3-agent EKF-NMPC formation loop
(``run_formation(...).wall_time_s``); it reports the best of each and whether the two computed bit-identical
trajectories.  Wall-clock numbers depend on the machine and its load; the ratios are the point.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: Sizes of the full and the quick (CI) benchmark: N, closed-loop periods before the timed state, solves per
#: round, rounds.
FULL = {"horizon": 100, "warm_periods": 40, "calls": 200, "rounds": 15}
QUICK = {"horizon": 20, "warm_periods": 5, "calls": 20, "rounds": 3}
#: Control period [s] (Table 4.4, the benchmarks' BENCH_DT).
DT = 0.05
#: Thesis formation runs per worker of :func:`compare_checkouts` (the best one counts).
FORMATION_REPEATS = 3

log = logging.getLogger(__name__)


def _timed(fn, calls: int) -> float:
    """Mean wall time of ``calls`` calls of ``fn()`` [s]."""
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls


def benchmark_solve(horizon: int = 100, warm_periods: int = 40, calls: int = 200, rounds: int = 15) -> dict:
    """Per-call wall time of ``NMPC.solve`` (default backend) and of its Riccati kernel call alone [us].

    The chapter-4 closed loop (helix, N = ``horizon``, 50 ms) runs ``warm_periods`` periods; at its last state the
    solve is repeated ``calls`` times per round (its warm start restored before each), then the kernel alone, for
    ``rounds`` rounds.  Reported: the best round (``*_us``) and the median round (``*_median_us``) of each, the
    overhead (solve minus kernel) and whether every repeated solve gave the same control bit for bit.
    """
    from quadlib.control.nmpc import NMPC, NMPCController, NMPCSettings
    from quadlib.core.validate import positive_int
    from quadlib.simulation.closed_loop import run_closed_loop
    from quadlib.simulation.scenarios import chapter4_x0
    from quadlib.vehicle.reference import chapter4_reference

    horizon, warm_periods = positive_int("horizon", horizon), positive_int("warm_periods", warm_periods)
    calls, rounds = positive_int("calls", calls), positive_int("rounds", rounds)
    settings = NMPCSettings(horizon=horizon, dt=DT)
    reference = chapter4_reference()
    nmpc = NMPC(settings)
    controller = NMPCController(nmpc, reference)
    result = run_closed_loop(controller, reference, chapter4_x0(), warm_periods * DT, DT)
    x, t = result.x[-1], warm_periods * DT
    x_ref = reference.states(t + DT * np.arange(horizon + 1))
    start = nmpc.iterate
    kernel = nmpc.backend.kernel
    if kernel is None:
        raise ValueError(f"the default backend {settings.backend!r} has no Riccati kernel to compare with")
    first = nmpc.solve(x, x_ref).u
    controls = []

    def solve() -> None:
        nmpc.iterate = start
        controls.append(nmpc.solve(x, x_ref).u)

    solve_s, kernel_s = [], []
    for _ in range(rounds):                           # interleaved: both see the same load
        controls.clear()
        solve_s.append(_timed(solve, calls))
        kernel_s.append(_timed(kernel._call, calls))
        identical = all(np.array_equal(u, first) for u in controls)
        if not identical:
            break
    solve_us, kernel_us = 1e6 * np.array(solve_s), 1e6 * np.array(kernel_s)
    best_solve, best_kernel = float(solve_us.min()), float(kernel_us.min())
    return {"backend": settings.backend, "horizon": horizon, "calls_per_round": calls,
            "rounds": rounds, "solve_us": best_solve, "kernel_us": best_kernel,
            "overhead_us": best_solve - best_kernel, "solve_over_kernel": best_solve / best_kernel,
            "solve_median_us": float(np.median(solve_us)), "kernel_median_us": float(np.median(kernel_us)),
            "overhead_median_us": float(np.median(solve_us - kernel_us)), "identical_repeats": identical,
            "kernel": kernel.how, "load_average": list(os.getloadavg())}


def _thesis_formation(t_final: float = 10.0):
    from quadlib.simulation.formation import FormationScenario, run_formation

    return run_formation(FormationScenario.thesis(controller="nmpc", estimator=True, t_final=t_final))


def _worker(out: Path, quick: bool) -> None:
    """One measurement of this process's quadlib (see :func:`compare_checkouts`), written to ``out`` (.json + .npz)."""
    import quadlib

    cfg, t_final = (QUICK, 0.5) if quick else (FULL, 10.0)
    _thesis_formation(t_final)                          # warm-up: builds, JIT files, lazily made functions
    formation = min((_thesis_formation(t_final) for _ in range(FORMATION_REPEATS)), key=lambda r: r.wall_time_s)
    res = {"quadlib": str(Path(quadlib.__file__).parent), "formation_loop_s": float(formation.wall_time_s),
           "formation_solve_ms": 1e3 * float(np.nanmean(formation.solve_time)), **benchmark_solve(**cfg)}
    np.savez(out.with_suffix(".npz"), x=formation.x, u=formation.u, cost=formation.solve_cost)
    out.with_suffix(".json").write_text(json.dumps(res))


def compare_checkouts(other: Path, rounds: int = 5, quick: bool = False) -> dict:
    """This checkout against the checkout ``other`` (a folder holding a ``quadlib`` package): ``rounds`` worker
    processes each, alternating, with the same Python; the best formation loop and solve of each side, their
    ratios, and whether the thesis formation's states, inputs and NMPC costs are bit-identical."""
    from quadlib.core.validate import positive_int

    here = Path(__file__).resolve().parents[2]
    other = Path(other).resolve()
    if not (other / "quadlib" / "__init__.py").is_file():
        raise ValueError(f"other must be a checkout with a quadlib package, got {str(other)!r}")
    rounds = positive_int("rounds", rounds)
    sides = {"this": here, "other": other}
    runs: dict[str, list[dict]] = {name: [] for name in sides}
    arrays = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for name, root in sides.items():
                out = Path(tmp) / f"{name}{r}"
                env = {**os.environ, "PYTHONPATH": str(root)}
                subprocess.run([sys.executable, __file__, "--worker", str(out)] + (["--quick"] if quick else []),
                               env=env, check=True, cwd=tmp)
                runs[name].append(json.loads(out.with_suffix(".json").read_text()))
                with np.load(out.with_suffix(".npz")) as data:
                    arrays.setdefault(name, {k: data[k] for k in data.files})
        if not all(Path(run["quadlib"]) == root / "quadlib" for name, root in sides.items() for run in runs[name]):
            raise RuntimeError("a worker did not import the quadlib of its checkout")
    keys = ("formation_loop_s", "formation_solve_ms", "solve_us", "kernel_us")
    best = {name: {key: min(r[key] for r in rs) for key in keys} for name, rs in runs.items()}
    for name, rs in runs.items():              # overhead: best solve - best kernel; and the runs' median rounds
        best[name]["overhead_us"] = best[name]["solve_us"] - best[name]["kernel_us"]
        best[name]["overhead_median_us"] = float(np.median([r["overhead_median_us"] for r in rs]))
    a, b = arrays["this"], arrays["other"]
    difference = {k: float(np.nanmax(np.abs(a[k] - b[k]))) if a[k].shape == b[k].shape else float("inf") for k in a}
    return {"this": str(here), "other": str(other), "rounds": rounds, "best": best, "runs": runs,
            "formation_loop_ratio": best["other"]["formation_loop_s"] / best["this"]["formation_loop_s"],
            "solve_ratio": best["other"]["solve_us"] / best["this"]["solve_us"],
            "max_difference": difference,
            "bit_identical": all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)}


def run_section(results: dict, quick: bool) -> bool:
    """Measure the section into ``results['solve_overhead']``; ``False`` (and the error) if it failed."""
    try:
        results["solve_overhead"] = {"mode": "quick" if quick else "full", **benchmark_solve(**(QUICK if quick else FULL))}
        return True
    except Exception as exc:  # noqa: BLE001 - a broken section is reported, the others still run
        results["solve_overhead"] = {"error": f"{type(exc).__name__}: {exc}"}
        return False


def print_section(section: dict) -> None:
    """The terminal lines of the ``solve_overhead`` section."""
    if "error" in section:
        log.info(f"\nsection solve_overhead FAILED: {section['error']}")
        return
    s = section
    log.info(f"\n(g) one {s['backend']!r} NMPC.solve (N = {s['horizon']}) vs its Riccati kernel call (same process, best of "
             f"{s['rounds']} rounds of {s['calls_per_round']}): solve {s['solve_us']:.1f} us, kernel {s['kernel_us']:.1f} us, "
             f"Python overhead {s['overhead_us']:.1f} us (median round {s['overhead_median_us']:.1f} us), "
             f"solve/kernel {s['solve_over_kernel']:.2f}; repeated solves identical: {s['identical_repeats']}")


def main(quick: bool = False, output: Path | None = None) -> int:
    """``python -m quadlib bench --only solve``: measure the section and merge it into ``results/bench.json``
    (or ``output``), keeping the file's other sections."""
    from quadlib.reproduction.bench import update_section

    res, ok, path = update_section(output, "solve", lambda results: run_section(results, quick))
    print_section(res["solve_overhead"])
    log.info(f"\nwrote {path}")
    return 0 if ok else 1


def _cli(argv=None) -> int:
    parser = argparse.ArgumentParser(description="NMPC solve overhead; --against DIR: this checkout vs another one")
    parser.add_argument("--against", type=Path, help="the other checkout (a folder holding a quadlib package)")
    parser.add_argument("--rounds", type=int, default=5, help="worker processes per checkout (alternating)")
    parser.add_argument("--quick", action="store_true", help="short runs (a smoke test of the comparison)")
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        _worker(args.worker, args.quick)
        return 0
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.against is None:
        return main(quick=args.quick)
    res = compare_checkouts(args.against, args.rounds, args.quick)
    for name, rs in res["runs"].items():
        for r in rs:
            log.info(f"{name:5s} {r['quadlib']}: formation loop {r['formation_loop_s']:.3f} s (NMPC solve "
                     f"{r['formation_solve_ms']:.3f} ms per agent and period), solve {r['solve_us']:.1f} us, kernel "
                     f"{r['kernel_us']:.1f} us, load {r['load_average'][0]:.2f}")
    log.info(json.dumps({k: v for k, v in res.items() if k != "runs"}, indent=2))
    return 0 if res["bit_identical"] else 1


if __name__ == "__main__":
    sys.exit(_cli())
