"""How close each profile comes to the thesis's cells: the evidence behind the ``as_run`` hypotheses.

:func:`score_profile` measures how close a profile's tables come to the thesis's cells, :func:`candidate_scores`
scores each candidate metric definition, :func:`ablation` turns each switch off alone, :func:`table_evidence`
does it for one table from a notebook's own runs (``scores_<table>.json``), and :func:`evidence` gathers it all
(``results/profile_evidence.json``, :func:`write_evidence`).  The runs (:class:`RunCache`) use the Table 4.3 and
5.1 gains under both profiles, so that the profile, not the tuning, is what differs.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from quadlib.reproduction.metrics import ERROR_DEFINITIONS, SETTLING_DEFINITIONS
from quadlib.reproduction.profiles import (_USES_EKF, AS_RUN, AS_WRITTEN, CHAPTER4_TABLES, CHAPTER5_NOT_WIRED,
                                           CHAPTER5_TABLES, DROPPED_SWITCHES, FULL_STATE_TABLES, PROFILES,
                                           SCORED_METRICS, SWITCHES, Profile, describe, follower_lag_pct,
                                           get_profile, inferred_w2, profile_runs, profile_table, run_chapter4,
                                           run_chapter5, with_switch, without_switch)
from quadlib.reproduction.results import thesis_reported


def score_cells(ours: dict, table_keys=FULL_STATE_TABLES, metrics=SCORED_METRICS) -> dict:
    """Distance of ``ours`` (``{table key: {controller: {axis: {metric: value}}}}``) to the thesis's cells.

    Returns ``n_cells``, ``n_within_factor_2`` (0.5 <= ours/thesis <= 2), ``median_abs_log10`` (median over
    the cells of |log10(ours / thesis)|; a zero or infinite value of ours counts as infinitely far) and the
    ``cells`` themselves.  Cells where the thesis prints 0 cannot be scored on a ratio and are left out.
    """
    thesis = thesis_reported()
    cells = []
    for key in table_keys:
        for controller, axes in ours[key].items():
            for axis, values in axes.items():
                for metric in metrics:
                    ref = thesis[key][controller][axis].get(metric)
                    if ref is None or ref == 0:
                        continue
                    mine = values[metric]
                    ok = mine is not None and math.isfinite(mine) and mine > 0
                    dist = abs(math.log10(mine / ref)) if ok else math.inf
                    cells.append({"table": key, "controller": controller, "axis": axis, "metric": metric,
                                  "thesis": ref, "ours": mine, "abs_log10": dist})
    dists = [c["abs_log10"] for c in cells]
    return {"n_cells": len(cells), "n_within_factor_2": sum(d <= math.log10(2) for d in dists),
            "median_abs_log10": float(np.median(dists)) if dists else math.nan, "cells": cells}


def score_profile(profile: Profile | str, tables=FULL_STATE_TABLES, runs: dict | None = None,
                  error_definition: str | None = None, settling_definition: str | None = None,
                  metrics=SCORED_METRICS, seed: int = 0) -> dict:
    """Run ``profile`` (or reuse ``runs`` from :func:`profile_runs`) and score its tables (:func:`score_cells`).

    Returns the score, the profile, its tables and the switches its chapter-5 runs could not apply.
    """
    profile = get_profile(profile) if isinstance(profile, str) else profile
    runs = runs if runs is not None else profile_runs(profile, tables, seed)
    ours = {key: profile_table(profile, key, runs[key], error_definition, settling_definition) for key in tables}
    score = score_cells(ours, tables, metrics)
    score["profile"] = describe(profile)
    score["tables"] = ours
    score["not_applied_in_chapter_5"] = [f for f in CHAPTER5_NOT_WIRED if getattr(profile, f) != getattr(AS_WRITTEN, f)
                                         and any(k in CHAPTER5_TABLES for k in tables)]
    return score


#: Profile fields the runs of each controller depend on (the others only change how runs are measured or
#: tuned): the NMPC has no PD, the formation's leader reference has no yaw step.
RUN_FIELDS = {
    "chapter_4": {"PD": ("pd_derivative", "plant_integrator", "t_final", "yaw_first_step", "ekf_q_time_basis"),
                  "NMPC": ("plant_integrator", "t_final", "yaw_first_step", "ekf_q_time_basis")},
    "chapter_5": {"PD": ("pd_derivative", "plant_integrator", "t_final", "ekf_q_time_basis"),
                  "NMPC": ("plant_integrator", "t_final", "ekf_q_time_basis")},
}


class RunCache:
    """The runs of profiles, made once per table, controller and value of the fields those runs depend on
    (:data:`RUN_FIELDS`); ``preset`` runs (e.g. loaded from a notebook's cache) are used as they are."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self._runs: dict[tuple, object] = {}

    def _key(self, profile: Profile, table: str, controller: str) -> tuple:
        if table not in _USES_EKF:
            raise ValueError(f"tables must be among {sorted(_USES_EKF)}, got {table!r}")
        chapter = "chapter_4" if table in CHAPTER4_TABLES else "chapter_5"
        used = [f for f in RUN_FIELDS[chapter][controller] if _USES_EKF[table] or f != "ekf_q_time_basis"]
        return (chapter, controller, _USES_EKF[table]) + tuple(getattr(profile, f) for f in used)

    def preset(self, profile: Profile, table: str, controller: str, run) -> None:
        """Use ``run`` for ``table``'s ``controller`` run under ``profile``."""
        self._runs[self._key(profile, table, controller)] = run

    def get(self, profile: Profile, tables) -> dict[str, dict]:
        out = {}
        for key in tables:
            out[key] = {}
            for controller in ("PD", "NMPC"):
                k = self._key(profile, key, controller)
                if k not in self._runs:
                    run = run_chapter4 if key in CHAPTER4_TABLES else run_chapter5
                    self._runs[k] = run(profile, controller, _USES_EKF[key], seed=self.seed)
                out[key][controller] = self._runs[k]
        return out

    @property
    def n_runs(self) -> int:
        return len(self._runs)


def candidate_scores(profiles=("as_written", "as_run"), tables=FULL_STATE_TABLES, seed: int = 0,
                     cache: RunCache | None = None) -> dict:
    """Each Error (%) candidate scored on the Error cells and each T_r candidate on the T_r cells, per profile.

    Returns ``{profile: {"error_pct": {definition: score}, "tr5_s": {definition: score}}}`` (scores without
    their cells).  The runs of a profile are made once and measured by every definition.
    """
    cache = cache or RunCache(seed)
    out = {}
    for name in profiles:
        profile = get_profile(name) if isinstance(name, str) else name
        runs = cache.get(profile, tables)
        out[profile.name] = {
            "error_pct": {d: _summary(score_profile(profile, tables, runs, error_definition=d, metrics=("error_pct",)))
                          for d in ERROR_DEFINITIONS},
            "tr5_s": {d: _summary(score_profile(profile, tables, runs, settling_definition=d, metrics=("tr5_s",)))
                      for d in SETTLING_DEFINITIONS},
        }
    return out


def ablation(profile: Profile | str = "as_run", tables=FULL_STATE_TABLES, seed: int = 0,
             cache: RunCache | None = None) -> dict:
    """Score of ``profile``, of ``profile`` with each switch of :data:`SWITCHES` turned off alone, and with
    each of :data:`DROPPED_SWITCHES` turned on alone."""
    profile = get_profile(profile) if isinstance(profile, str) else profile
    cache = cache or RunCache(seed)

    def score(p: Profile) -> dict:
        return _summary(score_profile(p, tables, cache.get(p, tables)))

    out = {"all switches": score(profile)}
    for switch in SWITCHES:
        out[f"without {switch.name}"] = score(without_switch(profile, switch.name))
    for switch in DROPPED_SWITCHES:
        out[f"with {switch.name}"] = score(with_switch(profile, switch.name))
    return out


def length_sweep(profile: Profile | str = "as_run", lengths=(15.0, 20.0, 25.0, 30.0, 40.0, 60.0),
                 tables=("table_4_5_full_state",), seed: int = 0, cache: RunCache | None = None) -> dict:
    """Distance to the thesis's cells of ``profile`` run for each simulation length [s] (the others unchanged)."""
    profile = get_profile(profile) if isinstance(profile, str) else profile
    cache = cache or RunCache(seed)
    out = {}
    for t in lengths:
        p = replace(profile, t_final=float(t))
        out[f"{t:g}"] = _summary(score_profile(p, tables, cache.get(p, tables)))
    return out


def table_evidence(profile: Profile | str, table: str, runs: dict, seed: int = 0, ablate: bool = True) -> dict:
    """What a notebook writes beside one of its tables (``scores_<table>.json``): the distance of the table's
    cells to the thesis's (``score``), the distance of each metric candidate (``candidates``, measured on the
    same ``runs`` = ``{"PD": run, "NMPC": run}``) and, for a full-state table under ``as_run``, the ``ablation``
    (each switch turned off alone: the runs a switch changes are re-made with the Table 4.3 / 5.1 gains, the
    others reused; ``ablate=False`` skips it, e.g. in a notebook's quick mode, whose runs are shorter than the
    profile's).  Summaries only (no cells)."""
    profile = get_profile(profile) if isinstance(profile, str) else profile
    cache = RunCache(seed)
    for controller, run in runs.items():
        cache.preset(profile, table, controller, run)
    out = {"profile": profile.name, "table": table,
           "score": _summary(score_profile(profile, (table,), cache.get(profile, (table,)))),
           "candidates": candidate_scores((profile,), (table,), cache=cache)[profile.name]}
    if ablate and profile == AS_RUN and not _USES_EKF[table]:
        out["ablation"] = ablation(profile, (table,), cache=cache)
    out["n_runs"] = cache.n_runs
    return out


#: Table groups of :func:`evidence`: the noise-free tables of each chapter, and the EKF-based ones.
EVIDENCE_GROUPS = {"table_4_5": ("table_4_5_full_state",), "table_5_3": ("table_5_3_follower_full_state",),
                   "tables_4_5_and_5_3": FULL_STATE_TABLES, "table_4_6": ("table_4_6_ekf",),
                   "table_5_4": ("table_5_4_follower_ekf",)}


def evidence(seed: int = 0, groups=tuple(EVIDENCE_GROUPS)) -> dict:
    """Everything the report needs to judge the profiles: per table group the score and cells of each profile,
    the metric candidates and the ablation; the length sweep; the inferred w2 and what the other readings of
    (4.17) would need; the analytic follower z cell.  JSON-able (``quadlib.reproduction.results.write_json``)."""
    from quadlib.formation.follower_pd import FollowerPDGains

    cache = RunCache(seed)
    out: dict = {"seed": seed, "profiles": {n: describe(p) for n, p in PROFILES.items()},
                 "switches": [{"name": s.name, "values": s.values, "evidence": s.evidence, "verdict": s.verdict,
                               "adopted": s in SWITCHES} for s in SWITCHES + DROPPED_SWITCHES],
                 "chapter_5_not_wired": list(CHAPTER5_NOT_WIRED), "groups": {}}
    for group in groups:
        tables = EVIDENCE_GROUPS[group]
        scores = {n: score_profile(p, tables, cache.get(p, tables)) for n, p in PROFILES.items()}
        out["groups"][group] = {"tables": list(tables), "scores": scores,
                                "candidates": candidate_scores(tuple(PROFILES), tables, cache=cache),
                                "ablation": ablation(AS_RUN, tables, cache=cache)}
    out["length_sweep_table_4_5"] = length_sweep(AS_RUN, cache=cache)
    w2 = {"as_run (inferred)": inferred_w2(AS_RUN)}
    for label, p in (("as_run with the corrective thrust term", replace(AS_RUN, ga_thrust_cost="corrective")),
                     ("as_written with the literal thrust term", replace(AS_WRITTEN, ga_thrust_cost="literal")),
                     ("as_written", AS_WRITTEN)):
        try:
            w2[label] = inferred_w2(p)
        except ValueError as exc:
            w2[label] = str(exc)
    out["w2_from_min_JG_1_2821"] = w2
    g = FollowerPDGains.thesis_table_5_1()
    out["follower_z_lag_pct_analytic"] = {"ours": follower_lag_pct(g.kp_z, g.kd_z, t_final=AS_RUN.t_final),
                                          "thesis": thesis_reported()["table_5_3_follower_full_state"]["PD"]["z"]["error_pct"]}
    return out


def write_evidence(results_dir=None, seed: int = 0) -> dict:
    """Compute :func:`evidence` and write it to ``results/profile_evidence.json`` (returns it)."""
    from quadlib.core.paths import RESULTS_DIR
    from quadlib.reproduction.results import write_json

    data = evidence(seed)
    write_json(results_dir or RESULTS_DIR, "profile_evidence", data)
    return data


def _summary(score: dict) -> dict:
    return {k: score[k] for k in ("n_cells", "n_within_factor_2", "median_abs_log10")}
