"""The ``'formation'`` run kind: the chapter-5 'V' formation of section 5.3 under varied controllers, follower
references, estimation, sensor quality and PLANT disturbances (wind, mass/inertia mismatch, leader-link loss).

One run is ``FormationScenario.thesis(...)`` (leader on the section 5.3 helix, F1 and F2 starting 1.41 m from
their slots of the 'V', thesis gains of Tables 4.3/5.1, NMPC settings of Table 4.4/5.2 with the default
backend) simulated by :func:`quadlib.simulation.formation.run_formation`.  The injected noise is the
project's :class:`quadlib.estimation.noise.NoiseModel` with its GPS, AHRS and process-noise sigmas multiplied
by the scale factors (1 = RTK-grade GPS, a MEMS AHRS; ``gps_noise_scale = 15`` is 0.3 m horizontal, the
metre-class receiver of ``NoiseModel.standard_gps``), applied on top of the ``sensor`` preset
(:data:`quadlib.estimation.noise.SENSOR_PRESETS`).

Disturbances act on the plants only (:mod:`quadlib.simulation.disturbance`; the controllers and EKFs keep the
nominal model): a mean wind of ``wind_speed_mps`` blowing towards +y (across the helix's start) with gusts of
``gust_intensity_mps`` per axis (time constant 2 s, drag coefficient 0.03 N s/m), the plant's mass and
inertias scaled by ``mass_scale`` / ``inertia_scale``, and a :class:`quadlib.simulation.faults.LinkLoss` of
``link_loss_probability`` per step on every follower's link.

Metrics (computed here from the run's arrays; no reproduction-layer code):

* formation error: the planar norm |(e_x, e_y)| of (5.14)-(5.15) from the TRUE states, over both followers and
  the second half of the run (the steady part: the followers start 1.41 m off their slots), its median,
  95th percentile and maximum [m];
* tracking error: the leader's 3-D position error |p_L - p_L^ref| over the second half, RMS and maximum [m];
* minimum inter-agent distance over the WHOLE run and all pairs [m] (collisions happen in transients too);
* NMPC fallbacks and solver failures, EKF gate rejections, summed over the agents (counters of the run).

A run is ``diverged`` (``success = False``) when at any time the leader is more than
:data:`DIVERGENCE_M` from its reference or a follower more than :data:`DIVERGENCE_M` from its slot; a run that
reaches the Euler singularity (3.20) stops with ``outcome = 'singularity'``.

Factors without effect, mapped onto the run that is simulated (:func:`canonical_point`): PD followers always
take the leader's CURRENT state (the naive reference, section 5.2.2), so ``follower_reference`` of a PD run is
stored as ``'naive'``; without the EKF the controllers see the true state, so the GPS and AHRS scales of such a
run are stored as 1 and its sensor as ``'rtk'`` (the measurements are drawn but unused); only NMPC followers in
``'prediction'`` mode receive the leader's broadcast, so the ``link_loss_probability`` of any other run is stored
as 0.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from quadlib.estimation.noise import SENSOR_PRESETS, NoiseModel
from quadlib.simulation.disturbance import SCALE_RANGE, PlantMismatch, Wind
from quadlib.simulation.faults import LinkLoss
from quadlib.simulation.formation import CONTROLLERS, REFERENCE_MODES, FormationScenario, run_formation
from quadlib.simulation.studies.kinds import FactorSpec, MetricSpec, RunKind, RunOutput, register_run_kind
from quadlib.vehicle.model import State

#: Distance from the reference (leader) or from the slot (followers) beyond which a run has diverged [m].
DIVERGENCE_M = 5.0
_POSITION = [State.X, State.Y, State.Z]

FACTORS = (
    FactorSpec("controller", "choice", "pd", levels=CONTROLLERS,
               doc="controller of every agent: cascade PD (section 4.2 / 5.2.2) or NMPC (4.3 / 5.2.3)"),
    FactorSpec("follower_reference", "choice", "prediction", levels=REFERENCE_MODES,
               doc="NMPC followers' reference horizon: the leader's prediction (5.60)-(5.64) or its current state"),
    FactorSpec("estimator", "bool", False, doc="one EKF (4.63)-(4.73) per agent feeds the controllers"),
    FactorSpec("gps_noise_scale", "float", 1.0, low=0.0, high=100.0, unit="x RTK",
               doc="multiplies the GPS sigmas of NoiseModel (0.02 m horizontal, 0.03 m vertical)"),
    FactorSpec("ahrs_noise_scale", "float", 1.0, low=0.0, high=20.0, unit="x MEMS",
               doc="multiplies the AHRS sigmas of NoiseModel (0.5 deg roll/pitch, 1 deg yaw)"),
    FactorSpec("process_noise_scale", "float", 1.0, low=0.0, high=50.0, unit="x default",
               doc="multiplies the random accelerations of NoiseModel (0.02 m s^-1.5, 0.02 rad s^-1.5)"),
    FactorSpec("t_final", "float", 60.0, low=0.5, high=600.0, unit="s", doc="simulated duration"),
    FactorSpec("sensor", "choice", "rtk", levels=tuple(SENSOR_PRESETS),
               doc="sensor-quality preset of NoiseModel (RTK-grade to metre-class GPS, consumer AHRS)"),
    FactorSpec("wind_speed_mps", "float", 0.0, low=0.0, high=30.0, unit="m/s",
               doc="mean wind speed, blowing towards +y (plant force c_w w, c_w = 0.03 N s/m)"),
    FactorSpec("gust_intensity_mps", "float", 0.0, low=0.0, high=15.0, unit="m/s",
               doc="standard deviation of the first-order (Dryden-like) gusts per axis, tau = 2 s"),
    FactorSpec("mass_scale", "float", 1.0, low=SCALE_RANGE[0], high=SCALE_RANGE[1], unit="x nominal",
               doc="plant mass / the controllers' nominal mass"),
    FactorSpec("inertia_scale", "float", 1.0, low=SCALE_RANGE[0], high=SCALE_RANGE[1], unit="x nominal",
               doc="plant inertias / the controllers' nominal inertias"),
    FactorSpec("link_loss_probability", "float", 0.0, low=0.0, high=1.0, unit="per step",
               doc="probability that a step's leader broadcast is lost on a follower's link"),
)

METRICS = (
    MetricSpec("formation_error_median_m", unit="m", doc="median planar formation error, second half"),
    MetricSpec("formation_error_p95_m", unit="m", doc="95th percentile of the planar formation error, second half"),
    MetricSpec("formation_error_max_m", unit="m", doc="largest planar formation error, second half"),
    MetricSpec("tracking_error_rms_m", unit="m", doc="RMS of the leader's 3-D position error, second half"),
    MetricSpec("tracking_error_max_m", unit="m", doc="largest leader 3-D position error, second half"),
    MetricSpec("min_distance_m", unit="m", doc="smallest distance between two agents over the whole run"),
    MetricSpec("nmpc_fallbacks", "int64", doc="NMPC periods that applied the shifted previous plan, all agents"),
    MetricSpec("nmpc_failures", "int64", doc="NMPC solver failures, all agents"),
    MetricSpec("ekf_rejected_gate", "int64", doc="measurements rejected by the EKF's innovation gate, all agents"),
    MetricSpec("link_loss_steps", "int64", doc="leader broadcasts lost on the followers' links, all followers"),
)

#: Columns of a run's time series (one row per control period).
SERIES = ("t_s", "tracking_error_m", "formation_error_max_m", "min_distance_m")


def canonical_point(factors: dict) -> dict:
    """Map a point onto the run it simulates (see the module docstring)."""
    out = dict(factors)
    if out["controller"] == "pd":
        out["follower_reference"] = "naive"
    if not out["estimator"]:
        out["gps_noise_scale"] = out["ahrs_noise_scale"] = 1.0
        out["sensor"] = "rtk"
    if out["controller"] != "nmpc" or out["follower_reference"] != "prediction":
        out["link_loss_probability"] = 0.0
    return out


def noise_model(gps_scale: float, ahrs_scale: float, process_scale: float, sensor: str = "rtk") -> NoiseModel:
    """The :class:`NoiseModel` of the ``sensor`` preset with its sigmas scaled."""
    base = NoiseModel.preset(sensor)
    return replace(base, gps_sigma_xy=base.gps_sigma_xy * gps_scale, gps_sigma_z=base.gps_sigma_z * gps_scale,
                   ahrs_sigma_roll_pitch=base.ahrs_sigma_roll_pitch * ahrs_scale,
                   ahrs_sigma_yaw=base.ahrs_sigma_yaw * ahrs_scale, accel_sigma=base.accel_sigma * process_scale,
                   ang_accel_sigma=base.ang_accel_sigma * process_scale)


def formation_scenario(factors: dict, seed: int) -> FormationScenario:
    """The :class:`FormationScenario` of one point."""
    noise = noise_model(factors["gps_noise_scale"], factors["ahrs_noise_scale"], factors["process_noise_scale"],
                        factors["sensor"])
    wind = None
    if factors["wind_speed_mps"] > 0 or factors["gust_intensity_mps"] > 0:
        wind = Wind.horizontal(factors["wind_speed_mps"], factors["gust_intensity_mps"], direction_deg=90.0)
    mismatch = PlantMismatch(factors["mass_scale"], factors["inertia_scale"])
    p_loss = factors["link_loss_probability"]
    return FormationScenario.thesis(controller=factors["controller"], estimator=factors["estimator"],
                                    t_final=factors["t_final"], follower_reference=factors["follower_reference"],
                                    noise=noise, seed=seed, record_horizons=False, wind=wind,
                                    mismatch=None if mismatch.is_nominal else mismatch,
                                    faults=(LinkLoss(p_loss),) if p_loss > 0 else ())


def formation_metrics(result) -> tuple[dict, bool, dict]:
    """(metrics, diverged, series) of a :class:`quadlib.simulation.formation.FormationResult`."""
    t = result.t
    steady = t >= 0.5 * t[-1] - 1e-9
    e_formation = np.linalg.norm(result.formation_error[..., :2], axis=-1)            # (K+1, n_f), (5.14)-(5.15)
    e_tracking = np.linalg.norm(result.x[:, 0, _POSITION] - result.x_ref[:, 0, _POSITION], axis=-1)
    n = result.distances.shape[1]
    pairs = np.triu_indices(n, k=1)
    distance = result.distances[:, pairs[0], pairs[1]].min(axis=1)                  # (K+1,) closest pair
    counters = result.counters.values()
    total = lambda key: int(sum(c.get(key, 0) for c in counters))  # noqa: E731
    metrics = {
        "formation_error_median_m": float(np.median(e_formation[steady])),
        "formation_error_p95_m": float(np.percentile(e_formation[steady], 95)),
        "formation_error_max_m": float(e_formation[steady].max()),
        "tracking_error_rms_m": float(np.sqrt(np.mean(e_tracking[steady] ** 2))),
        "tracking_error_max_m": float(e_tracking[steady].max()),
        "min_distance_m": float(distance.min()),
        "nmpc_fallbacks": total("nmpc_fallbacks"), "nmpc_failures": total("nmpc_failures"),
        "ekf_rejected_gate": total("ekf_rejected_gate"), "link_loss_steps": total("fault_link_loss_steps"),
    }
    finite = np.all(np.isfinite(result.x))
    diverged = not finite or bool(e_formation.max() > DIVERGENCE_M or e_tracking.max() > DIVERGENCE_M)
    series = {"t_s": t, "tracking_error_m": e_tracking, "formation_error_max_m": e_formation.max(axis=1),
              "min_distance_m": distance}
    return metrics, diverged, series


def run_formation_point(factors: dict, seed: int, keep_series: bool) -> RunOutput:
    """One formation run (pure: the same factors and seed give the same metrics)."""
    result = run_formation(formation_scenario(factors, seed))
    metrics, diverged, series = formation_metrics(result)
    return RunOutput(metrics=metrics, diverged=diverged, series=series if keep_series else None)


FORMATION = register_run_kind(RunKind(
    name="formation", version="2", run=run_formation_point, factors=FACTORS, metrics=METRICS,
    canonical=canonical_point, series=SERIES,
    doc="chapter-5 'V' formation (section 5.3) under controller, follower reference, EKF, noise, wind, "
        "mismatch and link-loss factors"))
