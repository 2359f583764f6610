"""Tests of quadlib.estimation.ekf (EKF of thesis section 4.4) and quadlib.estimation.noise (the injected noise)."""
from __future__ import annotations

import numpy as np
import pytest

from quadlib.control.pd import CascadePD, PDGains
from quadlib.estimation.ekf import (
    EKF,
    THESIS_P0_DIAG,
    THESIS_Q_XI_DIAG,
    THESIS_R_V_DIAG,
    CovarianceError,
    EKFSettings,
    discrete_transition_jacobian,
    exact_continuous_jacobian,
    jacobian_comparison,
    thesis_jacobian_4_77,
)
from quadlib.estimation.noise import Z_PSI, NoiseModel
from quadlib.reproduction.metrics import fraction_within_3sigma
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.vehicle.model import (
    MEASURED_STATES,
    N_STATES,
    Input,
    State,
    casadi_dynamics,
    discrete_dynamics,
    h_mes,
    hover_input,
    measurement_matrix,
)
from quadlib.vehicle.params import QuadParams
from quadlib.vehicle.reference import chapter4_reference

PARAMS = QuadParams()
DT = 0.01  # PD control period [s]
POSITIONS = (State.X, State.Y, State.Z)


def random_state_input(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A generic state (|phi|, |theta| <= 1 rad, far from the singularity) and input."""
    x = np.empty(N_STATES)
    x[list(POSITIONS)] = rng.uniform(-5, 5, 3)
    x[[State.XDOT, State.YDOT, State.ZDOT]] = rng.uniform(-2, 2, 3)
    x[[State.PHI, State.THETA]] = rng.uniform(-1.0, 1.0, 2)
    x[State.PSI] = rng.uniform(-np.pi, np.pi)
    x[[State.P, State.Q, State.R]] = rng.uniform(-2, 2, 3)
    u = np.array([rng.uniform(0.0, 2.1), *rng.uniform(-2, 2, 3)])
    return x, u


def central_difference(fun, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    J = np.empty((N_STATES, N_STATES))
    for j in range(N_STATES):
        dx = np.zeros(N_STATES)
        dx[j] = h
        J[:, j] = (fun(x + dx) - fun(x - dx)) / (2 * h)
    return J


def pd_run(t_final: float, ekf: EKF, noise: NoiseModel, seed: int):
    ref = chapter4_reference()
    return run_closed_loop(CascadePD(PDGains.thesis_table_4_3(), ref, DT), ref, chapter4_x0(), t_final, DT,
                           estimator=ekf, noise=noise, rng=np.random.default_rng(seed))


class CheckedEKF(EKF):
    """EKF that records, after every step, how far P is from symmetric positive definite."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.min_eig = np.inf
        self.max_asym = 0.0

    def _record(self):
        self.min_eig = min(self.min_eig, float(np.linalg.eigvalsh(self.P).min()))
        self.max_asym = max(self.max_asym, float(np.max(np.abs(self.P - self.P.T))))

    def predict(self, u):
        super().predict(u)
        self._record()

    def update(self, z):
        status = super().update(z)
        self._record()
        return status


# --- Jacobians --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("method,dt", [("euler", 0.01), ("euler", 0.05), ("rk4", 0.05)])
def test_transition_jacobian_matches_central_differences(method, dt):
    rng = np.random.default_rng(3)
    f = discrete_dynamics(PARAMS, dt, method, 1)
    for _ in range(10):
        x, u = random_state_input(rng)
        Phi = discrete_transition_jacobian(x, u, PARAMS, dt, method)
        fd = central_difference(lambda xx: np.asarray(f(xx, u)).ravel(), x)
        np.testing.assert_allclose(Phi, fd, rtol=1e-6, atol=1e-7)


def test_euler_transition_is_identity_plus_dt_times_continuous_jacobian():
    rng = np.random.default_rng(4)
    x, u = random_state_input(rng)
    Phi = discrete_transition_jacobian(x, u, PARAMS, 0.02, "euler")
    np.testing.assert_allclose(Phi, np.eye(N_STATES) + 0.02 * exact_continuous_jacobian(x, u, PARAMS),
                               rtol=0, atol=1e-14)


def test_continuous_jacobian_matches_central_differences():
    rng = np.random.default_rng(5)
    F = casadi_dynamics(PARAMS)
    for _ in range(5):
        x, u = random_state_input(rng)
        fd = central_difference(lambda xx: np.asarray(F(xx, u)).ravel(), x)
        np.testing.assert_allclose(exact_continuous_jacobian(x, u, PARAMS), fd, rtol=1e-6, atol=1e-7)


def test_thesis_jacobian_4_77_is_as_printed_and_differs_from_exact():
    x = np.zeros(N_STATES)
    x[[State.PHI, State.THETA, State.PSI]] = (0.2, -0.3, 0.7)
    x[[State.P, State.Q, State.R]] = (0.5, -0.4, 0.3)
    u = np.array([2.0, 0.1, 0.2, 0.3])
    m, Ix, Iy, Iz = PARAMS.m, PARAMS.Ix, PARAMS.Iy, PARAMS.Iz
    phi, theta, psi = x[State.PHI], x[State.THETA], x[State.PSI]
    A_th = thesis_jacobian_4_77(x, PARAMS)
    A = exact_continuous_jacobian(x, u, PARAMS)
    # printed entries, 1-based indices of (4.77)
    assert A_th[7 - 1, 8 - 1] == pytest.approx(-(Iz - Iy) / Ix * x[State.R])
    assert A_th[10 - 1, 11 - 1] == pytest.approx(-np.sin(phi) * np.tan(theta) * x[State.R])
    assert A_th[12 - 1, 9 - 1] == pytest.approx(np.cos(phi) / np.cos(theta))
    # 21 printed nonzeros; with Ix = Iy (Table 4.2) the two (Iy - Ix) entries vanish
    assert np.count_nonzero(A_th) == 19
    assert np.count_nonzero(thesis_jacobian_4_77(x, QuadParams(Iy=0.12))) == 21
    # (4.77) has no translational-acceleration terms: d(xddot)/d(theta) = T/m cos(psi) cos(phi) cos(theta)
    assert A_th[State.XDOT, State.THETA] == 0.0
    assert A[State.XDOT, State.THETA] == pytest.approx(u[Input.T] / m * np.cos(psi) * np.cos(phi) * np.cos(theta))
    assert A[State.ZDOT, State.PHI] == pytest.approx(-u[Input.T] / m * np.cos(theta) * np.sin(phi))
    # the exact Jacobian has dp'/dq at (P, Q); (4.77) prints it at (7, 8) = (PHI, THETA)
    assert A[State.P, State.Q] == pytest.approx(A_th[State.PHI, State.THETA])
    assert A_th[State.P, State.Q] != pytest.approx(A[State.P, State.Q])

    cmp = jacobian_comparison(x, u, PARAMS)
    entries = {d["entry"]: d for d in cmp["differing_entries"]}
    assert entries["d(xdot')/d(theta)"]["kind"] == "missing"
    assert entries["d(xdot')/d(theta)"]["exact"] == pytest.approx(A[State.XDOT, State.THETA])
    assert cmp["max_abs_diff"] == pytest.approx(np.max(np.abs(A_th - A)))
    # read with rates and angles swapped, only the acceleration terms and the phi' row are wrong
    reordered = {d["entry"]: d["kind"] for d in cmp["differing_entries_reordered"]}
    expected_missing = {f"d({a}')/d({b})" for a in ("xdot", "ydot") for b in ("phi", "theta", "psi")}
    expected_missing |= {"d(zdot')/d(phi)", "d(zdot')/d(theta)"}
    assert reordered == {**{k: "missing" for k in expected_missing},
                         "d(phi')/d(phi)": "wrong value", "d(phi')/d(theta)": "wrong value"}
    assert cmp["n_differing_reordered"] == 10 < cmp["n_differing"]


# --- settings and input validation --------------------------------------------------------------------------

def test_settings_defaults_are_thesis_4_79():
    s = EKFSettings(dt=DT)
    np.testing.assert_array_equal(np.diag(s.Q), THESIS_Q_XI_DIAG)
    np.testing.assert_array_equal(np.diag(s.R), THESIS_R_V_DIAG)
    np.testing.assert_array_equal(np.diag(s.P0), THESIS_P0_DIAG)
    assert s.Q[State.YDOT, State.YDOT] == 5.0 and s.R[Z_PSI, Z_PSI] == 5e-5
    assert s.innovation_gate_sigma == 10.0 and s.method == "euler"
    with pytest.raises(ValueError):
        s.Q[0, 0] = 1.0  # read-only


@pytest.mark.parametrize("kwargs,field", [
    ({"dt": 0.0}, "dt"), ({"dt": np.nan}, "dt"),
    ({"Q": -np.ones(12)}, "Q"), ({"Q": np.ones(11)}, "Q"),
    ({"R": np.zeros(6)}, "R"), ({"R": np.ones((6, 5))}, "R"),
    ({"P0": np.r_[np.ones(11), -1.0]}, "P0"),
    ({"innovation_gate_sigma": 0.0}, "innovation_gate_sigma"),
    ({"method": "trapezoid"}, "method"), ({"substeps": 0}, "substeps"),
])
def test_settings_validation_names_the_field(kwargs, field):
    kw = {"dt": DT, **kwargs}
    with pytest.raises(ValueError, match=field):
        EKFSettings(**kw)


def test_filter_input_validation_names_the_field():
    s = EKFSettings(dt=DT)
    with pytest.raises(ValueError, match="x0"):
        EKF(s, PARAMS, np.zeros(11))
    with pytest.raises(ValueError, match="x0"):
        EKF(s, PARAMS, np.r_[np.nan, np.zeros(11)])
    ekf = EKF(s, PARAMS, np.zeros(N_STATES))
    with pytest.raises(ValueError, match="u"):
        ekf.predict(np.array([np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="u"):
        ekf.predict(np.zeros(3))
    with pytest.raises(ValueError, match="z"):
        ekf.update(np.zeros(5))
    assert ekf.counters["ekf_predictions"] == 0 and ekf.counters["ekf_updates"] == 0


# --- single-step behaviour ------------------------------------------------------------------------------

def test_update_matches_textbook_equations_4_71_to_4_73():
    rng = np.random.default_rng(7)
    x0, _ = random_state_input(rng)
    A = rng.standard_normal((N_STATES, N_STATES))
    P0 = A @ A.T + 0.1 * np.eye(N_STATES)
    ekf = EKF(EKFSettings(dt=DT, P0=P0, innovation_gate_sigma=None), PARAMS, x0)
    z = h_mes(x0) + rng.normal(0, 0.1, 6)
    H, R = measurement_matrix(), ekf.settings.R
    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R)                                # (4.71)
    assert ekf.update(z) == "fused"
    nu = z - h_mes(x0)
    np.testing.assert_allclose(ekf.x, x0 + K @ nu, rtol=1e-10, atol=1e-12)        # (4.72)
    np.testing.assert_allclose(ekf.P, (np.eye(N_STATES) - K @ H) @ P0, rtol=1e-8, atol=1e-10)  # (4.73)
    np.testing.assert_array_equal(ekf.P, ekf.P.T)


def test_predict_uses_the_shared_discrete_model_and_its_jacobian():
    rng = np.random.default_rng(8)
    x0, u = random_state_input(rng)
    ekf = EKF(EKFSettings(dt=DT), PARAMS, x0)
    ekf.predict(u)
    np.testing.assert_allclose(ekf.x, np.asarray(discrete_dynamics(PARAMS, DT, "euler", 1)(x0, u)).ravel(),
                               rtol=0, atol=1e-14)                                                # (4.69)
    Phi = discrete_transition_jacobian(x0, u, PARAMS, DT)
    np.testing.assert_allclose(ekf.P, Phi @ ekf.settings.P0 @ Phi.T + ekf.settings.Q, rtol=1e-12)  # (4.70)


def test_yaw_innovation_is_wrapped():
    x0 = np.zeros(N_STATES)
    x0[State.PSI] = np.pi - 0.01
    ekf = EKF(EKFSettings(dt=DT), PARAMS, x0)
    z = h_mes(x0)
    z[Z_PSI] = -np.pi + 0.01  # the same heading 0.02 rad further on, reported wrapped
    assert ekf.update(z) == "fused"
    assert ekf.last_innovation[Z_PSI] == pytest.approx(0.02, abs=1e-12)
    assert np.pi - 0.01 < ekf.x[State.PSI] < np.pi + 0.011


def test_nan_measurement_is_skipped_and_counted():
    x0 = chapter4_x0()
    ekf = EKF(EKFSettings(dt=DT), PARAMS, x0)
    P_before = ekf.P.copy()
    assert ekf.update(np.full(6, np.nan)) == "rejected_nan"
    np.testing.assert_array_equal(ekf.x, x0)
    np.testing.assert_array_equal(ekf.P, P_before)
    assert ekf.counters["ekf_rejected_nan"] == 1 and ekf.counters["ekf_updates"] == 0

    # partial NaN: the finite components are fused, the missing x is not
    z = h_mes(x0) + np.array([0.0, 0.5, 0.5, 0.0, 0.0, 0.0])
    z[0] = np.nan
    assert ekf.update(z) == "partial"
    assert ekf.counters["ekf_partial_updates"] == 1 and ekf.counters["ekf_updates"] == 1
    assert ekf.P[State.X, State.X] == pytest.approx(P_before[State.X, State.X])  # no information on x
    assert ekf.P[State.Y, State.Y] < P_before[State.Y, State.Y]
    assert ekf.x[State.Y] > x0[State.Y] and ekf.x[State.X] == x0[State.X]

    strict = EKF(EKFSettings(dt=DT, partial_updates=False), PARAMS, x0)
    assert strict.update(z) == "rejected_nan"
    np.testing.assert_array_equal(strict.x, x0)
    assert strict.counters["ekf_rejected_nan"] == 1


def test_spike_is_rejected_by_the_gate_and_fused_without_it():
    x0 = chapter4_x0()
    z = h_mes(x0)
    z[0] += 100.0  # +100 m GPS spike on x
    gated = EKF(EKFSettings(dt=DT), PARAMS, x0)
    assert gated.update(z) == "rejected_gate"
    np.testing.assert_array_equal(gated.x, x0)
    assert gated.counters["ekf_rejected_gate"] == 1 and gated.counters["ekf_updates"] == 0
    assert gated.last_innovation[0] == pytest.approx(100.0)
    assert gated.update(h_mes(x0) + 0.1) == "fused"  # an ordinary measurement still passes

    ungated = EKF(EKFSettings(dt=DT, innovation_gate_sigma=None), PARAMS, x0)
    assert ungated.update(z) == "fused"
    assert ungated.x[State.X] - x0[State.X] > 1e-3
    assert ungated.counters["ekf_rejected_gate"] == 0 and ungated.counters["ekf_updates"] == 1


def test_loss_of_positive_definiteness_is_raised():
    ekf = EKF(EKFSettings(dt=DT), PARAMS, np.zeros(N_STATES))
    ekf.P = -np.eye(N_STATES)
    with pytest.raises(CovarianceError, match="positive definite"):
        ekf.predict(hover_input(PARAMS))
    ekf.P = np.eye(N_STATES)
    ekf.P[0, 1] = 1.0  # asymmetric
    with pytest.raises(CovarianceError, match="symmetry"):
        ekf.predict(hover_input(PARAMS))


# --- closed loop ----------------------------------------------------------------------------------------

def test_noise_free_closed_loop_converges_to_the_truth():
    x_hat0 = chapter4_x0()
    x_hat0[State.X] += 0.2  # initial estimation error of 0.2 m
    ekf = EKF(EKFSettings(dt=DT), PARAMS, x_hat0)
    res = pd_run(10.0, ekf, NoiseModel.noiseless(), seed=0)
    err = res.x_hat - res.x
    assert err[0, State.X] > 0.19  # x_hat[0] is after the first update; R_v = 3.5 m^2 barely corrects it
    assert np.max(np.abs(err[-1, list(POSITIONS)])) < 1e-3
    assert np.max(np.abs(err[-1])) < 1e-2
    n = len(res.t)
    assert res.counters["ekf_updates"] == n and res.counters["ekf_predictions"] == n - 1
    assert res.counters["ekf_rejected_gate"] == 0 and res.counters["ekf_rejected_nan"] == 0


def test_default_noise_positions_within_3_sigma_and_P_stays_spd():
    ekf = CheckedEKF(EKFSettings(dt=DT), PARAMS, chapter4_x0())
    res = pd_run(20.0, ekf, NoiseModel(), seed=1)
    frac = fraction_within_3sigma(res, POSITIONS)
    assert all(f >= 0.95 for f in frac.values()), frac
    assert ekf.min_eig > 0.0 and ekf.max_asym == 0.0
    assert np.all(res.P_diag > 0)
    # the estimate is useful: below the GPS noise on every axis
    rms = np.sqrt(np.mean((res.x_hat - res.x)[:, list(POSITIONS)] ** 2, axis=0))
    assert np.all(rms < NoiseModel().measurement_sigmas[:3]), rms
    # documented property of (4.79) with a 0.5 deg AHRS: over-confident on roll/pitch
    assert fraction_within_3sigma(res, (State.PHI, State.THETA))["phi"] < 0.5


def test_filter_matched_to_the_noise_is_consistent_on_all_states():
    noise = NoiseModel()
    ekf = CheckedEKF(EKFSettings.matched_to(noise, DT), PARAMS, chapter4_x0())
    res = pd_run(20.0, ekf, noise, seed=2)
    frac = fraction_within_3sigma(res, tuple(State))
    assert min(frac.values()) >= 0.95, frac
    assert ekf.min_eig > 0.0


def test_nan_and_spikes_in_the_closed_loop_are_counted():
    class FaultyNoise(NoiseModel):
        """Every 10th measurement lost (NaN), every 25th has a +100 m x spike."""

        def measure(self, x, rng):
            z = super().measure(x, rng)
            self.k = getattr(self, "k", -1) + 1
            if self.k % 10 == 0:
                z[:] = np.nan
            elif self.k % 25 == 0:
                z[0] += 100.0
            return z

    noise = FaultyNoise()
    ekf = EKF(EKFSettings(dt=DT), PARAMS, chapter4_x0())
    res = pd_run(2.0, ekf, noise, seed=3)
    n = len(res.t)  # 201 measurements, k = 0..200
    n_nan = len(range(0, n, 10))
    n_spike = sum(1 for k in range(n) if k % 25 == 0 and k % 10 != 0)
    assert res.counters["ekf_rejected_nan"] == n_nan
    assert res.counters["ekf_rejected_gate"] == n_spike
    assert res.counters["ekf_updates"] == n - n_nan - n_spike
    assert np.max(np.abs((res.x_hat - res.x)[:, State.X])) < 0.1


# --- noise model ----------------------------------------------------------------------------------------

def test_noise_model_validation_and_noiseless():
    with pytest.raises(ValueError, match="gps_sigma_xy"):
        NoiseModel(gps_sigma_xy=-0.1)
    with pytest.raises(ValueError, match="ang_accel_sigma"):
        NoiseModel(ang_accel_sigma=np.inf)
    with pytest.raises(ValueError, match="rng"):
        NoiseModel().measure(np.zeros(N_STATES), rng=np.random)
    with pytest.raises(ValueError, match="x"):
        NoiseModel().measure(np.zeros(5), np.random.default_rng(0))
    x = chapter4_x0()
    x[State.PSI] = 0.4
    quiet = NoiseModel.noiseless()
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(quiet.measure(x, rng), h_mes(x))
    np.testing.assert_array_equal(quiet.disturb(x, DT, rng), x)


def test_noise_statistics_and_reproducibility():
    noise = NoiseModel()
    x = chapter4_x0()
    rng = np.random.default_rng(11)
    z = np.array([noise.measure(x, rng) for _ in range(20000)]) - h_mes(x)
    np.testing.assert_allclose(z.std(axis=0), noise.measurement_sigmas, rtol=0.03)
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=4 * noise.measurement_sigmas.max() / np.sqrt(20000))
    dx = np.array([noise.disturb(x, 0.04, rng) for _ in range(20000)]) - x
    np.testing.assert_allclose(dx[:, State.XDOT].std(), noise.accel_sigma * np.sqrt(0.04), rtol=0.03)
    np.testing.assert_allclose(dx[:, State.Q].std(), noise.ang_accel_sigma * np.sqrt(0.04), rtol=0.03)
    assert np.all(dx[:, [State.X, State.PHI, State.PSI]] == 0.0)
    np.testing.assert_allclose(noise.process_covariance(0.04)[State.XDOT], noise.accel_sigma ** 2 * 0.04)
    a = NoiseModel().measure(x, np.random.default_rng(5))
    b = NoiseModel().measure(x, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)


def test_measured_yaw_is_wrapped():
    x = np.zeros(N_STATES)
    x[State.PSI] = 3 * np.pi / 2
    z = NoiseModel.noiseless().measure(x, np.random.default_rng(0))
    assert z[Z_PSI] == pytest.approx(-np.pi / 2)
    assert MEASURED_STATES[Z_PSI] == State.PSI
