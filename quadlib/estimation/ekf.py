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

Update (4.71)-(4.73) with H of (4.78).  The gain comes from a Cholesky factorisation of S (no explicit
inverse) and the covariance update uses the Joseph form ``(I - K H) P (I - K H)^T + K R K^T``, algebraically
equal to (4.73) for the optimal gain but symmetric and positive definite by construction; P is symmetrised and
checked (Cholesky) after every prediction and update, and a :class:`CovarianceError` is raised if it stops
being symmetric positive definite.  Both steps are compiled CasADi functions evaluated for a whole batch of
filters in one call (:mod:`quadlib.estimation.ekf_steps`, the one implementation of the equations).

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

import numpy as np

from quadlib.core.validate import finite_array, non_negative, positive, positive_int, psd_matrix, spd_matrix
from quadlib.estimation.ekf_steps import (  # noqa: F401  (transition_function re-exported: the filter's model)
    N_MEAS,
    BatchedStep,
    prediction_function,
    transition_function,
    update_function,
)
from quadlib.estimation.noise import NoiseModel
from quadlib.estimation.thesis_jacobian import (  # noqa: F401  (re-exported: the filter's Jacobian discussion)
    THESIS_4_77_APPARENT_ORDER,
    exact_continuous_jacobian,
    jacobian_comparison,
    thesis_jacobian_4_77,
)
from quadlib.vehicle.model import N_INPUTS, N_STATES, THETA_SINGULAR, SingularityError, State
from quadlib.vehicle.params import QuadParams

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


# --- the transition Jacobian -----------------------------------------------------------------------------

def discrete_transition_jacobian(x, u, params: QuadParams = QuadParams(), dt: float = 0.01,
                                 method: str = "euler", substeps: int = 1) -> np.ndarray:
    """Phi = d f / d X (12, 12) of the discretised model at ``(x, u)``, by CasADi AD."""
    x = finite_array("x", x, (N_STATES,))
    u = finite_array("u", u, (N_INPUTS,))
    _, Phi = transition_function(params, positive("dt", dt), method, positive_int("substeps", substeps))(x, u)
    return np.asarray(Phi)


# --- the filter ---------------------------------------------------------------------------------------------

def _check_covariance(P: np.ndarray, asymmetry: np.ndarray, pivots: np.ndarray, stage: str, rows=None) -> None:
    """Raise :class:`CovarianceError` naming the filter (``P[i]`` for filter i of a batch) unless every new
    covariance ``P`` (n, 12, 12) of a step is finite, was symmetric to a relative 1e-8 before being symmetrised
    (``asymmetry`` (n,)) and is positive definite (its Cholesky ``pivots`` (n, 12) all > 0), see
    :func:`quadlib.estimation.ekf_steps.covariance_check`; ``rows`` = the filters checked (default: all)."""
    def which(bad: np.ndarray) -> str:
        first = int(np.flatnonzero(bad)[0])
        return "P" if P.shape[0] == 1 else f"P[{first if rows is None else int(rows[first])}]"
    if not np.isfinite(P).all():                    # one pass in the usual case; which filter only on failure
        raise CovarianceError(f"{which(~np.isfinite(P).all(axis=(1, 2)))} became non-finite after the {stage}")
    if (asymmetry > 1e-8).any():
        raise CovarianceError(f"{which(asymmetry > 1e-8)} lost symmetry after the {stage} (relative asymmetry "
                              f"{asymmetry.max():.3g})")
    if not (pivots > 0.0).all():
        bad = ~(pivots > 0.0).all(axis=1)
        smallest = np.linalg.eigvalsh(P[bad]).min()
        raise CovarianceError(f"{which(bad)} is not positive definite after the {stage} (smallest eigenvalue "
                              f"{smallest:.3g})")


#: The event counters of a filter (see :class:`EKF`).
COUNTERS = ("ekf_predictions", "ekf_updates", "ekf_partial_updates", "ekf_rejected_nan", "ekf_rejected_gate")


class EKFBatch:
    """``n`` independent filters of one tuning and one model, stepped together: the equations of :class:`EKF`
    (which is one row of a batch: there is one implementation), evaluated for every filter in one call of the
    compiled steps of :mod:`quadlib.estimation.ekf_steps`.

    ``x`` (n, 12) estimates, ``P`` (n, 12, 12) covariances, ``counts`` (per counter of :data:`COUNTERS`, an (n,)
    int array), ``last_innovation`` (n, 6), ``last_status`` (n,) list.  :meth:`predict` and :meth:`update`
    take one row per filter, or per filter of ``index`` (an int array selecting some filters) when given.
    Filters are independent: a batch gives every filter exactly what it gives that filter alone (tested).
    """

    def __init__(self, settings: EKFSettings, params: QuadParams, x0: np.ndarray) -> None:
        if not isinstance(settings, EKFSettings):
            raise ValueError(f"settings must be an EKFSettings, got {type(settings).__name__}")
        if not isinstance(params, QuadParams):
            raise ValueError(f"params must be a QuadParams, got {type(params).__name__}")
        x0 = finite_array("x0", x0)
        if x0.ndim != 2 or x0.shape[1] != N_STATES or x0.shape[0] < 1:
            raise ValueError(f"x0 must have shape (n, {N_STATES}) (one initial estimate per filter), got {x0.shape}")
        self.settings, self.params = settings, params
        n = x0.shape[0]
        self.x = np.array(x0, dtype=float)
        self.P = np.repeat(np.asarray(settings.P0)[None], n, axis=0)
        self.counts = {key: np.zeros(n, dtype=np.int64) for key in COUNTERS}
        self.last_innovation = np.full((n, N_MEAS), np.nan)
        self.last_status = [""] * n
        self._steps: dict[tuple[str, int], BatchedStep] = {}
        for kind in ("predict", "update"):                              # built in the set-up, not in the loop
            self._step(kind, n)

    def _step(self, kind: str, n: int) -> BatchedStep:
        """The compiled ``'predict'`` or ``'update'`` step of ``n`` filters, its shared inputs (Q_xi; R_v and the
        gate) filled in (those of the whole batch are built with it, others on first use)."""
        key = (kind, n)
        if key not in self._steps:
            s = self.settings
            if kind == "predict":
                step = BatchedStep(prediction_function(self.params, s.dt, s.method, s.substeps), n, ("Q",))
                step.inputs["Q"][:] = s.Q_per_sample
            else:
                step = BatchedStep(update_function(), n, ("R", "gate"))
                step.inputs["R"][:] = s.R
                step.inputs["gate"][...] = np.inf if s.innovation_gate_sigma is None else s.innovation_gate_sigma
            self._steps[key] = step
        return self._steps[key]

    def __len__(self) -> int:
        return self.x.shape[0]

    @classmethod
    def join(cls, filters) -> "EKFBatch":
        """One batch holding the filters (:class:`EKF` of one ``settings`` object and equal ``params``); from
        now on each filter is a row of it (same state, counters and behaviour, now stepped together)."""
        filters = list(filters)
        first = filters[0]
        for f in filters:
            if type(f) is not EKF or f.settings is not first.settings or f.params != first.params:
                raise ValueError("EKFBatch.join: the filters must be plain EKFs of one EKFSettings object and "
                                 "equal params")
        batch = cls(first.settings, first.params, np.stack([f.x for f in filters]))
        batch.P[:] = np.stack([f.P for f in filters])
        for key in COUNTERS:
            batch.counts[key][:] = [f.counters[key] for f in filters]
        batch.last_innovation[:] = np.stack([f.last_innovation for f in filters])
        batch.last_status = [f.last_status for f in filters]
        for row, f in enumerate(filters):
            f._attach(batch, row)
        return batch

    def _rows(self, index) -> np.ndarray:
        return np.arange(len(self)) if index is None else np.asarray(index, dtype=np.intp)

    def predict(self, u, index=None) -> None:
        """Prediction step of every (or every ``index``) filter: X^- = f(X^+, U) (4.69), P^- = Phi P^+ Phi^T +
        Q_xi (4.70) with Phi = df/dX; ``u`` (n, 4) the inputs applied over the coming period [N, N m]."""
        rows = None if index is None else self._rows(index)
        every = slice(None) if rows is None else rows                            # all filters: no index copies
        n = len(self) if rows is None else rows.size
        u = finite_array("u", u, (n, N_INPUTS))
        step = self._step("predict", n)                                          # one call for all filters
        given, out = step.inputs, step.outputs
        given["x"][:], given["u"][:], given["P"][:] = self.x[every], u, self.P[every]
        x_next = out["x_next"]
        if not step() or not np.isfinite(x_next).all():
            raise FloatingPointError("EKF predicted state became non-finite")
        theta = x_next[:, State.THETA]
        if np.any(np.abs(theta) >= THETA_SINGULAR):
            raise SingularityError(f"EKF estimate reached the Euler-angle singularity (theta_hat = "
                                   f"{theta[np.argmax(np.abs(theta))]:.4f} rad)")
        _check_covariance(out["P_next"], out["asymmetry"], out["pivots"], "prediction (4.70)", rows)
        self.x[every], self.P[every] = x_next, out["P_next"]
        self.counts["ekf_predictions"][every] += 1

    def update(self, z, index=None) -> list[str]:
        """Measurement update (4.71)-(4.73) of every (or every ``index``) filter with ``z`` (n, 6) =
        ``[x y z phi theta psi]`` rows [m, m, m, rad, rad, rad]; returns each filter's status (see :class:`EKF`)."""
        rows = self._rows(index)
        try:
            z = np.asarray(z, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"z must be a numeric array of shape ({N_MEAS},), got {z!r}") from exc
        if z.shape != (rows.size, N_MEAS):
            raise ValueError(f"z must have shape ({N_MEAS},) [x y z phi theta psi] per filter, got shape {z.shape}")
        finite = np.isfinite(z)
        if finite.all():                                # the usual case: every component of every filter
            self._fuse(rows, z, finite)
        else:
            usable = finite.any(axis=1) & (finite.all(axis=1) | bool(self.settings.partial_updates))
            self.last_innovation[rows[~usable]] = np.nan
            self._count(rows[~usable], "rejected_nan")
            if usable.any():
                self._fuse(rows[usable], z[usable], finite[usable])
        return [self.last_status[r] for r in rows]

    def _fuse(self, rows: np.ndarray, z: np.ndarray, finite: np.ndarray) -> None:
        """(4.71)-(4.73) for the filters ``rows`` with measurements ``z`` whose components ``finite`` (a mask of
        the same shape, at least one per row) are fused, in one call of the compiled update; a filter whose
        innovation fails the gate keeps its estimate."""
        step = self._step("update", rows.size)
        given, out = step.inputs, step.outputs
        given["x"][:], given["P"][:] = self.x[rows], self.P[rows]
        given["z"][:] = np.where(finite, z, 0.0)
        given["mask"][:] = finite
        if not step():
            raise FloatingPointError("EKF update failed to evaluate")
        self.last_innovation[rows] = np.where(finite, out["nu"], np.nan)     # nu of (4.72), fused components
        gated = out["beyond_gate"] > 0
        if gated.any():
            self._count(rows[gated], "rejected_gate")
        go = ~gated
        if not go.any():
            return
        P_new = out["P_new"][go]
        _check_covariance(P_new, out["asymmetry"][go], out["pivots"][go], "update (4.73, Joseph form)", rows[go])
        rows, partial = rows[go], ~finite[go].all(axis=1)
        self.x[rows], self.P[rows] = out["x_new"][go], P_new
        self.counts["ekf_updates"][rows] += 1
        self.counts["ekf_partial_updates"][rows[partial]] += 1
        for r, part in zip(rows, partial):
            self.last_status[r] = "partial" if part else "fused"

    def _count(self, rows: np.ndarray, status: str) -> None:
        self.counts[f"ekf_{status}"][rows] += 1
        for r in rows:
            self.last_status[r] = status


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

    The filter is one row of an :class:`EKFBatch` (its own batch of one, or a fleet's after
    :meth:`EKFBatch.join`); ``x`` and ``P`` are views of that row.  In the closed loop of
    :func:`quadlib.simulation.closed_loop.run_closed_loop` the filter is called ``update(z_k)`` then
    ``predict(u_k)`` once per control period.
    """

    def __init__(self, settings: EKFSettings, params: QuadParams = QuadParams(), x0=None) -> None:
        if x0 is None:
            raise ValueError("x0 (initial estimate, shape (12,)) is required")
        x0 = finite_array("x0", x0, (N_STATES,))
        self._attach(EKFBatch(settings, params, x0[None]), 0)
        self.settings, self.params = settings, params

    def _attach(self, batch: EKFBatch, row: int) -> None:
        self._batch, self._row = batch, row
        self._index = None if len(batch) == 1 else np.array([row])

    @property
    def x(self) -> np.ndarray:
        return self._batch.x[self._row]

    @x.setter
    def x(self, value) -> None:
        self._batch.x[self._row] = value

    @property
    def P(self) -> np.ndarray:
        return self._batch.P[self._row]

    @P.setter
    def P(self, value) -> None:
        self._batch.P[self._row] = value

    @property
    def counters(self) -> dict[str, int]:
        return {key: int(v[self._row]) for key, v in self._batch.counts.items()}

    @property
    def last_innovation(self) -> np.ndarray:
        return self._batch.last_innovation[self._row]

    @property
    def last_status(self) -> str:
        return self._batch.last_status[self._row]

    def predict(self, u) -> None:
        """Prediction step: X^- = f(X^+, U) (4.69), P^- = Phi P^+ Phi^T + Q_xi (4.70) with Phi = df/dX.

        ``u`` is the input applied over the coming period, [T M_phi M_theta M_psi] in [N, N m, N m, N m].
        """
        self._batch.predict(finite_array("u", u, (N_INPUTS,))[None], self._index)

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
        return self._batch.update(z[None], self._index)[0]

    @property
    def std(self) -> np.ndarray:
        """Standard deviations sqrt(diag P) (12,) in state units."""
        return np.sqrt(np.diag(self.P))
