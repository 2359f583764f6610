"""Formation speed (issue 15, item 4): the EKF-based NMPC formation engine, shared and batched, against its
unshared, unbatched baseline measured in the same process.

``python -m quadlib bench --only formation [--quick]`` runs :func:`benchmark_formation_speed` and merges its
section ``formation_speed`` into ``results/bench.json`` (the other sections are kept); ``make bench`` runs it
with everything else.  Three measurements, each once as the engine runs today (identical agents share one NMPC
build, :data:`quadlib.control.nmpc.core.BUILD_CACHE`; the fleet fuses and predicts every EKF in one call and
builds every follower's reference horizon in one call, :class:`quadlib.simulation.agent.Fleet`) and once as the
baseline (inside ``unshared()`` and ``unbatched()``: every agent builds its own NMPC, steps its own EKF and
builds its own reference horizon).  What both share is not in the ratio: the compiled kernels, the NMPC
solve itself, the leader's reference evaluated ahead (``NMPCController.tabulate``):

* ``thesis``: the thesis's 3-agent EKF-NMPC formation of section 5.3 (``FormationScenario.thesis('nmpc',
  estimator=True)``, 10 s, the notebooks' default backend), best of ``repeats`` runs;
* ``swarm``: 20 NMPC followers in a V behind the leader (:func:`swarm_scenario`), 60 s, EKFs on;
* ``scaling``: the same swarm with 1 .. 20 followers over a shorter run: how the cost per period grows.

Per run: ``setup_s`` (building the controllers and filters, with the NMPC build cache emptied first; the
compiled kernels come from the on-disk JIT cache), ``loop_s`` (the simulation loop), the real-time factor
with and without setup, the NMPC solve per agent and period (``NMPC.solve``'s own wall time) and the rest of
the per-agent cost, the process's CPU seconds and the load average (the machine is shared: a loaded machine
gives this process less than a core, ``cpu_share`` < 1; ``rtf_cpu_with_setup`` = simulated seconds per CPU
second is what a core of its own would give, up to the cache effects of sharing one).  Wall-clock numbers depend on the machine and its
load; the ratios against the baseline are the point.
"""
from __future__ import annotations

import logging
import os
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import numpy as np

from quadlib.control.nmpc.core import BUILD_CACHE, unshared
from quadlib.core.validate import positive, positive_int
from quadlib.simulation.agent import unbatched
from quadlib.vehicle.model import N_STATES, State

#: Sizes of the full and the quick (CI) benchmark.
FULL = {"thesis_t_final": 10.0, "repeats": 7, "swarm_followers": 20, "swarm_t_final": 60.0,
        "scaling_followers": (1, 2, 4, 9, 20), "scaling_t_final": 5.0}
QUICK = {"thesis_t_final": 0.5, "repeats": 1, "swarm_followers": 3, "swarm_t_final": 0.5,
         "scaling_followers": (1, 2), "scaling_t_final": 0.25}
#: Targets of the issue on the 2-core machine: real-time factors of the engine as it runs today.
TARGETS = {"thesis_rtf_without_setup": 30.0, "swarm_rtf_with_setup": 2.0}
#: How far from its slot each follower of :func:`swarm_scenario` starts [m] (x and y).
SWARM_START_OFFSET = 0.3

log = logging.getLogger(__name__)


def swarm_scenario(n_followers: int, t_final: float, seed: int = 0, **overrides):
    """The chapter-5 run with ``n_followers`` NMPC followers in a V (``quadlib.formation.shapes.v_shape``, the
    thesis's spacing and angle), each starting :data:`SWARM_START_OFFSET` m off its slot, EKFs on, NMPC horizons
    and plans not recorded (``record_horizons=False``: at 20 followers they would take about 0.5 GB per minute)."""
    from quadlib.formation.geometry import FormationGeometry
    from quadlib.formation.shapes import v_shape
    from quadlib.simulation.formation import AgentSpec, FormationScenario

    offsets = v_shape(positive_int("n_followers", n_followers)).offsets_array[:, :2]
    followers = []
    for j, offset in enumerate(offsets):
        x0 = np.zeros(N_STATES)
        x0[[State.X, State.Y]] = offset + SWARM_START_OFFSET
        followers.append(AgentSpec(f"F{j + 1}", tuple(x0), "nmpc"))
    base = FormationScenario.thesis(controller="nmpc", estimator=True, t_final=positive("t_final", t_final),
                                    seed=seed, record_horizons=False)
    return replace(base, followers=tuple(followers), geometry=FormationGeometry(offsets=tuple(map(tuple, offsets))),
                   **overrides)


def measure(scenario, baseline: bool, cold: bool = True) -> dict:
    """One run of ``scenario`` as the engine runs today (``baseline=False``) or unshared and unbatched; ``cold``
    empties the NMPC build cache first (else the run finds the builds of the previous one, as a second
    formation of a notebook does)."""
    from quadlib.simulation.formation import run_formation

    if cold:
        BUILD_CACHE.clear()                               # the setup builds what a new process would build
    with ExitStack() as stack:
        if baseline:
            stack.enter_context(unshared())
            stack.enter_context(unbatched())
        load0, cpu0, t0 = os.getloadavg()[0], time.process_time(), time.perf_counter()
        res = run_formation(scenario)
        total, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    n_agents, n_steps, t_final = res.x.shape[1], scenario.n_steps, float(scenario.t_final)
    loop = float(res.wall_time_s)
    per_agent_ms = 1e3 * loop / (n_agents * n_steps)
    solve_ms = 1e3 * float(np.nanmean(res.solve_time))
    return {"agents": n_agents, "t_final_s": t_final, "steps": n_steps, "setup_s": total - loop, "loop_s": loop,
            "total_s": total, "rtf_without_setup": t_final / loop, "rtf_with_setup": t_final / total,
            "per_agent_period_ms": per_agent_ms, "nmpc_solve_per_agent_period_ms": solve_ms,
            "rest_per_agent_period_ms": per_agent_ms - solve_ms, "nmpc_share": solve_ms / per_agent_ms,
            "cpu_s": cpu, "cpu_share": cpu / total, "rtf_cpu_with_setup": t_final / cpu, "load_average": [load0, os.getloadavg()[0]],
            "nmpc_failures": int(np.sum(res.solve_success == 0)), "_x": res.x}


def _pair(scenario, repeats: int = 1, warm: bool = False) -> dict:
    """The engine and its baseline on ``scenario`` (best of ``repeats`` runs each, by total time), the ratios,
    and how far apart their trajectories are (they compute the same thing); with ``warm`` also the engine
    run again with its builds cached (``engine_warm``: setup without building, CPU seconds of the loop)."""
    def best(baseline: bool, cold: bool = True) -> dict:
        runs = [measure(scenario, baseline, cold) for _ in range(repeats)]
        return min(runs, key=lambda r: r["total_s"])
    base, fast = best(True), best(False)
    diff = float(np.max(np.abs(fast.pop("_x") - base.pop("_x"))))
    out = {}
    if warm:
        out["engine_warm"] = best(False, cold=False)
        out["engine_warm"].pop("_x")
    return {**out, "engine": fast, "baseline": base, "max_state_difference": diff,
            "speedup_loop": base["loop_s"] / fast["loop_s"], "speedup_setup": base["setup_s"] / fast["setup_s"],
            "speedup_total": base["total_s"] / fast["total_s"]}


def benchmark_formation_speed(thesis_t_final: float = 10.0, repeats: int = 3, swarm_followers: int = 20,
                              swarm_t_final: float = 60.0, scaling_followers=(1, 2, 4, 9, 20),
                              scaling_t_final: float = 5.0, seed: int = 0) -> dict:
    """The ``formation_speed`` section (module docstring): ``thesis``, ``swarm`` and ``scaling`` rows, the
    targets and the machine's load."""
    from quadlib.simulation.formation import FormationScenario

    repeats = positive_int("repeats", repeats)
    load0 = list(os.getloadavg())
    measure(swarm_scenario(1, 0.1, seed), baseline=False)     # warm-up: imports, JIT files, lazily built functions
    thesis = FormationScenario.thesis(controller="nmpc", estimator=True, t_final=positive("thesis_t_final",
                                                                                         thesis_t_final), seed=seed)
    out = {"thesis": {"scenario": "FormationScenario.thesis(controller='nmpc', estimator=True), backend "
                                  f"{thesis.nmpc.backend!r}, N = {thesis.nmpc.horizon}", **_pair(thesis, repeats, warm=True)}}
    out["swarm"] = {"scenario": f"swarm_scenario({swarm_followers}) (EKF + NMPC followers in a V)",
                    **_pair(swarm_scenario(swarm_followers, swarm_t_final, seed))}
    out["scaling"] = [{"followers": n, **_pair(swarm_scenario(n, scaling_t_final, seed))} for n in scaling_followers]
    rtf3, rtf20 = out["thesis"]["engine"]["rtf_without_setup"], out["swarm"]["engine"]["rtf_with_setup"]
    out["targets"] = {
        "thesis_30x_without_setup": {"real_time_factor": rtf3, "met": rtf3 >= TARGETS["thesis_rtf_without_setup"],
                                     "with_setup": out["thesis"]["engine"]["rtf_with_setup"],
                                     "per_cpu_second": out["thesis"]["engine_warm"]["rtf_cpu_with_setup"]},
        "swarm_2x_with_setup": {"followers": swarm_followers, "t_final_s": swarm_t_final, "real_time_factor": rtf20,
                                "met": rtf20 >= TARGETS["swarm_rtf_with_setup"],
                                "per_cpu_second": out["swarm"]["engine"]["rtf_cpu_with_setup"]}}
    out["load_average_start"], out["load_average_end"] = load0, list(os.getloadavg())
    out["cpu_count"] = os.cpu_count()
    return out


def _row(name: str, r: dict) -> str:
    e, b = r["engine"], r["baseline"]
    return (f"{name:22s} {e['agents']:3d} {e['rtf_without_setup']:7.1f}x {e['rtf_with_setup']:7.1f}x "
            f"{e['setup_s']:7.2f} {e['per_agent_period_ms']:7.3f} {e['nmpc_solve_per_agent_period_ms']:7.3f} "
            f"{e['cpu_share']:5.2f} | {b['rtf_with_setup']:6.1f}x {r['speedup_loop']:5.1f}x {r['speedup_setup']:6.1f}x "
            f"{r['speedup_total']:5.1f}x")


def print_section(section: dict) -> None:
    """The terminal table of the ``formation_speed`` section."""
    if "error" in section:
        log.info(f"\nsection formation_speed FAILED: {section['error']}")
        return
    log.info("\n(f) formation speed: shared NMPC builds + batched EKFs vs every agent on its own (same process)")
    log.info(f"{'run':22s} {'n':>3s} {'RTF':>8s} {'RTF+set':>8s} {'setup':>7s} {'ms/a/T':>7s} {'solve':>7s} "
             f"{'cpu':>5s} | {'base':>7s} {'loop':>6s} {'setup':>7s} {'total':>6s}")
    log.info(_row("thesis (3 agents)", section["thesis"]))
    w = section["thesis"]["engine_warm"]
    log.info(f"  thesis again, builds cached: setup {w['setup_s']:.3f} s, {w['rtf_with_setup']:.1f}x real time, "
             f"{w['rtf_cpu_with_setup']:.1f} simulated s per CPU s")
    log.info(_row("swarm", section["swarm"]))
    for r in section["scaling"]:
        log.info(_row(f"scaling, {r['followers']} followers", r))
    for name, t in section["targets"].items():
        cpu = f" ({t['per_cpu_second']:.1f} simulated s per CPU s)" if "per_cpu_second" in t else ""
        log.info(f"  {'MET ' if t['met'] else 'not '} {name}: real-time factor {t['real_time_factor']:.1f}x{cpu}")
    log.info(f"  load average {section['load_average_start'][0]:.2f} -> {section['load_average_end'][0]:.2f} "
             f"on {section['cpu_count']} CPUs")


def markdown_table(section: dict) -> str:
    """The README's table of the section (engine and baseline per run, ratios), from the measured numbers."""
    lines = ["| run | agents | real-time factor (loop / with setup) | setup [s] | per agent and period: all / NMPC solve "
             "[ms] | baseline: real-time factor (loop / with setup), setup [s] | speed-up loop / setup / total | CPU share |",
             "|---|---|---|---|---|---|---|---|"]
    rows = [("thesis, 10 s" if section["mode"] == "full" else "thesis", section["thesis"]),
            ("swarm, 60 s" if section["mode"] == "full" else "swarm", section["swarm"])]
    rows += [(f"{r['followers']} follower{'s' if r['followers'] > 1 else ''}, {r['engine']['t_final_s']:g} s", r)
             for r in section["scaling"]]
    for name, r in rows:
        e, b = r["engine"], r["baseline"]
        lines.append(f"| {name} | {e['agents']} | {e['rtf_without_setup']:.1f}x / {e['rtf_with_setup']:.1f}x | "
                     f"{e['setup_s']:.2f} | {e['per_agent_period_ms']:.2f} / {e['nmpc_solve_per_agent_period_ms']:.2f} | "
                     f"{b['rtf_without_setup']:.1f}x / {b['rtf_with_setup']:.1f}x, {b['setup_s']:.2f} | "
                     f"{r['speedup_loop']:.1f}x / {r['speedup_setup']:.1f}x / {r['speedup_total']:.1f}x | "
                     f"{e['cpu_share']:.2f} |")
    return "\n".join(lines)


def run_section(results: dict, quick: bool) -> bool:
    """Measure the section into ``results['formation_speed']``; ``False`` (and the error) if it failed."""
    t0 = time.perf_counter()
    try:
        results["formation_speed"] = {"mode": "quick" if quick else "full",
                                      **benchmark_formation_speed(**(QUICK if quick else FULL))}
        ok = True
    except Exception as exc:  # noqa: BLE001 - a broken section is reported, the others still run
        results["formation_speed"] = {"error": f"{type(exc).__name__}: {exc}"}
        ok = False
    results["formation_speed"]["section_wall_s"] = time.perf_counter() - t0
    return ok


def main(quick: bool = False, output: Path | None = None) -> int:
    """``python -m quadlib bench --only formation``: measure the section and merge it into ``results/bench.json``
    (or ``output``), keeping the file's other sections."""
    from quadlib.reproduction.bench import update_section

    res, ok, path = update_section(output, "formation", lambda results: run_section(results, quick))
    print_section(res["formation_speed"])
    if ok:
        log.info("\n" + markdown_table(res["formation_speed"]))
    log.info(f"\nwrote {path}")
    return 0 if ok else 1
