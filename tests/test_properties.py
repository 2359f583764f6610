"""Property-based tests (hypothesis) of the model, the PD controller, the EKF, the formation kinematics and the
actuator faults."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlib.vehicle.model import (
    State,
    dynamics,
    hover_input,
    hover_state,
    inputs_from_rotor_speeds,
    rotor_speeds_squared,
)
from quadlib.vehicle.params import InputLimits, QuadParams

angle = st.floats(-np.pi, np.pi, allow_nan=False)
small = st.floats(-1.0, 1.0, allow_nan=False)
PARAMS = QuadParams()


def rotate_about_z(x: np.ndarray, alpha: float) -> np.ndarray:
    """Rotate position and velocity by alpha about the earth z axis and add alpha to the heading."""
    c, s = np.cos(alpha), np.sin(alpha)
    out = x.copy()
    for i, j in ((State.X, State.Y), (State.XDOT, State.YDOT)):
        out[i], out[j] = c * x[i] - s * x[j], s * x[i] + c * x[j]
    out[State.PSI] = x[State.PSI] + alpha
    return out


@given(yaw=angle, px=small, py=small, pz=small)
def test_hover_is_an_equilibrium_for_any_yaw(yaw, px, py, pz):
    assert np.allclose(dynamics(hover_state((px, py, pz), yaw), hover_input(PARAMS), PARAMS), 0.0, atol=1e-13)


@settings(max_examples=200)
@given(state=st.lists(small, min_size=12, max_size=12), thrust=st.floats(0, 2.1), moments=st.lists(small, min_size=3, max_size=3),
       alpha=angle)
def test_dynamics_invariant_to_a_yaw_rotation(state, thrust, moments, alpha):
    """F(R_alpha x, u) = R_alpha F(x, u): the model has no preferred horizontal direction."""
    x = np.array(state)
    x[State.THETA] = np.clip(x[State.THETA], -1.2, 1.2)
    u = np.array([thrust, *moments])
    lhs = dynamics(rotate_about_z(x, alpha), u, PARAMS)
    f = dynamics(x, u, PARAMS)
    rhs = f.copy()
    c, s = np.cos(alpha), np.sin(alpha)
    for i, j in ((State.X, State.Y), (State.XDOT, State.YDOT)):
        rhs[i], rhs[j] = c * f[i] - s * f[j], s * f[i] + c * f[j]
    assert np.allclose(lhs, rhs, atol=1e-10)


@given(t=st.floats(0.0, 2.1), m=st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3))
def test_mixer_round_trips(t, m):
    u = np.array([t, *m])
    assert np.allclose(inputs_from_rotor_speeds(rotor_speeds_squared(u, PARAMS), PARAMS), u, atol=1e-10)


@settings(max_examples=100, deadline=None)
@given(state=st.lists(st.floats(-5, 5), min_size=12, max_size=12), t=st.floats(0, 60))
def test_pd_output_always_within_saturations(state, t):
    from quadlib.control.pd import CascadePD, PDGains
    from quadlib.vehicle.reference import chapter4_reference
    x = np.array(state)
    x[State.PHI] = np.clip(x[State.PHI], -1.2, 1.2)
    x[State.THETA] = np.clip(x[State.THETA], -1.2, 1.2)
    lim = InputLimits()
    u = CascadePD(PDGains.thesis_table_4_3(), chapter4_reference(), 0.01, PARAMS, lim)(t, x)
    assert np.all(u >= lim.u_min) and np.all(u <= lim.u_max) and np.all(np.isfinite(u))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), steps=st.integers(5, 40))
def test_ekf_covariance_stays_symmetric_positive_definite(seed, steps):
    """Random admissible inputs and noisy measurements: P stays symmetric positive definite (Joseph form)."""
    from quadlib.estimation.ekf import EKF, EKFSettings
    from quadlib.estimation.noise import NoiseModel
    from quadlib.vehicle.model import plant_step
    rng = np.random.default_rng(seed)
    lim, noise = InputLimits(), NoiseModel()
    x = hover_state()
    ekf = EKF(EKFSettings.thesis_4_79(0.01), PARAMS, x0=x)
    for _ in range(steps):
        u = hover_input(PARAMS) + rng.normal(0, [0.05, 0.01, 0.01, 0.01])
        u = np.clip(u, lim.u_min, lim.u_max)
        x = plant_step(x, u, 0.01, PARAMS)
        ekf.predict(u)
        ekf.update(noise.measure(x, rng))
        assert np.array_equal(ekf.P, ekf.P.T)
        assert np.linalg.eigvalsh(ekf.P).min() > 0


@settings(max_examples=100, deadline=None)
@given(e=st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3), vl=st.lists(st.floats(-1, 1), min_size=2, max_size=2),
       psidot=st.floats(-0.5, 0.5))
def test_lyapunov_controller_makes_vdot_negative(e, vl, psidot):
    """With v = v_ref of (5.25), de/dt = A + B v_ref = -K e, so dV/dt = -e^T K e < 0 (5.29)."""
    from quadlib.formation.geometry import error_model, formation_velocity
    e = np.array(e)
    offset = np.array([-2.0, -2.0])
    K = np.array([1.0, 1.0, 1.0])
    v = formation_velocity(e, offset, np.array(vl), psidot, K, 0.0)
    A, B = error_model(e, offset, np.array(vl), psidot, 0.0)
    edot = A + B @ v
    assert np.allclose(edot, -K * e, atol=1e-9)
    if np.linalg.norm(e) > 1e-6:  # (below that e^T K e underflows)
        assert e @ edot < 0


@settings(max_examples=100, deadline=None)
@given(pl=st.lists(st.floats(-5, 5), min_size=2, max_size=2), pf=st.lists(st.floats(-5, 5), min_size=2, max_size=2),
       vl=st.lists(st.floats(-2, 2), min_size=2, max_size=2), vf=st.lists(st.floats(-2, 2), min_size=2, max_size=2),
       yaw=st.lists(st.floats(-1.5, 1.5), min_size=2, max_size=2), rates=st.lists(st.floats(-1, 1), min_size=2, max_size=2),
       lam=st.lists(st.floats(-3, 3), min_size=2, max_size=2))
def test_formation_error_model_matches_finite_difference(pl, pf, vl, vf, yaw, rates, lam):
    """(5.22)-(5.24): de/dt = A(e) + B(e) v_i equals a central difference of e from (5.6)-(5.7), (5.14)-(5.16)."""
    from quadlib.formation.geometry import error_model, formation_error, leader_motion

    def state(p, v, psi, r, t):
        x = np.zeros(12)
        x[State.X], x[State.Y] = p[0] + v[0] * t, p[1] + v[1] * t
        x[State.XDOT], x[State.YDOT] = v
        x[State.PSI], x[State.R] = psi + r * t, r
        return x

    lam_d, h = np.array(lam), 1e-6
    e_of = lambda t: formation_error(state(pl, vl, yaw[0], rates[0], t), state(pf, vf, yaw[1], rates[1], t), lam_d, 0.0)
    fd = (e_of(h) - e_of(-h)) / (2 * h)
    xl, xf = state(pl, vl, yaw[0], rates[0], 0.0), state(pf, vf, yaw[1], rates[1], 0.0)
    vlx, vly, psidot_l = leader_motion(xl)
    vfx, vfy, psidot_f = leader_motion(xf)
    A, B = error_model(e_of(0.0), lam_d, np.array([vlx, vly]), psidot_l, 0.0)
    assert np.allclose(A + B @ np.array([vfx, vfy, psidot_f]), fd, atol=1e-5)


@settings(max_examples=150, deadline=None)
@given(e=st.lists(st.floats(-1.5, 1.5), min_size=4, max_size=4), offset=st.lists(st.floats(-4, 4), min_size=3, max_size=3),
       rate=st.lists(st.floats(-2, 2), min_size=3, max_size=3), vl=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
       psidot=st.floats(-0.5, 0.5), yaw=st.floats(-1.5, 1.5), K=st.lists(st.floats(0.1, 3), min_size=4, max_size=4))
def test_lyapunov_controller_makes_vdot_negative_in_3d(e, offset, rate, vl, psidot, yaw, K):
    """3D offsets with the vertical channel and a time-varying offset (its rate fed forward): with v = v_ref of
    (5.25), de/dt = A + B v_ref = -K e, so dV/dt = -e^T K e < 0 (5.29) still holds (our extension)."""
    from quadlib.formation.geometry import error_model, formation_velocity
    e, K = np.array(e), np.array(K)
    v = formation_velocity(e, np.array(offset), np.array(vl), psidot, K, yaw, np.array(rate))
    A, B = error_model(e, np.array(offset), np.array(vl), psidot, yaw, np.array(rate))
    edot = A + B @ v
    assert np.allclose(edot, -K * e, atol=1e-9)
    if np.linalg.norm(e) > 1e-6:  # (below that e^T K e underflows)
        assert e @ edot < 0


_LIM = InputLimits()
_input_index = st.integers(0, 3)


@settings(max_examples=150, deadline=None)
@given(u=st.tuples(st.floats(0.0, 2.1), *[st.floats(-2.0, 2.0)] * 3),
       stuck=st.lists(st.tuples(_input_index, st.one_of(st.none(), st.floats(0.0, 1.0)), st.floats(0.0, 0.3)),
                      max_size=3),
       losses=st.lists(st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 0.3)), max_size=3),
       k=st.integers(0, 40))
def test_actuator_faults_within_the_limits_keep_the_plant_input_within_them(u, stuck, losses, k):
    """Any accepted schedule of stuck actuators (values drawn inside InputLimits) and thrust losses gives the
    plant an input inside the limits, and never modifies the controller's command."""
    from quadlib.simulation.faults import FaultSchedule, StuckActuator, ThrustLoss
    faults = []
    for idx, where, start in stuck:                    # where: None = latch the command, else a point of the range
        lo, hi = _LIM.u_min[idx], _LIM.u_max[idx]
        faults.append(StuckActuator(start, idx, value=None if where is None else lo + where * (hi - lo)))
    faults += [ThrustLoss(start, fraction=fraction) for fraction, start in losses]
    schedule = FaultSchedule(tuple(faults))
    schedule.check(0.5, 0.01, limits=_LIM)
    injector = schedule.injector(0.01, 50)
    command = np.array(u)
    applied = injector.actuate(k, command)
    assert np.array_equal(command, np.array(u))
    assert np.all(applied >= _LIM.u_min) and np.all(applied <= _LIM.u_max)
