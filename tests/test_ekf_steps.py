"""The EKF's compiled steps (quadlib.estimation.ekf_steps): the same numbers as CasADi's virtual machine, the
textbook equations also for partial updates, the covariance check, the yaw wrap, errors naming the filter."""
import casadi as ca
import numpy as np
import pytest

from quadlib.core.jit import compile_function
from quadlib.estimation.ekf import EKF, CovarianceError, EKFBatch, EKFSettings
from quadlib.estimation.ekf_steps import BatchedStep, covariance_check, prediction_function, update_function
from quadlib.vehicle.model import MEASURED_STATES, N_STATES, State, h_mes, hover_input, wrap_to_pi
from quadlib.vehicle.params import QuadParams

PARAMS, DT = QuadParams(), 0.05


def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + 0.1 * np.eye(n))


def test_wrap_to_pi_compiled_equals_numpy_bit_for_bit():
    a = ca.SX.sym("a")
    wrap, _ = compile_function(ca.Function("wrap_test", [a], [wrap_to_pi(a)]).map(1, "serial"))
    rng = np.random.default_rng(0)
    edges = [np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, -0.0, 2 * np.pi, -2 * np.pi, 1e9, -1e9, 5 * np.pi,
             np.nextafter(np.pi, 4.0), np.nextafter(-np.pi, -4.0)]
    values = np.concatenate([rng.uniform(-60.0, 60.0, 5000), edges])
    got = np.array([float(wrap(v)) for v in values])
    np.testing.assert_array_equal(got, wrap_to_pi(values))


def test_compiled_steps_give_the_numbers_of_the_virtual_machine():
    rng = np.random.default_rng(1)
    n = 3
    predict = BatchedStep(prediction_function(PARAMS, DT), n, ("Q",))
    update = BatchedStep(update_function(), n, ("R", "gate"))
    assert predict.how in ("compiled", "cached") and update.how in ("compiled", "cached")
    for step in (predict, update):
        for buf in step.inputs.values():
            buf[...] = rng.standard_normal(buf.shape) * 0.1
    predict.inputs["P"][:] = [_spd(rng, N_STATES) for _ in range(n)]
    update.inputs["P"][:] = [_spd(rng, N_STATES) for _ in range(n)]
    update.inputs["R"][:], update.inputs["gate"][...] = np.diag(rng.uniform(0.1, 1.0, 6)), 10.0
    update.inputs["mask"][:] = [[1, 1, 1, 1, 1, 1], [0, 1, 1, 1, 0, 1], [1, 0, 0, 0, 0, 0]]
    for step, shared in ((predict, (3,)), (update, (4, 5))):
        assert step()                                      # compiled; the same map run by CasADi's VM:
        fn = prediction_function(PARAMS, DT) if step is predict else update_function()
        ref = fn.map(f"vm_{fn.name()}", "serial", n, list(shared), [])
        args = [a.reshape(-1).reshape((ref.size1_in(i), ref.size2_in(i)), order="F")
                for i, a in enumerate(step.inputs.values())]
        for i, (out, r) in enumerate(zip(step.outputs.values(), ref(*args))):
            np.testing.assert_array_equal(out.reshape(-1), np.asarray(r).ravel(order="F"), err_msg=fn.name_out(i))


def test_partial_update_equals_the_textbook_update_of_the_fused_components():
    rng = np.random.default_rng(2)
    x0 = rng.normal(0.0, 0.2, N_STATES)
    P0 = _spd(rng, N_STATES, 0.01)                       # correlated: unmeasured components update too
    ekf = EKF(EKFSettings(dt=DT, P0=P0, innovation_gate_sigma=None), PARAMS, x0)
    z = h_mes(x0) + rng.normal(0.0, 0.1, 6)
    z[[0, 4]] = np.nan
    assert ekf.update(z) == "partial"
    fused = [1, 2, 3, 5]
    H = np.eye(N_STATES)[[MEASURED_STATES[i] for i in fused]]
    R = ekf.settings.R[np.ix_(fused, fused)]
    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R)
    nu = z[fused] - H @ x0
    nu[-1] = wrap_to_pi(nu[-1])
    np.testing.assert_allclose(ekf.x, x0 + K @ nu, rtol=1e-10, atol=1e-13)
    IKH = np.eye(N_STATES) - K @ H
    np.testing.assert_allclose(ekf.P, IKH @ P0 @ IKH.T + K @ R @ K.T, rtol=1e-9, atol=1e-14)
    np.testing.assert_array_equal(np.isnan(ekf.last_innovation), [True, False, False, False, True, False])


def test_covariance_check_pivots_are_positive_exactly_for_positive_definite_matrices():
    P = ca.SX.sym("P", 4, 4)
    check = ca.Function("check", [P], list(covariance_check(P)))
    rng = np.random.default_rng(3)
    for k in range(200):
        A = rng.standard_normal((4, 4))
        M = A @ A.T + rng.uniform(-2.0, 1.0) * np.eye(4)
        sym, asym, pivots = (np.asarray(v) for v in check(M))
        assert asym.item() < 1e-12
        assert bool((pivots > 0).all()) == bool(np.linalg.eigvalsh(M).min() > 0), k
        np.testing.assert_array_equal(sym, 0.5 * (M + M.T))


def test_covariance_errors_name_the_filter_of_a_batch():
    settings = EKFSettings(dt=DT)
    filters = [EKF(settings, PARAMS, np.zeros(N_STATES)) for _ in range(3)]
    batch = EKFBatch.join(filters)
    filters[1].P = -np.eye(N_STATES)
    with pytest.raises(CovarianceError, match=r"P\[1\] is not positive definite after the prediction"):
        batch.predict(np.tile(hover_input(PARAMS), (3, 1)))
    filters[1].P = np.eye(N_STATES)
    filters[2].P[0, 1] = 1.0
    with pytest.raises(CovarianceError, match=r"P\[2\] lost symmetry after the update"):
        batch.update(np.zeros((3, 6)))
    filters[2].P[0, 1] = 0.0
    filters[0].P[3, 3] = np.nan
    with pytest.raises(CovarianceError, match=r"P\[0\] became non-finite after the update"):
        batch.update(np.zeros((3, 6)))


def test_a_failed_step_changes_no_filter():
    settings = EKFSettings(dt=DT)
    filters = [EKF(settings, PARAMS, np.full(N_STATES, 0.01 * k)) for k in range(3)]
    batch = EKFBatch.join(filters)
    x, P = batch.x.copy(), batch.P.copy()
    batch.P[2] = -np.eye(N_STATES)
    P[2] = batch.P[2]
    with pytest.raises(CovarianceError):
        batch.predict(np.tile(hover_input(PARAMS), (3, 1)))
    np.testing.assert_array_equal(batch.x, x)
    np.testing.assert_array_equal(batch.P, P)
    assert batch.counts["ekf_predictions"].tolist() == [0, 0, 0]
    assert x[:, State.X].tolist() == [0.0, 0.01, 0.02]


def test_without_a_compiler_the_steps_run_in_casadis_virtual_machine_with_the_same_numbers(monkeypatch):
    rng = np.random.default_rng(4)
    x0, u = rng.normal(0.0, 0.1, N_STATES), hover_input(PARAMS)
    z = h_mes(x0) + rng.normal(0.0, 0.1, 6)
    runs = []
    for no_jit in ("", "1"):
        monkeypatch.setenv("QUADLIB_NO_JIT", no_jit)
        ekf = EKF(EKFSettings(dt=DT), PARAMS, x0)
        hows = {step.how for step in ekf._batch._steps.values()}
        assert all(h.startswith("vm:") for h in hows) if no_jit else hows <= {"compiled", "cached"}
        ekf.update(z)
        ekf.predict(u)
        runs.append((ekf.x.copy(), ekf.P.copy()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
