"""Two ways of running the thesis: ``as_written`` (the equations as printed, our first choices) and ``as_run``
(an evidence-based reconstruction of how the thesis's printed numbers were produced).

A :class:`Profile` is ONE frozen settings object holding every switch.  Each ``as_run`` switch is a hypothesis
with its evidence from the thesis (:data:`SWITCHES`); :func:`score_profile` measures how close a profile's
chapter-4 tables come to the thesis's cells, and :func:`ablation` turns each switch off alone.  The runs use the
Table 4.3 gains under both profiles, so that the profile, not the tuning, is what differs.

The chapter-5 formation is not yet wired to the profile (``quadlib.simulation.formation`` and the followers'
PD take no PD-derivative / plant-integrator option yet); :func:`follower_lag_pct` gives the analytic check of
the followers' z cell meanwhile.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from quadlib.control.nmpc import NMPC, NMPCController, NMPCSettings
from quadlib.control.pd import PD_DERIVATIVES, PD_DT, CascadePD, PDGains
from quadlib.core.validate import finite_scalar, positive
from quadlib.estimation.ekf import EKF, Q_TIME_BASES, EKFSettings
from quadlib.estimation.noise import NoiseModel
from quadlib.reproduction.metrics import ERROR_DEFINITIONS, SETTLING_DEFINITIONS, tracking_table
from quadlib.reproduction.results import thesis_reported
from quadlib.simulation.closed_loop import Result, run_closed_loop
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.tuning.ga import THRUST_COSTS, GAConfig, infer_w2
from quadlib.vehicle.model import PLANT_INTEGRATORS
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import Helix, YawSquareWave, chapter4_reference

#: min J_G printed with Table 4.3 (section 4.5.1): the one number the as_run profile fits (w2).
THESIS_MIN_JG = 1.2821
#: Tables scored by default: the chapter-4 cells (Error %, T_r) of the full-state and EKF-based runs.
CHAPTER4_TABLES = ("table_4_5_full_state", "table_4_6_ekf")
#: The scored metric columns (Overshoot is left out: the thesis prints it for psi only).
SCORED_METRICS = ("error_pct", "tr5_s")


@dataclass(frozen=True)
class Profile:
    """Every switch that decides how the thesis's simulations are run and measured.

    Attributes
    ----------
    name : profile name
    pd_derivative : D terms of the cascade PD on the error derivative (``'error'``) or on minus the measured
        rates (``'measurement'``), :mod:`quadlib.control.pd`
    plant_integrator : ``'rk4'`` sub-steps or one ``'euler'`` step (4.49) per control period
    t_final : simulation length [s]
    error_definition : name in :data:`quadlib.reproduction.metrics.ERROR_DEFINITIONS`
    settling_definition : name in :data:`quadlib.reproduction.metrics.SETTLING_DEFINITIONS`
    yaw_first_step : time of the first yaw step of the square signal [s]
    ga_thrust_cost : thrust ISC term of (4.17), ``'corrective'`` (u1 - m g) or ``'literal'`` (u1)
    ga_w2 : ISC weight w2 (w1 = 1 - w2); ``None``: inferred from J_G = 1.2821 of the Table 4.3 gains
    ekf_q_time_basis : Q_xi of (4.79) per ``'sample'`` or per ``'second'`` (Q_d = Q T)
    """

    name: str
    pd_derivative: str = "error"
    plant_integrator: str = "rk4"
    t_final: float = 60.0
    error_definition: str = "last_window_rms"
    settling_definition: str = "peak_fraction"
    yaw_first_step: float = 0.0
    ga_thrust_cost: str = "corrective"
    ga_w2: float | None = 0.1
    ekf_q_time_basis: str = "sample"

    def __post_init__(self) -> None:
        for field_name, allowed in (("pd_derivative", PD_DERIVATIVES), ("plant_integrator", PLANT_INTEGRATORS),
                                    ("error_definition", tuple(ERROR_DEFINITIONS)),
                                    ("settling_definition", tuple(SETTLING_DEFINITIONS)),
                                    ("ga_thrust_cost", THRUST_COSTS), ("ekf_q_time_basis", Q_TIME_BASES)):
            if getattr(self, field_name) not in allowed:
                raise ValueError(f"Profile.{field_name} must be one of {allowed}, got {getattr(self, field_name)!r}")
        positive("Profile.t_final", self.t_final)
        if finite_scalar("Profile.yaw_first_step", self.yaw_first_step) < 0:
            raise ValueError(f"Profile.yaw_first_step must be >= 0 [s], got {self.yaw_first_step}")
        if self.ga_w2 is not None and not 0.0 <= finite_scalar("Profile.ga_w2", self.ga_w2) <= 1.0:
            raise ValueError(f"Profile.ga_w2 must lie in [0, 1] or be None (inferred), got {self.ga_w2}")


@dataclass(frozen=True)
class Switch:
    """One hypothesis of ``as_run``: the profile fields it sets and the thesis's evidence for it."""

    name: str
    fields: tuple
    evidence: str


AS_WRITTEN = Profile("as_written")
AS_RUN = Profile("as_run", pd_derivative="measurement", plant_integrator="euler", t_final=20.0,
                 error_definition="end_relative", settling_definition="relative_reference", yaw_first_step=1.0,
                 ga_thrust_cost="literal", ga_w2=None, ekf_q_time_basis="second")
PROFILES = {p.name: p for p in (AS_WRITTEN, AS_RUN)}

SWITCHES = (
    Switch("pd_derivative_on_measurement", ("pd_derivative",),
           "Table 4.5 prints z Error 1.0992 % (leader) and Table 5.3 1.8758 % (followers) on the ramp z_ref = 0.1 t; "
           "a D term on the error derivative leaves no lag on a ramp, a D term on -z' leaves "
           "e_z = k_D/k_P z'_ref: 2.5949/11.8091 x 0.1 = 0.02197 m, 1.099 % of z_ref(20 s) = 2 m "
           "(followers, Table 5.1: 2.8205/7.5220 x 0.1 / 2 = 1.875 %)"),
    Switch("euler_plant", ("plant_integrator",),
           "(4.49): 'X(k) = f(X(k-1), U(k-1)) is the real state coming from the system at each iteration', "
           "f the explicit Euler model (4.47)"),
    Switch("simulation_length_20s", ("t_final",),
           "every T_r(5%) of Tables 4.5, 4.6, 5.3, 5.4 is below 12 s (largest 11.82 s), and the z cells above "
           "match the lag relative to z_ref at t = 20 s (2 m); the figures' time axes are not in the text we have"),
    Switch("error_end_relative", ("error_definition",),
           "section 4.6.1: 'the x axis exhibited a relative error that is close to 3%'; the z cells equal the "
           "steady lag divided by z_ref at the end of the run"),
    Switch("tr5_relative_reference", ("settling_definition",),
           "'T_r(5%)', the French 'temps de reponse a 5 %' applied to the relative error: with the lag above, "
           "|e_z| > 0.05 z_ref(t) = 0.005 t holds until t = 0.02197 / 0.005 = 4.39 s (Table 4.5: 4.45 s)"),
    Switch("yaw_step_at_1s", ("yaw_first_step",),
           "yaw T_r of 1.63 s (PD) and 1.65 s (NMPC) against an attitude loop settling in about 0.6 s: a first "
           "step at t = 1 s, the default step time of a Simulink Step block, counted from t = 0"),
    Switch("ga_literal_thrust_cost", ("ga_thrust_cost", "ga_w2"),
           "(4.17) prints w2 u1^2 (not (u1 - m g)^2); w2 is not printed, so it is INFERRED from min J_G = 1.2821 "
           "of the Table 4.3 gains (the one parameter fitted to a printed number)"),
    Switch("ekf_q_per_second", ("ekf_q_time_basis",),
           "(4.79) gives one Q_xi for the PD (our period 0.01 s) and the NMPC (T = 0.05 s, Table 4.4) filters; "
           "read per sample it gives the two filters process noises 5x apart per second"),
)


def get_profile(name: str) -> Profile:
    """The profile called ``name`` (``'as_written'`` or ``'as_run'``)."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; expected one of {sorted(PROFILES)}")
    return PROFILES[name]


def without_switch(profile: Profile, switch: str) -> Profile:
    """``profile`` with the fields of ``switch`` (a :data:`SWITCHES` name) set back to ``as_written``'s."""
    by_name = {s.name: s for s in SWITCHES}
    if switch not in by_name:
        raise ValueError(f"unknown switch {switch!r}; expected one of {sorted(by_name)}")
    values = {f: getattr(AS_WRITTEN, f) for f in by_name[switch].fields}
    return replace(profile, name=f"{profile.name} without {switch}", **values)


def describe(profile: Profile) -> dict:
    """The profile as a JSON-able dict."""
    return {f.name: getattr(profile, f.name) for f in fields(profile)}


# --- the runs of a profile ---------------------------------------------------------------------------------

def reference(profile: Profile, params: QuadParams = QuadParams()) -> Helix:
    """The section-4.5 helix with the profile's yaw square signal."""
    return chapter4_reference(yaw=YawSquareWave(first_step=profile.yaw_first_step), params=params)


def ga_config(profile: Profile, params: QuadParams = QuadParams(), limits: InputLimits = InputLimits(),
              **overrides) -> GAConfig:
    """GA settings of the profile (cost, closed loop and horizon); ``ga_w2=None`` is inferred (:func:`inferred_w2`)."""
    w2 = inferred_w2(profile, params, limits) if profile.ga_w2 is None else profile.ga_w2
    base = dict(t_final=profile.t_final, w1=1.0 - w2, w2=w2, thrust_cost=profile.ga_thrust_cost,
                pd_derivative=profile.pd_derivative, plant_integrator=profile.plant_integrator, dt=PD_DT)
    base.update(overrides)
    return GAConfig(**base)


def inferred_w2(profile: Profile, params: QuadParams = QuadParams(), limits: InputLimits = InputLimits()) -> float:
    """w2 at which the Table 4.3 gains score min J_G = 1.2821 under the profile's cost and closed loop."""
    config = GAConfig(t_final=profile.t_final, thrust_cost=profile.ga_thrust_cost, dt=PD_DT,
                      pd_derivative=profile.pd_derivative, plant_integrator=profile.plant_integrator)
    return infer_w2(PDGains.thesis_table_4_3(), reference(profile, params), chapter4_x0(), config, THESIS_MIN_JG,
                    params, limits)


def run_chapter4(profile: Profile, controller: str, ekf: bool = False, gains: PDGains | None = None,
                 nmpc_settings: NMPCSettings | None = None, seed: int = 0, params: QuadParams = QuadParams(),
                 limits: InputLimits = InputLimits(), noise: NoiseModel | None = None) -> Result:
    """One section-4.5 run under ``profile``: ``controller`` ``'PD'`` (gains default: Table 4.3) or ``'NMPC'``
    (settings default: Table 4.4, backend ``rti``), full-state or EKF-based (seeded noise)."""
    ref = reference(profile, params)
    if controller == "PD":
        gains = gains or PDGains.thesis_table_4_3()
        dt = PD_DT
        ctrl = CascadePD(gains, ref, dt, params, limits, derivative=profile.pd_derivative)
    elif controller == "NMPC":
        settings = nmpc_settings or NMPCSettings()
        dt = settings.dt
        ctrl = NMPCController(NMPC(settings, params, limits), ref)
    else:
        raise ValueError(f"controller must be 'PD' or 'NMPC', got {controller!r}")
    meta = {"controller": controller, "ekf": ekf, "seed": seed, "profile": describe(profile)}
    if controller == "NMPC":
        meta["horizon"] = settings.horizon
    estimator = rng = None
    if ekf:
        estimator = EKF(EKFSettings.thesis_4_79(dt, q_time_basis=profile.ekf_q_time_basis), params, x0=chapter4_x0())
        noise, rng = noise or NoiseModel(), np.random.default_rng(seed)
    return run_closed_loop(ctrl, ref, chapter4_x0(), profile.t_final, dt, params, estimator=estimator,
                           noise=noise if ekf else None, rng=rng, integrator=profile.plant_integrator,
                           meta=meta)


def chapter4_runs(profile: Profile, tables=CHAPTER4_TABLES, seed: int = 0,
                  nmpc_settings: NMPCSettings | None = None) -> dict[str, dict[str, Result]]:
    """``{table key: {"PD": Result, "NMPC": Result}}`` for the chapter-4 tables asked for."""
    ekf_of = {"table_4_5_full_state": False, "table_4_6_ekf": True}
    unknown = set(tables) - set(ekf_of)
    if unknown:
        raise ValueError(f"tables must be among {sorted(ekf_of)}, got {sorted(unknown)}")
    return {key: {c: run_chapter4(profile, c, ekf_of[key], seed=seed, nmpc_settings=nmpc_settings)
                  for c in ("PD", "NMPC")} for key in tables}


def chapter4_table(profile: Profile, runs: dict[str, Result], error_definition: str | None = None,
                   settling_definition: str | None = None) -> dict:
    """Table 4.5/4.6-shaped metrics of ``runs`` (``{"PD": ..., "NMPC": ...}``) under the profile's definitions
    (or the ones given)."""
    out = {}
    for controller, result in runs.items():
        preview = 0.0
        if controller == "NMPC":
            preview = float(result.meta["horizon"]) * float(result.meta["dt"])
        out[controller] = tracking_table(
            result, yaw_switch_times=reference(profile).yaw.switch_times(profile.t_final), preview_s=preview,
            error_definition=error_definition or profile.error_definition,
            settling_definition=settling_definition or profile.settling_definition,
            yaw_step_time=profile.yaw_first_step)
    return out


# --- distance to the thesis's cells --------------------------------------------------------------------------

def score_cells(ours: dict, table_keys=CHAPTER4_TABLES, metrics=SCORED_METRICS) -> dict:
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


def score_profile(profile: Profile | str, tables=CHAPTER4_TABLES, runs: dict | None = None,
                  error_definition: str | None = None, settling_definition: str | None = None,
                  metrics=SCORED_METRICS, seed: int = 0) -> dict:
    """Run ``profile`` (or reuse ``runs`` from :func:`chapter4_runs`) and score its tables (:func:`score_cells`)."""
    profile = get_profile(profile) if isinstance(profile, str) else profile
    runs = runs if runs is not None else chapter4_runs(profile, tables, seed)
    ours = {key: chapter4_table(profile, runs[key], error_definition, settling_definition) for key in tables}
    score = score_cells(ours, tables, metrics)
    score["profile"] = describe(profile)
    score["tables"] = ours
    return score


def candidate_scores(profiles=("as_written", "as_run"), tables=CHAPTER4_TABLES, seed: int = 0) -> dict:
    """Each Error (%) candidate scored on the Error cells and each T_r candidate on the T_r cells, per profile.

    Returns ``{profile: {"error_pct": {definition: score}, "tr5_s": {definition: score}}}`` (scores without
    their cells).  The runs of a profile are made once and measured by every definition.
    """
    out = {}
    for name in profiles:
        profile = get_profile(name) if isinstance(name, str) else name
        runs = chapter4_runs(profile, tables, seed)
        out[profile.name] = {
            "error_pct": {d: _summary(score_profile(profile, tables, runs, error_definition=d, metrics=("error_pct",)))
                          for d in ERROR_DEFINITIONS},
            "tr5_s": {d: _summary(score_profile(profile, tables, runs, settling_definition=d, metrics=("tr5_s",)))
                      for d in SETTLING_DEFINITIONS},
        }
    return out


#: Profile fields that change the simulated runs (the others only change how the runs are measured or tuned).
RUN_FIELDS = ("pd_derivative", "plant_integrator", "t_final", "yaw_first_step", "ekf_q_time_basis")


def ablation(profile: Profile | str = "as_run", tables=CHAPTER4_TABLES, seed: int = 0) -> dict:
    """Score of ``profile`` and of ``profile`` with each switch of :data:`SWITCHES` turned off alone.

    Runs are shared between profiles that differ only in fields outside :data:`RUN_FIELDS`.
    """
    profile = get_profile(profile) if isinstance(profile, str) else profile
    cache: dict[tuple, dict] = {}

    def score(p: Profile) -> dict:
        key = tuple(getattr(p, f) for f in RUN_FIELDS)
        if key not in cache:
            cache[key] = chapter4_runs(p, tables, seed)
        return _summary(score_profile(p, tables, cache[key]))

    out = {"all switches": score(profile)}
    for switch in SWITCHES:
        out[f"without {switch.name}"] = score(without_switch(profile, switch.name))
    return out


def _summary(score: dict) -> dict:
    return {k: score[k] for k in ("n_cells", "n_within_factor_2", "median_abs_log10")}


def follower_lag_pct(kp_z: float, kd_z: float, climb_rate: float = 0.1, t_final: float = 20.0) -> float:
    """Analytic steady z Error (%) of a PD with its D term on -z' on the ramp z_ref = c t: 100 (k_D/k_P) c / (c t_f)."""
    return 100.0 * positive("kd_z", kd_z) / positive("kp_z", kp_z) * climb_rate / (climb_rate * positive("t_final", t_final))
