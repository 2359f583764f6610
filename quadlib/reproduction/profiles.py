"""Two ways of running the thesis: ``as_written`` (the equations as printed, our first choices) and ``as_run``
(an evidence-based reconstruction of how the thesis's printed numbers were produced).

A :class:`Profile` is ONE frozen settings object holding every switch.  Each ``as_run`` switch is a hypothesis
with its evidence from the thesis (:data:`SWITCHES`; tested and not adopted: :data:`DROPPED_SWITCHES`);
:mod:`quadlib.reproduction.profile_evidence` measures how close a profile's tables come to the thesis's cells,
scores each candidate metric definition, turns each switch off alone and gathers it all
(``results/profile_evidence.json``).  The runs use the
Table 4.3 gains under both profiles, so that the profile, not the tuning, is what differs.

The chapter-5 formation takes every switch too (length, EKF tuning, metric definitions, the PD derivative of
the leader's and the followers' PDs, the plant integrator); :func:`follower_lag_pct` gives the analytic check
of the followers' z cell.

The notebooks 02-05 take a papermill parameter ``PROFILE``: :func:`notebook_profile` validates it and puts
the notebook's figures and tables in the profile's folders (:func:`output_dirs`: the repository's
``figures/`` and ``results/`` for ``as_written``, ``figures/as_run/`` and ``results/as_run/`` for ``as_run``).
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

from quadlib.control.nmpc import NMPCSettings
from quadlib.control.pd import PD_DERIVATIVES, PD_DT, PDGains
from quadlib.core.validate import finite_scalar, positive
from quadlib.estimation.ekf import Q_TIME_BASES, EKFSettings
from quadlib.estimation.noise import NoiseModel
from quadlib.reproduction.metrics import (ERROR_DEFINITIONS, SETTLING_DEFINITIONS, follower_tracking_table,
                                          tracking_table)
from quadlib.reproduction.results import PROFILE_SUBFOLDER
from quadlib.simulation.closed_loop import Result
from quadlib.simulation.formation import FormationScenario, run_formation
from quadlib.simulation.scenarios import chapter4_x0, run_chapter4_nmpc, run_chapter4_pd
from quadlib.tuning.ga import THRUST_COSTS, GAConfig, infer_w2
from quadlib.vehicle.model import PLANT_INTEGRATORS
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import Helix, YawSquareWave, chapter4_reference

#: min J_G printed with Table 4.3 (section 4.5.1): the one number the as_run profile fits (w2).
THESIS_MIN_JG = 1.2821
#: The chapter-4 tables (Error %, T_r of the full-state and EKF-based runs).
CHAPTER4_TABLES = ("table_4_5_full_state", "table_4_6_ekf")
#: The chapter-5 tables (follower F1).
CHAPTER5_TABLES = ("table_5_3_follower_full_state", "table_5_4_follower_ekf")
_USES_EKF = {"table_4_5_full_state": False, "table_4_6_ekf": True,
             "table_5_3_follower_full_state": False, "table_5_4_follower_ekf": True}
#: The full-state tables (the 44 cells that do not depend on the unknown injected noise): scored by default.
FULL_STATE_TABLES = ("table_4_5_full_state", "table_5_3_follower_full_state")
#: Profile fields the chapter-5 formation does not take (none since the formation engine takes them all).
CHAPTER5_NOT_WIRED = ()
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
    """One hypothesis of ``as_run``: the profile fields it sets (``values``), the thesis's evidence for it,
    and what the numbers said (measured by :func:`ablation`; ``results/profile_evidence.json``)."""

    name: str
    values: dict
    evidence: str
    verdict: str = ""

    @property
    def fields(self) -> tuple:
        return tuple(self.values)


#: The hypotheses ``as_run`` adopts (each can be turned off alone: :func:`without_switch`).
SWITCHES = (
    Switch("pd_derivative_on_measurement", {"pd_derivative": "measurement"},
           "Table 4.5 prints z Error 1.0992 % (leader) and Table 5.3 1.8758 % (followers) on the ramp z_ref = 0.1 t; "
           "a D term on the error derivative leaves no lag on a ramp, a D term on -z' leaves "
           "e_z = k_D/k_P z'_ref: 2.5949/11.8091 x 0.1 = 0.02197 m, 1.099 % of z_ref(20 s) = 2 m "
           "(followers, Table 5.1: 2.8205/7.5220 x 0.1 / 2 = 1.875 %).  The followers' attitude D terms stay on "
           "the error rate: on -phi', -theta' their cascade is unstable with the Table 5.1 gains (they fall)",
           "supported by Table 4.5 and by the followers' simulated z cell of Table 5.3 (1.8957 % against "
           "1.8758 %); not by the noise-dependent Table 4.6"),
    Switch("euler_plant", {"plant_integrator": "euler"},
           "(4.49): 'X(k) = f(X(k-1), U(k-1)) is the real state coming from the system at each iteration', "
           "f the explicit Euler model (4.47)",
           "kept on the text's evidence: it helps on the noise-free Tables 4.5 and 5.3, not on Table 4.6"),
    Switch("simulation_length_20s", {"t_final": 20.0},
           "every T_r(5%) of Tables 4.5, 4.6, 5.3, 5.4 is below 12 s (largest 11.82 s), and the z cells above "
           "match the lag relative to z_ref at t = 20 s (2 m); the figures' time axes are not in the text we have",
           "supported: the best length of the sweep on Table 4.5 (length_sweep)"),
    Switch("error_end_relative", {"error_definition": "end_relative"},
           "section 4.6.1: 'the x axis exhibited a relative error that is close to 3%'; the z cells equal the "
           "steady lag divided by z_ref at the end of the run",
           "supported by the full-state Tables 4.5 and 5.3, not by the EKF ones (one noisy sample)"),
    Switch("tr5_relative_reference", {"settling_definition": "relative_reference"},
           "'T_r(5%)', the French 'temps de reponse a 5 %' applied to the relative error: with the lag above, "
           "|e_z| > 0.05 z_ref(t) = 0.005 t holds until t = 0.02197 / 0.005 = 4.39 s (Table 4.5: 4.45 s)",
           "supported by chapter 4 (Tables 4.5, 4.6), contradicted by chapter 5 (Table 5.3: the followers' "
           "references pass near 0, where a relative band vanishes)"),
    Switch("yaw_step_at_1s", {"yaw_first_step": 1.0},
           "yaw T_r of 1.63 s (PD) and 1.65 s (NMPC) against an attitude loop settling in about 0.6 s: a first "
           "step at t = 1 s, the default step time of a Simulink Step block, counted from t = 0",
           "supported by Table 4.5 (the yaw T_r cells)"),
    Switch("ga_literal_thrust_cost", {"ga_thrust_cost": "literal", "ga_w2": None},
           "(4.17) prints w2 u1^2 (not (u1 - m g)^2); w2 is not printed, so it is INFERRED from min J_G = 1.2821 "
           "of the Table 4.3 gains (the one parameter fitted to a printed number)",
           "supported: under as_run only the literal term reaches 1.2821 with a w2 in [0, 1] "
           "(evidence()['w2_from_min_JG_1_2821'])"),
)
#: Hypotheses tested and NOT adopted by ``as_run`` (the numbers do not support them; :func:`ablation` turns
#: each on alone).
DROPPED_SWITCHES = (
    Switch("ekf_q_per_second", {"ekf_q_time_basis": "second"},
           "(4.79) gives one Q_xi for the PD (our period 0.01 s) and the NMPC (T = 0.05 s, Table 4.4) filters; "
           "read per sample it gives the two filters process noises 5x apart per second",
           "not supported: slightly closer on Table 4.6, farther on Table 5.4 (both depend on the injected "
           "noise, which the thesis does not give)"),
)

AS_WRITTEN = Profile("as_written")
AS_RUN = Profile("as_run", **{k: v for switch in SWITCHES for k, v in switch.values.items()})
PROFILES = {p.name: p for p in (AS_WRITTEN, AS_RUN)}


def get_profile(name: str) -> Profile:
    """The profile called ``name`` (``'as_written'`` or ``'as_run'``)."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; expected one of {sorted(PROFILES)}")
    return PROFILES[name]


def profile_parameter(PROFILE) -> Profile:  # noqa: N803 (the papermill name)
    """The profile a notebook's ``PROFILE`` parameter names; ``ValueError`` naming ``PROFILE``, its value and
    the allowed values otherwise."""
    if not isinstance(PROFILE, str) or PROFILE not in PROFILES:
        raise ValueError(f"PROFILE must be one of {sorted(PROFILES)}, got {PROFILE!r}")
    return PROFILES[PROFILE]


def output_dirs(profile: Profile | str, output_root: str | Path) -> tuple[Path, Path]:
    """``(figures_dir, results_dir)`` of ``profile`` under ``output_root`` (created): ``figures/`` and
    ``results/`` for ``as_written``, ``figures/as_run/`` and ``results/as_run/`` for ``as_run``; the file
    names inside are the same under both."""
    name = profile.name if isinstance(profile, Profile) else profile_parameter(profile).name
    if name not in PROFILE_SUBFOLDER:
        raise ValueError(f"profile must be one of {sorted(PROFILE_SUBFOLDER)}, got {name!r}")
    root = Path(output_root)
    dirs = tuple(root / kind / PROFILE_SUBFOLDER[name] for kind in ("figures", "results"))
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
    return dirs


def notebook_profile(PROFILE, ctx):  # noqa: N803 (the papermill name)
    """``(profile, ctx)`` for a notebook: the validated ``PROFILE`` and the notebook context
    (:class:`quadlib.reproduction.notebook.NotebookContext`) writing to the profile's folders.  Under
    ``as_run`` the simulated length is the profile's (20 s), or the notebook's if shorter (quick mode);
    under ``as_written`` the context is returned unchanged."""
    profile = profile_parameter(PROFILE)
    if profile == AS_WRITTEN:
        return profile, ctx
    figures_dir, results_dir = output_dirs(profile, ctx.output_root)
    return profile, replace(ctx, figures_dir=figures_dir, results_dir=results_dir,
                            t_final=min(ctx.t_final, profile.t_final))


def chapter4_options(profile: Profile, controller: str = "PD") -> dict:
    """The keywords of :func:`quadlib.simulation.scenarios.run_chapter4_pd` / ``run_chapter4_nmpc`` that carry
    ``profile``'s switches (the as_written values are those functions' defaults)."""
    out = {"integrator": profile.plant_integrator, "yaw_first_step": profile.yaw_first_step,
           "q_time_basis": profile.ekf_q_time_basis}
    if controller == "PD":
        out["derivative"] = profile.pd_derivative
    return out


def chapter5_options(profile: Profile) -> dict:
    """The :class:`quadlib.simulation.formation.FormationScenario` fields that carry ``profile``'s switches
    (the EKF tuning needs the control period: :func:`chapter5_ekf`)."""
    return {"pd_derivative": profile.pd_derivative, "plant_integrator": profile.plant_integrator}


def chapter5_ekf(profile: Profile, dt: float) -> EKFSettings:
    """The formation's EKF settings (4.79) at the control period ``dt`` [s] under ``profile``."""
    return EKFSettings.thesis_4_79(dt, q_time_basis=profile.ekf_q_time_basis)


def _switch(name: str) -> Switch:
    by_name = {s.name: s for s in SWITCHES + DROPPED_SWITCHES}
    if name not in by_name:
        raise ValueError(f"unknown switch {name!r}; expected one of {sorted(by_name)}")
    return by_name[name]


def without_switch(profile: Profile, switch: str) -> Profile:
    """``profile`` with the fields of ``switch`` (a switch name) set back to ``as_written``'s."""
    values = {f: getattr(AS_WRITTEN, f) for f in _switch(switch).fields}
    return replace(profile, name=f"{profile.name} without {switch}", **values)


def with_switch(profile: Profile, switch: str) -> Profile:
    """``profile`` with ``switch`` (a switch name, e.g. a dropped one) turned on."""
    return replace(profile, name=f"{profile.name} with {switch}", **_switch(switch).values)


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
    if controller == "PD":
        result = run_chapter4_pd(gains or PDGains.thesis_table_4_3(), profile.t_final, params, limits, ekf=ekf,
                                 noise=noise, seed=seed, **chapter4_options(profile, "PD"))
    elif controller == "NMPC":
        result = run_chapter4_nmpc(nmpc_settings or NMPCSettings(), profile.t_final, params, limits, ekf=ekf,
                                   noise=noise, seed=seed, **chapter4_options(profile, "NMPC"))
    else:
        raise ValueError(f"controller must be 'PD' or 'NMPC', got {controller!r}")
    result.meta["profile"] = describe(profile)
    return result


def run_chapter5(profile: Profile, controller: str, ekf: bool = False, seed: int = 0, **overrides):
    """The section-5.3 formation under ``profile`` (every switch; gains default: Tables 4.3 and 5.1)."""
    if controller not in ("PD", "NMPC"):
        raise ValueError(f"controller must be 'PD' or 'NMPC', got {controller!r}")
    dt = NMPCSettings().dt if controller == "NMPC" else PD_DT
    if ekf:
        overrides.setdefault("ekf", chapter5_ekf(profile, dt))
    return run_formation(FormationScenario.thesis(controller.lower(), estimator=ekf, t_final=profile.t_final,
                                                  dt=dt, seed=seed, **chapter5_options(profile), **overrides))


def profile_runs(profile: Profile, tables=FULL_STATE_TABLES, seed: int = 0) -> dict[str, dict]:
    """``{table key: {"PD": run, "NMPC": run}}`` for the tables asked for (chapter 4: ``Result``, chapter 5:
    ``FormationResult``)."""
    unknown = set(tables) - set(_USES_EKF)
    if unknown:
        raise ValueError(f"tables must be among {sorted(_USES_EKF)}, got {sorted(unknown)}")
    run = {key: (run_chapter4 if key in CHAPTER4_TABLES else run_chapter5) for key in tables}
    return {key: {c: run[key](profile, c, _USES_EKF[key], seed=seed) for c in ("PD", "NMPC")} for key in tables}


def profile_table(profile: Profile, key: str, runs: dict, error_definition: str | None = None,
                  settling_definition: str | None = None, follower: int = 1) -> dict:
    """Table ``key``-shaped metrics of ``runs`` (``{"PD": ..., "NMPC": ...}``) under the profile's definitions
    (or the ones given); chapter-5 tables describe ``follower`` (1 = F1, as the thesis's; 2 = F2)."""
    error_definition = error_definition or profile.error_definition
    settling_definition = settling_definition or profile.settling_definition
    if key in CHAPTER5_TABLES:
        return {c: follower_tracking_table(r, follower, error_definition=error_definition,
                                           settling_definition=settling_definition) for c, r in runs.items()}
    out = {}
    for controller, result in runs.items():
        preview = 0.0
        if controller == "NMPC":
            preview = float(result.meta["horizon"]) * float(result.meta["dt"])
        out[controller] = tracking_table(
            result, yaw_switch_times=reference(profile).yaw.switch_times(float(result.t[-1])), preview_s=preview,
            error_definition=error_definition, settling_definition=settling_definition,
            yaw_step_time=profile.yaw_first_step)
    return out


def follower_lag_pct(kp_z: float, kd_z: float, climb_rate: float = 0.1, t_final: float = 20.0) -> float:
    """Analytic steady z Error (%) of a PD with its D term on -z' on the ramp z_ref = c t: 100 (k_D/k_P) c / (c t_f)."""
    return 100.0 * positive("kd_z", kd_z) / positive("kp_z", kp_z) * climb_rate / (climb_rate * positive("t_final", t_final))
