import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from quadlib.vehicle.model import (
    N_INPUTS,
    N_STATES,
    SingularityError,
    State,
    discrete_dynamics,
    dynamics,
    euler_rate_matrix,
    euler_rate_matrix_inverse,
    euler_rates,
    euler_yaw_rate,
    h_mes,
    hover_input,
    hover_state,
    inputs_from_rotor_speeds,
    linearize,
    measurement_matrix,
    plant_step,
    rk4_step,
    rotation_matrix,
    rotor_speeds_squared,
)
from quadlib.vehicle.params import InputLimits, QuadParams


def random_state(rng, scale=0.5):
    x = rng.normal(size=N_STATES) * scale
    x[State.THETA] = np.clip(x[State.THETA], -1.0, 1.0)
    return x


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.0, 3.1])
def test_hover_is_equilibrium(params, yaw):
    xdot = dynamics(hover_state((1.0, 2.0, -3.0), yaw), hover_input(params), params)
    assert np.allclose(xdot, 0.0, atol=1e-14)


def test_thrust_above_hover_climbs(params):
    u = hover_input(params) * np.array([1.1, 1, 1, 1])
    assert dynamics(hover_state(), u, params)[State.ZDOT] == pytest.approx(0.1 * params.g)


def test_rotation_matrix_orthonormal_and_matches_product(rng):
    for _ in range(50):
        phi, theta, psi = rng.uniform(-np.pi, np.pi, 3)
        R = rotation_matrix(phi, theta, psi)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0)
        Rz = np.array([[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]])
        Ry = np.array([[np.cos(theta), 0, np.sin(theta)], [0, 1, 0], [-np.sin(theta), 0, np.cos(theta)]])
        Rx = np.array([[1, 0, 0], [0, np.cos(phi), -np.sin(phi)], [0, np.sin(phi), np.cos(phi)]])
        assert np.allclose(R, Rz @ Ry @ Rx, atol=1e-14)  # (3.4)


def test_translational_dynamics_is_rotated_thrust(params, rng):
    """(3.10) equals (3.9): m a = [0 0 -mg] + R [0 0 T]."""
    for _ in range(20):
        x = random_state(rng)
        u = np.array([rng.uniform(0, 2.1), 0, 0, 0])
        R = rotation_matrix(x[State.PHI], x[State.THETA], x[State.PSI])
        acc = R @ np.array([0, 0, u[0]]) / params.m - np.array([0, 0, params.g])
        assert np.allclose(dynamics(x, u, params)[State.XDOT:State.ZDOT + 1], acc, atol=1e-13)


def test_euler_rate_inverse_matches_inverse_of_e(rng):
    """Closed form (3.20) is the inverse of (3.18)."""
    for _ in range(50):
        phi, theta = rng.uniform(-1.4, 1.4, 2)
        assert np.allclose(euler_rate_matrix_inverse(phi, theta), np.linalg.inv(euler_rate_matrix(phi, theta)),
                           atol=1e-10)


def test_attitude_kinematics_in_model_use_e_inverse(params, rng):
    x = random_state(rng)
    rates = euler_rate_matrix_inverse(x[State.PHI], x[State.THETA]) @ x[State.P:State.R + 1]
    assert np.allclose(dynamics(x, np.zeros(4), params)[State.PHI:State.PSI + 1], rates)
    assert np.allclose(euler_rates(x), rates)
    batch = np.stack([random_state(rng) for _ in range(7)])
    np.testing.assert_array_equal(euler_yaw_rate(batch), euler_rates(batch)[:, 2])     # the same operations


def test_mixer_round_trip(params, rng):
    for _ in range(20):
        u = rng.uniform([0, -0.1, -0.1, -0.01], [2.1, 0.1, 0.1, 0.01])
        assert np.allclose(inputs_from_rotor_speeds(rotor_speeds_squared(u, params), params), u, atol=1e-12)
    # and (3.22) is the matrix inverse of (3.21)
    from quadlib.vehicle.model import inverse_mixer_matrix, mixer_matrix
    assert np.allclose(inverse_mixer_matrix(params) @ mixer_matrix(params), np.eye(4), atol=1e-9)


def test_numpy_and_casadi_dynamics_agree(params, rng):
    xs, us = ca.SX.sym("x", 12), ca.SX.sym("u", 4)
    f = ca.Function("f", [xs, us], [dynamics(xs, us, params)])
    for _ in range(10):
        x, u = random_state(rng), rng.normal(size=4)
        assert np.allclose(np.asarray(f(x, u)).ravel(), dynamics(x, u, params), atol=1e-13)


def test_batch_dynamics_matches_rowwise(params, rng):
    X = np.array([random_state(rng) for _ in range(7)])
    U = rng.normal(size=(7, 4))
    batch = dynamics(X, U, params)
    assert batch.shape == (7, 12)
    for i in range(7):
        assert np.allclose(batch[i], dynamics(X[i], U[i], params))


def test_rk4_converges_at_fourth_order(params):
    x0 = hover_state()
    x0[State.PHI], x0[State.THETA], x0[State.P], x0[State.Q], x0[State.R] = 0.3, -0.2, 0.5, -0.4, 0.3
    u = np.array([2.0, 0.05, -0.03, 0.02])
    t_end = 1.0
    exact = solve_ivp(lambda t, x: dynamics(x, u, params), (0, t_end), x0, method="DOP853",
                      rtol=1e-13, atol=1e-13).y[:, -1]
    errors = []
    for n in (10, 20, 40):
        x = x0.copy()
        for _ in range(n):
            x = rk4_step(lambda a, b: dynamics(a, b, params), x, u, t_end / n)
        errors.append(np.abs(x - exact).max())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 3.7), (errors, orders)


def test_plant_step_is_accurate_and_batched(params):
    x0 = hover_state()
    x0[State.THETA] = 0.2
    u = np.array([2.05, 0.0, 0.01, 0.0])
    exact = solve_ivp(lambda t, x: dynamics(x, u, params), (0, 0.05), x0, rtol=1e-12, atol=1e-12).y[:, -1]
    assert np.abs(plant_step(x0, u, 0.05, params) - exact).max() < 1e-9
    batch = plant_step(np.stack([x0, x0]), np.stack([u, u]), 0.05, params)
    assert batch.shape == (2, 12) and np.allclose(batch[0], batch[1])


def test_euler_discretisation_is_eq_4_47(params, rng):
    f = discrete_dynamics(params, 0.05, "euler", 1)
    x, u = random_state(rng), rng.normal(size=4)
    assert np.allclose(np.asarray(f(x, u)).ravel(), x + 0.05 * dynamics(x, u, params))


def test_singularity_is_reported(params):
    x = hover_state()
    x[State.THETA] = np.pi / 2 - 0.002
    x[State.Q] = 5.0
    with pytest.raises(SingularityError, match="singularity"):
        plant_step(x, hover_input(params), 0.05, params)


def test_measurement_model_and_its_jacobian(rng):
    x = rng.normal(size=12)
    z = h_mes(x)
    assert np.allclose(z, x[[State.X, State.Y, State.Z, State.PHI, State.THETA, State.PSI]])
    assert np.allclose(measurement_matrix() @ x, z)


def test_linearisation_matches_finite_differences(params, rng):
    x, u = random_state(rng, 0.3), np.array([2.0, 0.1, -0.1, 0.05])
    A, B = linearize(x, u, params)
    h = 1e-6
    for j in range(N_STATES):
        dx = np.zeros(N_STATES); dx[j] = h
        fd = (dynamics(x + dx, u, params) - dynamics(x - dx, u, params)) / (2 * h)
        assert np.allclose(A[:, j], fd, atol=1e-6)
    for j in range(N_INPUTS):
        du = np.zeros(N_INPUTS); du[j] = h
        fd = (dynamics(x, u + du, params) - dynamics(x, u - du, params)) / (2 * h)
        assert np.allclose(B[:, j], fd, atol=1e-6)


@pytest.mark.parametrize("field", ["m", "Ix", "Iy", "Iz", "g"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf")])
def test_invalid_params_raise(field, value):
    with pytest.raises(ValueError, match=field):
        QuadParams(**{field: value})


def test_invalid_limits_raise():
    with pytest.raises(ValueError, match="thrust_max"):
        InputLimits(thrust_max=-1.0)
    with pytest.raises(ValueError, match="tilt_ref_max"):
        InputLimits(tilt_ref_max=2.0)


@pytest.mark.parametrize("x, u, match", [
    (np.zeros(11), np.zeros(4), "last dimension 12"),
    (np.zeros(12), np.zeros(3), "last dimension 4"),
    (np.full(12, np.nan), np.zeros(4), "x must be finite"),
    (np.zeros(12), np.array([np.inf, 0, 0, 0]), "u must be finite"),
])
def test_dynamics_rejects_bad_input(params, x, u, match):
    with pytest.raises(ValueError, match=match):
        dynamics(x, u, params)
