"""The thesis's chapter-4 simulation scenario as ready-made runs, so notebooks stay thin.

Section 4.5: the helix with the square yaw signal, initial state x = y = 0.3 m (everything else 0), and
four closed loops — full-state PD, full-state NMPC, EKF-based PD, EKF-based NMPC (the controller sees the
EKF estimate, the plant keeps the truth).  The EKF's initial estimate is the true initial state, as in the
thesis (X_hat_0 = X_0).

The switches of the ``as_run`` profile (``quadlib.reproduction.profiles``) reach these runs as keywords whose
defaults are the ``as_written`` behaviour: ``derivative`` (PD D terms on the error or on the measurement),
``integrator`` (RK4 or the Euler plant (4.49)), ``yaw_first_step`` [s] and ``q_time_basis`` (EKF Q per sample
or per second).
"""
from __future__ import annotations

import logging
import zipfile
from pathlib import Path

import numpy as np

from quadlib.control.nmpc import NMPC, NMPCController, NMPCSettings
from quadlib.control.pd import PD_DT, CascadePD, PDGains
from quadlib.estimation.ekf import EKF, EKFSettings
from quadlib.estimation.noise import NoiseModel
from quadlib.simulation.closed_loop import Result, run_closed_loop
from quadlib.vehicle.model import N_STATES, State
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import YawSquareWave, chapter4_reference

#: Simulation length of the chapter-4 and chapter-5 runs [s] (the thesis never states it; a listed choice).
T_FINAL_DEFAULT = 60.0


def chapter4_x0() -> np.ndarray:
    """Initial state of section 4.5: x = y = 0.3 m, everything else 0 (the thesis prints 10 entries)."""
    x0 = np.zeros(N_STATES)
    x0[State.X] = 0.3
    x0[State.Y] = 0.3
    return x0


def _estimation(ekf: bool, dt: float, params: QuadParams, noise: NoiseModel | None, seed: int,
                q_time_basis: str = "sample"):
    """(estimator, noise, rng) for an EKF-based run, or (None, None, None) for a full-state run."""
    if not ekf:
        return None, None, None
    estimator = EKF(EKFSettings.thesis_4_79(dt, q_time_basis=q_time_basis), params, x0=chapter4_x0())
    return estimator, noise or NoiseModel(), np.random.default_rng(seed)


def _profile_meta(yaw_first_step: float, q_time_basis: str, ekf: bool, **switches) -> dict:
    """The as_run switches a run used, for its ``meta`` (empty for the as_written defaults)."""
    out = {k: v for k, v in switches.items() if v != "error"}
    if yaw_first_step:
        out["yaw_first_step"] = float(yaw_first_step)
    if ekf and q_time_basis != "sample":
        out["q_time_basis"] = q_time_basis
    return out


def run_chapter4_pd(gains: PDGains, t_final: float, params: QuadParams = QuadParams(),
                    limits: InputLimits = InputLimits(), ekf: bool = False, noise: NoiseModel | None = None,
                    seed: int = 0, faults=None, derivative: str = "error", integrator: str = "rk4",
                    yaw_first_step: float = 0.0, q_time_basis: str = "sample") -> Result:
    """Cascade PD (control period ``PD_DT``) on the section-4.5 scenario, full-state or EKF-based.

    ``faults``: optional :class:`quadlib.simulation.faults.FaultSchedule` (measurement faults need ``ekf=True``);
    the profile switches: module docstring.
    """
    reference = chapter4_reference(yaw=YawSquareWave(first_step=yaw_first_step), params=params)
    controller = CascadePD(gains, reference, PD_DT, params, limits, derivative=derivative)
    estimator, noise, rng = _estimation(ekf, PD_DT, params, noise, seed, q_time_basis)
    meta = {"controller": "PD", "ekf": ekf, "seed": seed, "gains": gains.as_array().tolist()}
    meta.update(_profile_meta(yaw_first_step, q_time_basis, ekf, pd_derivative=derivative))
    return run_closed_loop(controller, reference, chapter4_x0(), t_final, PD_DT, params,
                           estimator=estimator, noise=noise, rng=rng, record_signals=True, faults=faults,
                           limits=limits, integrator=integrator, meta=meta)


def run_chapter4_nmpc(settings: NMPCSettings, t_final: float, params: QuadParams = QuadParams(),
                      limits: InputLimits = InputLimits(), ekf: bool = False, noise: NoiseModel | None = None,
                      seed: int = 0, integrator: str = "rk4", yaw_first_step: float = 0.0,
                      q_time_basis: str = "sample") -> Result:
    """NMPC (control period ``settings.dt``) on the section-4.5 scenario, full-state or EKF-based; the plant's
    ``integrator`` and the other profile switches: module docstring (``meta["integrator"]`` is the NMPC's
    prediction model, ``meta["plant_integrator"]`` the plant's when it is not RK4)."""
    reference = chapter4_reference(yaw=YawSquareWave(first_step=yaw_first_step), params=params)
    controller = NMPCController(NMPC(settings, params, limits), reference)
    estimator, noise, rng = _estimation(ekf, settings.dt, params, noise, seed, q_time_basis)
    meta = {"controller": "NMPC", "ekf": ekf, "seed": seed, "backend": settings.backend,
            "horizon": settings.horizon, "integrator": settings.integrator}
    meta.update(_profile_meta(yaw_first_step, q_time_basis, ekf))
    if integrator != "rk4":
        meta["plant_integrator"] = integrator
    return run_closed_loop(controller, reference, chapter4_x0(), t_final, settings.dt, params,
                           estimator=estimator, noise=noise, rng=rng, integrator=integrator, meta=meta)


def cached_run(path: str | Path, meta_expected: dict, compute) -> Result:
    """Load a saved :class:`Result` from ``path`` if its ``meta`` matches ``meta_expected``; else compute it.

    Lets a figure notebook reuse a run an earlier notebook made (the cache is not committed).
    """
    path = Path(path)
    if path.exists():
        try:
            result = Result.load(path)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:  # truncated/corrupt: a miss
            logging.getLogger(__name__).warning("cache %s is unreadable (%s); recomputing", path, exc)
        else:
            if all(result.meta.get(k) == v for k, v in meta_expected.items()):
                return result
    result = compute()
    result.save(path)
    return result


def gains_from_table_4_3(table: dict) -> PDGains:
    """The PD gains stored in a ``table_4_3_leader_pd`` results dict (as notebook 02 writes it)."""
    return PDGains(kp_xy=table["x"]["kP"], kd_xy=table["x"]["kD"], kp_z=table["z"]["kP"], kd_z=table["z"]["kD"],
                   kp_att=table["theta"]["kP"], kd_att=table["theta"]["kD"],
                   kp_psi=table["psi"]["kP"], kd_psi=table["psi"]["kD"])
