"""The PD tuners compared at the thesis's budget (issue: the GA must at least match the thesis's own gains).

Every method of :data:`quadlib.tuning.optimizers.SEARCH_METHODS` minimises the same J_G of (4.14)-(4.20)
(:class:`quadlib.tuning.ga.GAConfig`, the ``as_written`` cost by default) on the section-4.5 scenario, with the
same budget of ``generations * population`` closed-loop simulations (15 x 15 = 225: the initial population
counts as the first generation, as in pymoo's GA), over several seeds.  The Table 4.3 gains are scored under the
same cost as the bar to clear; they are never used by a search.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from quadlib.control.pd import PDGains
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.tuning.ga import GAConfig, total_cost, tune_pd
from quadlib.tuning.optimizers import SEARCH_METHODS, SearchSettings
from quadlib.vehicle.reference import chapter4_reference


def compare_tuners(methods=SEARCH_METHODS, seeds=range(5), config: GAConfig = GAConfig(),
                   reference=None, progress: bool = False) -> dict:
    """Run each method for each seed at ``config``'s budget; JSON-able summary plus convergence curves.

    Returns ``{"budget_evaluations", "config", "thesis_gains_JG", "methods": {method: {"final_JG": [...],
    "mean", "std", "min", "max", "n_beating_thesis_gains", "best_gains", "best_by_evaluation": [[...] per
    seed], "n_evaluations": [...]}}, "best_method"}`` (best: lowest mean final J_G).
    """
    reference = reference or chapter4_reference()
    x0 = chapter4_x0()
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must name at least one seed")
    unknown = set(methods) - set(SEARCH_METHODS)
    if unknown:
        raise ValueError(f"methods must be among {SEARCH_METHODS}, got {sorted(unknown)}")
    thesis_jg = float(total_cost(PDGains.thesis_table_4_3().as_array(), reference, x0, config)[0])
    out = {"budget_evaluations": config.generations * config.population, "seeds": seeds,
           "config": {"generations": config.generations, "population": config.population, "w1": config.w1,
                      "w2": config.w2, "t_final_s": config.t_final, "dt_s": config.dt,
                      "thrust_cost": config.thrust_cost, "pd_derivative": config.pd_derivative,
                      "plant_integrator": config.plant_integrator},
           "thesis_gains_JG": thesis_jg, "methods": {}}
    for method in methods:
        finals, curves, evals, best = [], [], [], None
        for seed in seeds:
            result = tune_pd(reference, x0, replace(config, seed=seed, search=SearchSettings(method)),
                             progress=progress)
            finals.append(result.cost)
            curves.append(result.best_by_evaluation)
            evals.append(result.n_simulations)
            if best is None or result.cost < best[0]:
                best = (result.cost, result.gains.as_array().tolist(), seed)
        arr = np.asarray(finals)
        out["methods"][method] = {
            "final_JG": finals, "mean": float(arr.mean()), "std": float(arr.std(ddof=1)) if arr.size > 1 else 0.0,
            "min": float(arr.min()), "max": float(arr.max()),
            "n_beating_thesis_gains": int(np.sum(arr <= thesis_jg)), "n_evaluations": evals,
            "best_gains": best[1], "best_seed": best[2], "best_by_evaluation": curves}
    out["best_method"] = min(out["methods"], key=lambda m: out["methods"][m]["mean"])
    return out
