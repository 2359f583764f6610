"""Extended Kalman filter of thesis section 4.4, eqs. (4.63)-(4.79), on the model of :mod:`quadlib.vehicle.model`.

Prediction model
    The filter propagates the estimate with :func:`quadlib.vehicle.model.discrete_dynamics`, by default one explicit
    Euler step per sample as in (4.65): ``f(X, U) = X + T F(X, U)``.  Its transition Jacobian
    ``Phi = df/dX`` is obtained by CasADi automatic differentiation of that same function (built once per
    parameter set / sampling time), so the filter, the NMPC and the plant share one definition of (3.30).

Two points where we deliberately depart from the thesis's text (also stated in :func:`jacobian_comparison`):

* (4.67) defines ``A = dF/dX``, the *continuous* Jacobian, and (4.70) then uses it as if it were the
  transition matrix of the discrete model.  The covariance of the discrete model (4.65) propagates with
  ``Phi = df/dX = I + T dF/dX`` (Euler); we use ``Phi``.
* The hand-written Jacobian (4.77) is not the Jacobian of (3.30): it omits every translational-acceleration
  term d(xddot, yddot, zddot)/d(phi, theta, psi), and its rows/columns 7-9 and 10-12 are the rates and the
  angles swapped (plus one misplaced and one missing entry in the phi-dot row).  :func:`thesis_jacobian_4_77`
  reproduces it as printed so the notebook can show the difference; the filter never uses it.

Update (4.71)-(4.73) with H of (4.78).  The gain is computed with a Cholesky solve (no explicit inverse) and
the covariance update uses the Joseph form ``(I - K H) P (I - K H)^T + K R K^T``, algebraically equal to
(4.73) for the optimal gain but symmetric and positive definite by construction; P is symmetrised and
checked (Cholesky) after every prediction and update, and a :class:`CovarianceError` is raised if it stops
being symmetric positive definite.

Measurement handling (our choices, counted in :attr:`EKF.counters`):

* the yaw innovation is wrapped to (-pi, pi] (an AHRS reports a wrapped heading);
* non-finite (NaN/inf) components are missing data: with ``partial_updates=True`` only the finite
  components are fused (``ekf_partial_updates``); a measurement with no finite component, or any missing
  component when ``partial_updates=False``, is skipped (``ekf_rejected_nan``);
* innovation gate: if any fused component has ``|nu_i| > gate sqrt(S_ii)`` the whole measurement is
  rejected (``ekf_rejected_gate``), a spike in one sensor channel being taken as a corrupt sample.  Beware
  that a gate cannot recover a filter whose estimate has already drifted far outside its own covariance
  (every later measurement would be rejected); ``innovation_gate_sigma=None`` disables it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np
import scipy.linalg

from quadlib.core.validate import finite_array, non_negative, positive, positive_int, psd_matrix, spd_matrix
from quadlib.estimation.noise import Z_PSI, NoiseModel
from quadlib.vehicle.model import (
    MEASURED_STATES,
    N_INPUTS,
    N_STATES,
    STATE_NAMES,
    THETA_SINGULAR,
    SingularityError,
    State,
    casadi_dynamics,
    discrete_dynamics,
    h_mes,
    measurement_matrix,
    wrap_to_pi,
)
from quadlib.vehicle.params import QuadParams

N_MEAS = len(MEASURED_STATES)

#: Thesis eq. (4.79): diagonal of the per-sample process-noise covariance Q_xi (state^2 units).
THESIS_Q_XI_DIAG = (0.05, 0.02, 0.02, 0.02, 5.0, 5.0, 0.02, 0.02, 0.0002, 0.02, 0.02, 0.0002)
#: How Q of :class:`EKFSettings` is read: per sample (as used, whatever T) or per second (Q_d = Q T).
Q_TIME_BASES = ("sample", "second")
#: Thesis eq. (4.79): diagonal of the measurement-noise covariance R_v [m^2, m^2, m^2, rad^2, rad^2, rad^2].
THESIS_R_V_DIAG = (3.5, 2.0, 2.0, 1e-6, 1e-6, 5e-5)
#: Thesis eq. (4.79): diagonal of the initial estimation-error covariance P_0 = 0.001 I.
THESIS_P0_DIAG = (0.001,) * N_STATES


class CovarianceError(FloatingPointError):
    """Raised when the filter covariance P stops being symmetric positive definite."""


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class EKFSettings:
    """Tuning of the EKF (defaults: thesis eq. (4.79)).

    Attributes
    ----------
    dt : sampling time T of (4.65) [s]; must equal the period at which :meth:`EKF.predict` is called
        (the control period of the closed loop)
    Q : per-sample process-noise covariance Q_xi of (4.65)/(4.70), 12 diagonal entries or a 12x12 PSD
        matrix, in squared state units per sample (m^2, m^2/s^2, rad^2, rad^2/s^2).  The thesis's values were
        tuned at its own (unstated) sampling time and are used unchanged whatever ``dt`` (``q_time_basis``
        ``'sample'``), or read as a covariance per second, giving Q_d = Q dt per sample (``'second'``).
    R : measurement-noise covariance R_v of (4.71), 6 diagonal entries or a 6x6 PD matrix, order of (3.29),
        [m^2, m^2, m^2, rad^2, rad^2, rad^2]
    P0 : initial estimation-error covariance, 12 diagonal entries or 12x12 PD
    innovation_gate_sigma : reject a measurement if any fused innovation exceeds this many standard
        deviations sqrt(S_ii) of its predicted innovation covariance S = H P H^T + R; ``None`` disables
    method : prediction model, ``'euler'`` (thesis (4.65)) or ``'rk4'``
    substeps : integration sub-steps per sample of the prediction model
    partial_updates : fuse the finite components of a measurement that has some NaN/inf components (else
        skip the whole measurement)
    q_time_basis : ``'sample'`` (default) or ``'second'``: see ``Q``; :attr:`Q_per_sample` is what (4.70) adds

    The matrices are stored as read-only ``(n, n)`` arrays.
    """

    dt: float
    Q: np.ndarray = field(default_factory=lambda: np.array(THESIS_Q_XI_DIAG))
    R: np.ndarray = field(default_factory=lambda: np.array(THESIS_R_V_DIAG))
    P0: np.ndarray = field(default_factory=lambda: np.array(THESIS_P0_DIAG))
    innovation_gate_sigma: float | None = 10.0
    method: str = "euler"
    substeps: int = 1
    partial_updates: bool = True
    q_time_basis: str = "sample"

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", positive("EKFSettings.dt", self.dt))
        object.__setattr__(self, "Q", _read_only(psd_matrix("EKFSettings.Q", self.Q, N_STATES)))
        object.__setattr__(self, "R", _read_only(spd_matrix("EKFSettings.R", self.R, N_MEAS)))
        object.__setattr__(self, "P0", _read_only(spd_matrix("EKFSettings.P0", self.P0, N_STATES)))
        if self.innovation_gate_sigma is not None:
            object.__setattr__(self, "innovation_gate_sigma",
                               positive("EKFSettings.innovation_gate_sigma", self.innovation_gate_sigma))
        if self.method not in ("euler", "rk4"):
            raise ValueError(f"EKFSettings.method must be 'euler' (thesis 4.65) or 'rk4', got {self.method!r}")
        object.__setattr__(self, "substeps", positive_int("EKFSettings.substeps", self.substeps))
        if not isinstance(self.partial_updates, (bool, np.bool_)):
            raise ValueError(f"EKFSettings.partial_updates must be a bool, got {self.partial_updates!r}")
        if self.q_time_basis not in Q_TIME_BASES:
            raise ValueError(f"EKFSettings.q_time_basis must be one of {Q_TIME_BASES}, got {self.q_time_basis!r}")

    @property
    def Q_per_sample(self) -> np.ndarray:
        """The process-noise covariance added per prediction in (4.70): Q, or Q dt when Q is per second."""
        return self.Q if self.q_time_basis == "sample" else self.Q * self.dt

    @classmethod
    def thesis_4_79(cls, dt: float, **overrides) -> "EKFSettings":
        """The thesis's tuning (4.79) at sampling time ``dt`` [s] (the same as the defaults)."""
        return cls(dt=dt, **overrides)

    @classmethod
    def matched_to(cls, noise: NoiseModel, dt: float, P0=THESIS_P0_DIAG, q_floor: float = 1e-10,
                   **overrides) -> "EKFSettings":
        """A filter whose Q and R equal the true noise of ``noise`` (not the thesis's tuning).

        Q = ``noise.process_covariance(dt)`` plus ``q_floor`` on every state (a tiny allowance for the
        Euler-vs-RK4 model mismatch), R = ``noise.measurement_covariance()`` (all its levels must be > 0).
        """
        r = noise.measurement_covariance()
        if np.any(r <= 0.0):
            raise ValueError("matched_to needs strictly positive measurement noise levels (R must be PD)")
        q = noise.process_covariance(dt) + non_negative("q_floor", q_floor)
        return cls(dt=dt, Q=q, R=r, P0=P0, **overrides)


# --- CasADi functions, built once per (params, dt, method, substeps) -------------------------------------

@lru_cache(maxsize=64)
def transition_function(params: QuadParams, dt: float, method: str = "euler", substeps: int = 1) -> ca.Function:
    """CasADi function ``(x, u) -> (x_next, Phi)``: the prediction model (4.65)/(4.69) and its AD Jacobian.

    ``Phi = d x_next / d x`` is the transition matrix used in (4.70) (``I + T dF/dX`` for one Euler step).
    """
    f = discrete_dynamics(params, dt, method, substeps)
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    x_next = f(x, u)
    return ca.Function("ekf_transition", [x, u], [x_next, ca.jacobian(x_next, x)],
                       ["x", "u"], ["x_next", "Phi"])


@lru_cache(maxsize=32)
def _continuous_jacobian_function(params: QuadParams) -> ca.Function:
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    F = casadi_dynamics(params)(x, u)
    return ca.Function("dF_dX", [x, u], [ca.jacobian(F, x)], ["x", "u"], ["A"])


def discrete_transition_jacobian(x, u, params: QuadParams = QuadParams(), dt: float = 0.01,
                                 method: str = "euler", substeps: int = 1) -> np.ndarray:
    """Phi = d f / d X (12, 12) of the discretised model at ``(x, u)``, by CasADi AD."""
    x = finite_array("x", x, (N_STATES,))
    u = finite_array("u", u, (N_INPUTS,))
    _, Phi = transition_function(params, positive("dt", dt), method, positive_int("substeps", substeps))(x, u)
    return np.asarray(Phi)


def exact_continuous_jacobian(x, u, params: QuadParams = QuadParams()) -> np.ndarray:
    """A = dF/dX (12, 12) of (3.30) at ``(x, u)`` (the quantity (4.67) defines), by CasADi AD."""
    x = finite_array("x", x, (N_STATES,))
    u = finite_array("u", u, (N_INPUTS,))
    return np.asarray(_continuous_jacobian_function(params)(x, u))


def thesis_jacobian_4_77(x, params: QuadParams = QuadParams()) -> np.ndarray:
    """The hand-written Jacobian A of eq. (4.77), EXACTLY as printed (for comparison only).

    The thesis lists its nonzero entries with 1-based indices A_{i,j}; entry A_{i,j} is stored here at
    ``[i - 1, j - 1]``.  It depends on the state only (no thrust term).  It is *not* dF/dX of (3.30): see
    :func:`jacobian_comparison`.
    """
    x = finite_array("x", x, (N_STATES,))
    p = params
    phi, theta = x[State.PHI], x[State.THETA]
    pr, qr, rr = x[State.P], x[State.Q], x[State.R]
    sf, cf, tt, ct, st = np.sin(phi), np.cos(phi), np.tan(theta), np.cos(theta), np.sin(theta)
    printed = {  # (i, j) 1-based, as in (4.77)
        (1, 4): 1.0,
        (2, 5): 1.0,
        (3, 6): 1.0,
        (7, 8): -(p.Iz - p.Iy) / p.Ix * rr,
        (7, 9): -(p.Iz - p.Iy) / p.Ix * qr,
        (8, 7): -(p.Ix - p.Iz) / p.Iy * rr,
        (8, 9): -(p.Ix - p.Iz) / p.Iy * pr,
        (9, 7): -(p.Iy - p.Ix) / p.Iz * qr,
        (9, 8): -(p.Iy - p.Ix) / p.Iz * pr,
        (10, 7): 1.0,
        (10, 8): sf * tt,
        (10, 9): cf * tt,
        (10, 10): cf * tt * qr,
        (10, 11): -sf * tt * rr,
        (11, 8): cf,
        (11, 9): -sf,
        (11, 10): -sf * qr - cf * rr,
        (12, 8): sf / ct,
        (12, 9): cf / ct,
        (12, 10): cf / ct * qr - sf / ct * rr,
        (12, 11): (sf * st * qr + cf * st * rr) / ct ** 2,
    }
    A = np.zeros((N_STATES, N_STATES))
    for (i, j), value in printed.items():
        A[i - 1, j - 1] = value
    return A


#: State order the thesis's (4.77) appears to use: rates (p q r) at 7-9, angles (phi theta psi) at 10-12.
THESIS_4_77_APPARENT_ORDER = (State.X, State.Y, State.Z, State.XDOT, State.YDOT, State.ZDOT,
                              State.P, State.Q, State.R, State.PHI, State.THETA, State.PSI)


def _entry_name(i: int, j: int) -> str:
    return f"d({STATE_NAMES[i]}')/d({STATE_NAMES[j]})"


def _differences(A_thesis: np.ndarray, A_exact: np.ndarray, atol: float, order) -> list[dict]:
    out = []
    for a in range(N_STATES):
        for b in range(N_STATES):
            if abs(A_thesis[a, b] - A_exact[a, b]) > atol:
                i, j = order[a], order[b]
                out.append({"thesis_index": (a + 1, b + 1), "entry": _entry_name(i, j),
                            "thesis": float(A_thesis[a, b]), "exact": float(A_exact[a, b]),
                            "kind": ("missing" if A_thesis[a, b] == 0.0 else
                                     "spurious" if A_exact[a, b] == 0.0 else "wrong value")})
    return out


def jacobian_comparison(x, u, params: QuadParams = QuadParams(), atol: float = 1e-12) -> dict:
    """Compare the printed Jacobian (4.77) with the exact dF/dX of (3.30) at ``(x, u)``.

    Returns a dict (JSON-able) with

    * ``max_abs_diff`` and ``differing_entries`` for (4.77) read in the state order of (3.24), each entry a
      dict ``{thesis_index (1-based), entry (e.g. "d(xdot')/d(theta)" for the row-xdot derivative of
      (3.30) with respect to theta), thesis, exact, kind}`` with kind ``missing`` / ``spurious`` /
      ``wrong value``;
    * the same under the reading that (4.77) swapped the angles and the rates
      (``THESIS_4_77_APPARENT_ORDER``): ``max_abs_diff_reordered``, ``differing_entries_reordered``;
    * ``A_thesis``, ``A_exact`` as nested lists.

    Choose a generic point (nonzero angles, rates and thrust): at hover many entries vanish on both sides.
    """
    A_thesis = thesis_jacobian_4_77(x, params)
    A_exact = exact_continuous_jacobian(x, u, params)
    natural = tuple(State)
    perm = list(THESIS_4_77_APPARENT_ORDER)
    A_exact_reordered = A_exact[np.ix_(perm, perm)]  # exact Jacobian written in the thesis's apparent order
    diff = _differences(A_thesis, A_exact, atol, natural)
    diff_r = _differences(A_thesis, A_exact_reordered, atol, THESIS_4_77_APPARENT_ORDER)
    return {
        "max_abs_diff": float(np.max(np.abs(A_thesis - A_exact))),
        "n_differing": len(diff),
        "differing_entries": diff,
        "max_abs_diff_reordered": float(np.max(np.abs(A_thesis - A_exact_reordered))),
        "n_differing_reordered": len(diff_r),
        "differing_entries_reordered": diff_r,
        "A_thesis": A_thesis.tolist(),
        "A_exact": A_exact.tolist(),
    }


# --- the filter ---------------------------------------------------------------------------------------------

def _check_spd(name: str, P: np.ndarray, stage: str) -> np.ndarray:
    """Symmetrise ``P`` and check that it is symmetric positive definite; raise :class:`CovarianceError`."""
    if not np.all(np.isfinite(P)):
        raise CovarianceError(f"{name} became non-finite after the {stage}")
    scale = max(float(np.max(np.abs(P))), 1e-300)
    asym = float(np.max(np.abs(P - P.T))) / scale
    if asym > 1e-8:
        raise CovarianceError(f"{name} lost symmetry after the {stage} (relative asymmetry {asym:.3g})")
    P = 0.5 * (P + P.T)
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        raise CovarianceError(f"{name} is not positive definite after the {stage} "
                              f"(smallest eigenvalue {np.linalg.eigvalsh(P).min():.3g})") from None
    return P


class EKF:
    """Extended Kalman filter (4.69)-(4.73) for the quadrotor with GPS + AHRS measurements (4.76).

    Parameters
    ----------
    settings : :class:`EKFSettings` (``dt`` must be the period of the :meth:`predict` calls)
    params : model parameters of the prediction model
    x0 : initial estimate X_hat_0 (12,), order of (3.24); P starts at ``settings.P0``

    Attributes
    ----------
    x : current estimate (12,) (after the last call)
    P : current estimation-error covariance (12, 12)
    counters : ``ekf_predictions``, ``ekf_updates`` (measurements fused, partial ones included),
        ``ekf_partial_updates``, ``ekf_rejected_nan``, ``ekf_rejected_gate``
    last_innovation : last innovation nu = z - h_mes(x^-) (6,), NaN where not fused
    last_status : ``'fused'``, ``'partial'``, ``'rejected_nan'`` or ``'rejected_gate'``

    In the closed loop of :func:`quadlib.simulation.closed_loop.run_closed_loop` the filter is called
    ``update(z_k)`` then
    ``predict(u_k)`` once per control period.
    """

    def __init__(self, settings: EKFSettings, params: QuadParams = QuadParams(), x0=None) -> None:
        if not isinstance(settings, EKFSettings):
            raise ValueError(f"settings must be an EKFSettings, got {type(settings).__name__}")
        if not isinstance(params, QuadParams):
            raise ValueError(f"params must be a QuadParams, got {type(params).__name__}")
        if x0 is None:
            raise ValueError("x0 (initial estimate, shape (12,)) is required")
        self.settings = settings
        self.params = params
        self._transition = transition_function(params, settings.dt, settings.method, settings.substeps)
        self._H = measurement_matrix()
        self._I = np.eye(N_STATES)
        self.x = finite_array("x0", x0, (N_STATES,)).copy()
        self.P = np.array(settings.P0)
        self.counters = {"ekf_predictions": 0, "ekf_updates": 0, "ekf_partial_updates": 0,
                         "ekf_rejected_nan": 0, "ekf_rejected_gate": 0}
        self.last_innovation = np.full(N_MEAS, np.nan)
        self.last_status = ""

    def predict(self, u) -> None:
        """Prediction step: X^- = f(X^+, U) (4.69), P^- = Phi P^+ Phi^T + Q_xi (4.70) with Phi = df/dX.

        ``u`` is the input applied over the coming period, [T M_phi M_theta M_psi] in [N, N m, N m, N m].
        """
        u = finite_array("u", u, (N_INPUTS,))
        x_next, Phi = self._transition(self.x, u)
        x_next = np.asarray(x_next).reshape(N_STATES)
        Phi = np.asarray(Phi)
        if not np.all(np.isfinite(x_next)):
            raise FloatingPointError("EKF predicted state became non-finite")
        if abs(x_next[State.THETA]) >= THETA_SINGULAR:
            raise SingularityError(f"EKF estimate reached the Euler-angle singularity (theta_hat = "
                                   f"{x_next[State.THETA]:.4f} rad)")
        self.P = _check_spd("P", Phi @ self.P @ Phi.T + self.settings.Q_per_sample, "prediction (4.70)")
        self.x = x_next
        self.counters["ekf_predictions"] += 1

    def update(self, z) -> str:
        """Measurement update (4.71)-(4.73) with ``z = [x y z phi theta psi]`` (6,) [m, m, m, rad, rad, rad].

        Non-finite components are treated as missing (see the module docstring).  Returns the status
        (``'fused'``, ``'partial'``, ``'rejected_nan'``, ``'rejected_gate'``), also kept in ``last_status``.
        """
        try:
            z = np.asarray(z, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"z must be a numeric array of shape ({N_MEAS},), got {z!r}") from exc
        if z.shape != (N_MEAS,):
            raise ValueError(f"z must have shape ({N_MEAS},) [x y z phi theta psi], got shape {z.shape}")
        self.last_innovation = np.full(N_MEAS, np.nan)
        ok = np.isfinite(z)
        if not ok.any() or (not ok.all() and not self.settings.partial_updates):
            return self._reject("rejected_nan")
        rows = np.flatnonzero(ok)
        H = self._H[rows]
        R = self.settings.R[np.ix_(rows, rows)]
        nu = z[rows] - h_mes(self.x)[rows]                         # innovation of (4.72)
        psi_row = np.flatnonzero(rows == Z_PSI)
        nu[psi_row] = wrap_to_pi(nu[psi_row])                       # heading innovation in (-pi, pi]
        S = H @ self.P @ H.T + R                                    # innovation covariance of (4.71)
        gate = self.settings.innovation_gate_sigma
        if gate is not None and np.any(np.abs(nu) > gate * np.sqrt(np.diag(S))):
            self.last_innovation[rows] = nu
            return self._reject("rejected_gate")
        PHt = self.P @ H.T
        K = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S), PHt.T).T   # (4.71): K = P H^T S^-1
        self.x = self.x + K @ nu                                           # (4.72)
        IKH = self._I - K @ H
        self.P = _check_spd("P", IKH @ self.P @ IKH.T + K @ R @ K.T, "update (4.73, Joseph form)")
        self.last_innovation[rows] = nu
        self.counters["ekf_updates"] += 1
        if rows.size < N_MEAS:
            self.counters["ekf_partial_updates"] += 1
            self.last_status = "partial"
        else:
            self.last_status = "fused"
        return self.last_status

    def _reject(self, status: str) -> str:
        self.counters[f"ekf_{status}"] += 1
        self.last_status = status
        return status

    @property
    def std(self) -> np.ndarray:
        """Standard deviations sqrt(diag P) (12,) in state units."""
        return np.sqrt(np.diag(self.P))
