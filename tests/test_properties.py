"""Property-based tests (hypothesis) of the model and the PD controller."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from quadlib.model import State, dynamics, hover_input, hover_state, inputs_from_rotor_speeds, rotor_speeds_squared
from quadlib.params import InputLimits, QuadParams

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
    from quadlib.pd import CascadePD, PDGains
    from quadlib.reference import chapter4_reference
    x = np.array(state)
    x[State.PHI] = np.clip(x[State.PHI], -1.2, 1.2)
    x[State.THETA] = np.clip(x[State.THETA], -1.2, 1.2)
    lim = InputLimits()
    u = CascadePD(PDGains.thesis_table_4_3(), chapter4_reference(), 0.01, PARAMS, lim)(t, x)
    assert np.all(u >= lim.u_min) and np.all(u <= lim.u_max) and np.all(np.isfinite(u))
