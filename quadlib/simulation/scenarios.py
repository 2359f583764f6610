"""The thesis's chapter-4 simulation scenario as ready-made runs, so notebooks stay thin.

Section 4.5: the helix with the square yaw signal, initial state x = y = 0.3 m (everything else 0), and
four closed loops — full-state PD, full-state NMPC, EKF-based PD, EKF-based NMPC (the controller sees the
EKF estimate, the plant keeps the truth).  The EKF's initial estimate is the true initial state, as in the
thesis (X_hat_0 = X_0).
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
from quadlib.vehicle.reference import chapter4_reference

#: Simulation length of the chapter-4 and chapter-5 runs [s] (the thesis never states it; a listed choice).
T_FINAL_DEFAULT = 60.0


def chapter4_x0() -> np.ndarray:
    """Initial state of section 4.5: x = y = 0.3 m, everything else 0 (the thesis prints 10 entries)."""
    x0 = np.zeros(N_STATES)
    x0[State.X] = 0.3
    x0[State.Y] = 0.3
    return x0


def _estimation(ekf: bool, dt: float, params: QuadParams, noise: NoiseModel | None, seed: int):
    """(estimator, noise, rng) for an EKF-based run, or (None, None, None) for a full-state run."""
    if not ekf:
        return None, None, None
    estimator = EKF(EKFSettings.thesis_4_79(dt), params, x0=chapter4_x0())
    return estimator, noise or NoiseModel(), np.random.default_rng(seed)


def run_chapter4_pd(gains: PDGains, t_final: float, params: QuadParams = QuadParams(),
                    limits: InputLimits = InputLimits(), ekf: bool = False, noise: NoiseModel | None = None,
                    seed: int = 0, faults=None) -> Result:
    """Cascade PD (control period ``PD_DT``) on the section-4.5 scenario, full-state or EKF-based.

    ``faults``: optional :class:`quadlib.simulation.faults.FaultSchedule` (measurement faults need ``ekf=True``).
    """
    reference = chapter4_reference(params=params)
    controller = CascadePD(gains, reference, PD_DT, params, limits)
    estimator, noise, rng = _estimation(ekf, PD_DT, params, noise, seed)
    return run_closed_loop(controller, reference, chapter4_x0(), t_final, PD_DT, params,
                           estimator=estimator, noise=noise, rng=rng, record_signals=True, faults=faults,
                           limits=limits,
                           meta={"controller": "PD", "ekf": ekf, "seed": seed, "gains": gains.as_array().tolist()})


def run_chapter4_nmpc(settings: NMPCSettings, t_final: float, params: QuadParams = QuadParams(),
                      limits: InputLimits = InputLimits(), ekf: bool = False, noise: NoiseModel | None = None,
                      seed: int = 0) -> Result:
    """NMPC (control period ``settings.dt``) on the section-4.5 scenario, full-state or EKF-based."""
    reference = chapter4_reference(params=params)
    controller = NMPCController(NMPC(settings, params, limits), reference)
    estimator, noise, rng = _estimation(ekf, settings.dt, params, noise, seed)
    return run_closed_loop(controller, reference, chapter4_x0(), t_final, settings.dt, params,
                           estimator=estimator, noise=noise, rng=rng,
                           meta={"controller": "NMPC", "ekf": ekf, "seed": seed, "backend": settings.backend,
                                 "horizon": settings.horizon, "integrator": settings.integrator})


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
