"""The quadrotor model of thesis chapter 3: ONE definition of eq. (3.30), numeric and symbolic.

State order is eq. (3.24), ``X = [x y z xdot ydot zdot phi theta psi p q r]``; inputs are eq. (3.25),
``U = [T M_phi M_theta M_psi]``.  Use the named indices :class:`State` and :class:`Input` instead of bare
numbers.

The right-hand side is written once, in :func:`_rhs_components`, over abstract ``sin``/``cos``/``tan``.
:func:`dynamics` evaluates it with NumPy (also on batches ``(..., 12)``, which the GA uses to simulate a
whole population at once) or with CasADi symbols (``SX``/``MX``), which the NMPC and the EKF use for their
prediction models and automatic-differentiation Jacobians.  The plant, the NMPC and the EKF therefore
share the same equations by construction.
"""
from __future__ import annotations

import threading
from enum import IntEnum
from functools import lru_cache
from typing import Callable

import casadi as ca
import numpy as np

from quadlib.core.casadi_buffer import BufferedCall
from quadlib.core.validate import finite_array, positive, positive_int
from quadlib.vehicle.params import QuadParams


class State(IntEnum):
    """Indices of the state vector, eq. (3.24)."""

    X = 0
    Y = 1
    Z = 2
    XDOT = 3
    YDOT = 4
    ZDOT = 5
    PHI = 6
    THETA = 7
    PSI = 8
    P = 9
    Q = 10
    R = 11


class Input(IntEnum):
    """Indices of the input vector, eq. (3.25)."""

    T = 0
    M_PHI = 1
    M_THETA = 2
    M_PSI = 3


N_STATES = len(State)
N_INPUTS = len(Input)
STATE_NAMES = ("x", "y", "z", "xdot", "ydot", "zdot", "phi", "theta", "psi", "p", "q", "r")
STATE_UNITS = ("m", "m", "m", "m/s", "m/s", "m/s", "rad", "rad", "rad", "rad/s", "rad/s", "rad/s")
INPUT_NAMES = ("T", "M_phi", "M_theta", "M_psi")
INPUT_UNITS = ("N", "N m", "N m", "N m")
#: Measured states of eq. (3.29): GPS position and AHRS attitude.
MEASURED_STATES = (State.X, State.Y, State.Z, State.PHI, State.THETA, State.PSI)
#: Output states of eq. (3.27).
OUTPUT_STATES = (State.X, State.Y, State.Z, State.PSI)
#: |theta| beyond which the Euler-angle kinematics (3.20) are considered singular [rad].
THETA_SINGULAR = np.pi / 2 - 1e-3


class SingularityError(RuntimeError):
    """Raised when the pitch angle reaches the Euler-angle singularity theta = +-pi/2 of (3.20)."""


def check_not_singular(theta, where: str) -> None:
    """Raise :class:`SingularityError` if any pitch angle ``theta`` [rad] is at the singularity of (3.20)."""
    magnitude = np.abs(np.asarray(theta, dtype=float))
    if np.any(magnitude >= THETA_SINGULAR):  # NaN is left to the finiteness checks
        worst = float(np.nanmax(magnitude))
        raise SingularityError(
            f"{where}: pitch angle at the Euler-angle singularity |theta| >= pi/2 (|theta| = {worst:.4f} rad); "
            f"eq. (3.20) is undefined there")


def _rhs_components(x, u, p: QuadParams, sin, cos, tan, external_accel=None) -> list:
    """Right-hand side F(X, U) of eq. (3.30), one entry per state, for any array/symbol library.

    ``external_accel`` : optional external acceleration ``[a_x, a_y, a_z]`` [m/s^2] in the earth frame added to
    (3.10) -- a disturbance force F / m such as wind (:mod:`quadlib.simulation.disturbance`); ``None`` (the
    thesis's model, used by every controller and filter) adds nothing.
    """
    phi, theta, psi = x[State.PHI], x[State.THETA], x[State.PSI]
    pr, qr, rr = x[State.P], x[State.Q], x[State.R]  # body rates p, q, r
    thrust = u[Input.T]
    s_phi, c_phi = sin(phi), cos(phi)
    s_th, c_th = sin(theta), cos(theta)
    s_psi, c_psi = sin(psi), cos(psi)
    acceleration = [
        (s_psi * s_phi + c_psi * c_phi * s_th) * thrust / p.m,      # (3.10) x-acceleration
        (c_phi * s_psi * s_th - c_psi * s_phi) * thrust / p.m,      # (3.10) y-acceleration
        c_th * c_phi * thrust / p.m - p.g,                          # (3.10) z-acceleration
    ]
    if external_accel is not None:                                  # + F_ext / m (plant disturbance)
        acceleration = [a + external_accel[i] for i, a in enumerate(acceleration)]
    return [
        x[State.XDOT],                                              # (3.30) x1' = x4
        x[State.YDOT],                                              #        x2' = x5
        x[State.ZDOT],                                              #        x3' = x6
        *acceleration,                                              # (3.10)
        pr + s_phi * tan(theta) * qr + c_phi * tan(theta) * rr,     # (3.19)-(3.20) phi'
        c_phi * qr - s_phi * rr,                                    #               theta'
        s_phi / c_th * qr + c_phi / c_th * rr,                      #               psi'
        u[Input.M_PHI] / p.Ix - qr * rr / p.Ix * (p.Iz - p.Iy),     # (3.16) p'
        u[Input.M_THETA] / p.Iy - pr * rr / p.Iy * (p.Ix - p.Iz),   #        q'
        u[Input.M_PSI] / p.Iz - pr * qr / p.Iz * (p.Iy - p.Ix),     #        r'
    ]


def _is_casadi(obj) -> bool:
    return isinstance(obj, (ca.SX, ca.MX, ca.DM))


def dynamics_unchecked(x: np.ndarray, u: np.ndarray, params: QuadParams) -> np.ndarray:
    """F(X, U) of (3.30) for NumPy arrays of shape ``(..., 12)`` and ``(..., 4)``, without validation.

    The simulation loops call this; user code should call :func:`dynamics`.
    """
    xs = np.moveaxis(x, -1, 0)
    us = np.moveaxis(u, -1, 0)
    return np.stack(_rhs_components(xs, us, params, np.sin, np.cos, np.tan), axis=-1)


def dynamics(x, u, params: QuadParams = QuadParams()):
    """State derivative F(X, U) of eq. (3.30).

    Parameters
    ----------
    x : state, shape ``(12,)`` or a batch ``(..., 12)``, order of (3.24); or a CasADi ``SX``/``MX`` column
    u : input ``[T, M_phi, M_theta, M_psi]`` in [N, N m, N m, N m], shape ``(4,)`` or ``(..., 4)``
    params : :class:`QuadParams`

    Returns
    -------
    NumPy array of the same leading shape as ``x`` with last dimension 12 (for NumPy input), or a 12-by-1
    CasADi expression (for symbolic input).
    """
    if _is_casadi(x) or _is_casadi(u):
        if x.shape != (N_STATES, 1) or u.shape != (N_INPUTS, 1):
            raise ValueError(f"symbolic x must be 12x1 and u 4x1, got {x.shape} and {u.shape}")
        return ca.vertcat(*_rhs_components(x, u, params, ca.sin, ca.cos, ca.tan))
    x_arr = finite_array("x", x)
    u_arr = finite_array("u", u)
    if x_arr.shape[-1:] != (N_STATES,):
        raise ValueError(f"x must have last dimension 12 (state of eq. 3.24), got shape {x_arr.shape}")
    if u_arr.shape[-1:] != (N_INPUTS,):
        raise ValueError(f"u must have last dimension 4 (input of eq. 3.25), got shape {u_arr.shape}")
    check_not_singular(x_arr[..., State.THETA], "dynamics")
    return dynamics_unchecked(x_arr, u_arr, params)


@lru_cache(maxsize=32)
def casadi_dynamics(params: QuadParams = QuadParams()) -> ca.Function:
    """CasADi function ``F(x[12], u[4]) -> xdot[12]`` of (3.30), built once per parameter set (SX)."""
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    return ca.Function("F", [x, u], [dynamics(x, u, params)], ["x", "u"], ["xdot"])


# --- fixed-step discretisations (generic: NumPy arrays or CasADi expressions) -------------------------

def euler_step(f: Callable, x, u, dt: float):
    """Explicit Euler step of eq. (4.47): X(k+1) = X(k) + T F(X(k), U(k))."""
    return x + dt * f(x, u)


def rk4_step(f: Callable, x, u, dt: float):
    """Classical fourth-order Runge-Kutta step with the input held constant (zero-order hold)."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


_STEPPERS = {"euler": euler_step, "rk4": rk4_step}


@lru_cache(maxsize=64)
def discrete_dynamics(params: QuadParams = QuadParams(), dt: float = 0.05, method: str = "euler",
                      substeps: int = 1) -> ca.Function:
    """CasADi function ``f(x, u) -> x_next`` of the model discretised over ``dt`` seconds.

    ``method='euler'`` with ``substeps=1`` is the thesis's prediction model (4.47)/(4.65).
    """
    positive("dt", dt)
    positive_int("substeps", substeps)
    if method not in _STEPPERS:
        raise ValueError(f"method must be one of {sorted(_STEPPERS)}, got {method!r}")
    F = casadi_dynamics(params)
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    h = dt / substeps
    xn = x
    for _ in range(substeps):
        xn = _STEPPERS[method](F, xn, u, h)
    return ca.Function("f_d", [x, u], [xn], ["x", "u"], ["x_next"])


#: Largest plant integration step [s]; a control period is split into ceil(dt / PLANT_MAX_STEP) RK4 steps.
PLANT_MAX_STEP = 0.01
#: Plant integrators: ``'rk4'`` (ours: RK4 sub-steps of at most PLANT_MAX_STEP) or ``'euler'`` (the thesis's
#: simulation, (4.49): the real state X(k) = f(X(k-1), U(k-1)) is one explicit Euler step (4.47) per period).
PLANT_INTEGRATORS = ("rk4", "euler")


def plant_substeps(dt: float, integrator: str = "rk4") -> int:
    """Number of sub-steps the plant takes in one control period ``dt`` [s] (1 for the Euler plant (4.49))."""
    dt = positive("dt", dt)
    _check_integrator(integrator)
    if integrator == "euler":
        return 1
    return max(1, int(np.ceil(dt / PLANT_MAX_STEP - 1e-9)))


def _check_integrator(integrator: str) -> None:
    if integrator not in PLANT_INTEGRATORS:
        raise ValueError(f"integrator must be one of {PLANT_INTEGRATORS}, got {integrator!r}")


@lru_cache(maxsize=64)
def disturbed_discrete_dynamics(params: QuadParams, dt: float, substeps: int, integrator: str = "rk4") -> ca.Function:
    """CasADi function ``f(x, u, a) -> x_next``: ``integrator`` sub-steps over ``dt`` [s] of (3.30) with the
    external acceleration ``a`` [m/s^2] (3,) added to (3.10), both ``u`` and ``a`` held over the period (the
    disturbed plant)."""
    positive("dt", dt)
    positive_int("substeps", substeps)
    _check_integrator(integrator)
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    a = ca.SX.sym("a", 3)

    def f(xs, us):
        return ca.vertcat(*_rhs_components(xs, us, params, ca.sin, ca.cos, ca.tan, external_accel=a))
    xn = x
    for _ in range(substeps):
        xn = _STEPPERS[integrator](f, xn, u, dt / substeps)
    return ca.Function("f_dist", [x, u, a], [xn], ["x", "u", "a"], ["x_next"])


_PLANT_CALLS = threading.local()          # per thread: the buffers of a call are written, then read


def _plant_call(params: QuadParams, dt: float, substeps: int, integrator: str, n: int, disturbed: bool) -> tuple:
    """The plant of ``n`` vehicles over one period as one mapped call on fixed buffers (this thread's):
    (call, [X (n, 12), U (n, 4)(, A (n, 3))], X_next (n, 12)).  The functions are :func:`discrete_dynamics` /
    :func:`disturbed_discrete_dynamics` (one definition of (3.30)), evaluated column by column."""
    calls = _PLANT_CALLS.__dict__.setdefault("calls", {})
    key = (params, dt, substeps, integrator, n, disturbed)
    if key not in calls:
        if disturbed:
            fn, widths = disturbed_discrete_dynamics(params, dt, substeps, integrator), (N_STATES, N_INPUTS, 3)
        else:
            fn, widths = discrete_dynamics(params, dt, integrator, substeps), (N_STATES, N_INPUTS)
        inputs, out = [np.zeros((n, w)) for w in widths], np.zeros((n, N_STATES))
        calls[key] = (BufferedCall(fn.map(n), inputs, [out]), inputs, out)
    return calls[key]


def plant_step(x: np.ndarray, u: np.ndarray, dt: float, params: QuadParams, substeps: int | None = None,
               integrator: str = "rk4", external_accel: np.ndarray | None = None) -> np.ndarray:
    """Integrate the plant over one control period ``dt`` [s] (zero-order-hold input).

    ``integrator='rk4'`` (default): RK4 sub-steps, ``substeps`` defaulting to :func:`plant_substeps`.
    ``integrator='euler'``: explicit Euler, X(k+1) = X(k) + T F(X(k), U(k)) of (4.47), as the thesis's
    simulation (4.49) (one step per period unless ``substeps`` says otherwise).  Works on one state ``(12,)``
    or a batch ``(B, 12)`` (the CasADi function built from (3.30) is evaluated column-wise).
    ``external_accel`` : optional external acceleration [m/s^2], ``(3,)`` or ``(B, 3)``, held over the period
    (a disturbance force / plant mass); ``None`` is the undisturbed model.  Raises :class:`SingularityError`
    if the pitch angle reaches the Euler singularity and ``FloatingPointError`` on a non-finite state.
    """
    _check_integrator(integrator)
    n_sub = substeps or plant_substeps(dt, integrator)
    shape = np.shape(x)
    args = [np.asarray(x, float).reshape(-1, N_STATES), np.asarray(u, float).reshape(-1, N_INPUTS)]
    if external_accel is not None:
        accel = np.asarray(external_accel, float)
        if accel.shape != shape[:-1] + (3,):
            raise ValueError(f"external_accel must have shape {shape[:-1] + (3,)} (one [a_x a_y a_z] in "
                             f"m/s^2 per state), got {accel.shape}")
        args.append(accel.reshape(-1, 3))
    call, inputs, out = _plant_call(params, float(dt), n_sub, integrator, args[0].shape[0], external_accel is not None)
    for buf, a in zip(inputs, args):
        buf[:] = a
    call()
    x_next = out.copy().reshape(shape)
    check_not_singular(x_next[..., State.THETA], "plant_step")
    if not np.all(np.isfinite(x_next)):
        raise FloatingPointError("plant state became non-finite")
    return x_next


# --- kinematics helpers -------------------------------------------------------------------------------

def rotation_matrix(phi: float, theta: float, psi: float) -> np.ndarray:
    """Body-to-earth rotation R = Rz(psi) Ry(theta) Rx(phi), eqs. (3.1)-(3.5)."""
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    return np.array([
        [cp * ct, cp * st * sf - cf * sp, sp * sf + cp * cf * st],
        [ct * sp, cp * cf + sp * st * sf, cf * sp * st - cp * sf],
        [-st, ct * sf, ct * cf],
    ])


def euler_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """E of eq. (3.18): body rates [p q r] = E [phi' theta' psi']."""
    return np.array([
        [1.0, 0.0, -np.sin(theta)],
        [0.0, np.cos(phi), np.sin(phi) * np.cos(theta)],
        [0.0, -np.sin(phi), np.cos(phi) * np.cos(theta)],
    ])


def euler_rate_matrix_inverse(phi: float, theta: float) -> np.ndarray:
    """E^-1 of eq. (3.20): Euler-angle rates from body rates (theta != +-pi/2)."""
    check_not_singular(theta, "euler_rate_matrix_inverse")
    return np.array([
        [1.0, np.sin(phi) * np.tan(theta), np.cos(phi) * np.tan(theta)],
        [0.0, np.cos(phi), -np.sin(phi)],
        [0.0, np.sin(phi) / np.cos(theta), np.cos(phi) / np.cos(theta)],
    ])


def wrap_to_pi(a):
    """Wrap angle(s) ``a`` [rad] to (-pi, pi] (values already inside are returned unchanged, bit for bit).

    Accepts NumPy values or a CasADi SX/MX expression (the compiled EKF update): the same rule, with NumPy's
    ``mod`` written as C's ``fmod`` plus the divisor when negative, so both give the same numbers (tested)."""
    if _is_casadi(a):
        rest = ca.fmod(np.pi - a, 2.0 * np.pi)
        rest = ca.if_else(rest < 0, rest + 2.0 * np.pi, rest)
        return ca.if_else(ca.logic_and(a > -np.pi, a <= np.pi), a, np.pi - rest)
    a = np.asarray(a, dtype=float)
    if a.ndim == 0 and -np.pi < a <= np.pi:               # one angle, already inside: the usual case
        return a
    return np.where((a > -np.pi) & (a <= np.pi), a, np.pi - np.mod(np.pi - a, 2.0 * np.pi))


def euler_rates(x: np.ndarray) -> np.ndarray:
    """Euler-angle rates [phi', theta', psi'] of state(s) ``x`` (..., 12), eq. (3.19), taken from (3.30)."""
    phi, theta = x[..., State.PHI], x[..., State.THETA]
    check_not_singular(theta, "euler_rates")
    p, q, r = x[..., State.P], x[..., State.Q], x[..., State.R]
    sf, cf, tt, ct = np.sin(phi), np.cos(phi), np.tan(theta), np.cos(theta)
    return np.stack([p + sf * tt * q + cf * tt * r, cf * q - sf * r, _yaw_rate(sf, cf, ct, q, r)], axis=-1)


def euler_yaw_rate(x: np.ndarray) -> np.ndarray:
    """The yaw rate psi' [rad/s] of state(s) ``x`` (..., 12): the last row of :func:`euler_rates` (3.19), alone."""
    phi, theta = x[..., State.PHI], x[..., State.THETA]
    check_not_singular(theta, "euler_yaw_rate")
    return _yaw_rate(np.sin(phi), np.cos(phi), np.cos(theta), x[..., State.Q], x[..., State.R])


def _yaw_rate(sf, cf, ct, q, r):
    """psi' = sin(phi)/cos(theta) q + cos(phi)/cos(theta) r, the third row of (3.19)."""
    return sf / ct * q + cf / ct * r


# --- rotor mixer (3.21)/(3.22) --------------------------------------------------------------------------

def mixer_matrix(params: QuadParams = QuadParams()) -> np.ndarray:
    """Matrix of eq. (3.21) mapping squared rotor speeds Omega_i^2 [rad^2/s^2] to [T M_phi M_theta M_psi]."""
    kT, kt, l = params.k_thrust, params.k_torque, params.arm_length
    return np.array([
        [kT, kT, kT, kT],
        [0.0, -kT * l, 0.0, kT * l],
        [-kT * l, 0.0, kT * l, 0.0],
        [kt, -kt, kt, -kt],
    ])


def inverse_mixer_matrix(params: QuadParams = QuadParams()) -> np.ndarray:
    """Closed form of eq. (3.22), the inverse of (3.21).

    The thesis prints the yaw column as +-1/(4 k_T); the exact inverse of (3.21) has +-1/(4 k_tau)
    there (the yaw moment is produced by the drag coefficient k_tau).  We implement the exact inverse.
    """
    kT, kt, l = params.k_thrust, params.k_torque, params.arm_length
    return np.array([
        [1 / (4 * kT), 0.0, -1 / (2 * kT * l), 1 / (4 * kt)],
        [1 / (4 * kT), -1 / (2 * kT * l), 0.0, -1 / (4 * kt)],
        [1 / (4 * kT), 0.0, 1 / (2 * kT * l), 1 / (4 * kt)],
        [1 / (4 * kT), 1 / (2 * kT * l), 0.0, -1 / (4 * kt)],
    ])


def rotor_speeds_squared(u, params: QuadParams = QuadParams()) -> np.ndarray:
    """Squared rotor speeds Omega_i^2 [rad^2/s^2] for inputs ``u`` (4,), eq. (3.22)."""
    return inverse_mixer_matrix(params) @ finite_array("u", u, (N_INPUTS,))


def inputs_from_rotor_speeds(omega_sq, params: QuadParams = QuadParams()) -> np.ndarray:
    """Inputs [T M_phi M_theta M_psi] from squared rotor speeds (4,), eq. (3.21)."""
    return mixer_matrix(params) @ finite_array("omega_sq", omega_sq, (4,))


# --- outputs and measurements ---------------------------------------------------------------------------

def h_out(x):
    """Output Y = h(X) = [x y z psi] of eq. (3.27)."""
    return x[..., list(OUTPUT_STATES)]


def h_mes(x):
    """Measurement model Z = h_mes(X) = [x y z phi theta psi] of eq. (3.29).

    Accepts NumPy arrays ``(..., 12)`` or a CasADi 12x1 column.
    """
    if _is_casadi(x):
        return ca.vertcat(*[x[i] for i in MEASURED_STATES])
    return np.asarray(x)[..., list(MEASURED_STATES)]


def measurement_matrix() -> np.ndarray:
    """H of eq. (4.78): the (constant) Jacobian of h_mes, shape (6, 12)."""
    H = np.zeros((len(MEASURED_STATES), N_STATES))
    for row, col in enumerate(MEASURED_STATES):
        H[row, col] = 1.0
    return H


def hover_state(position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """Hover equilibrium state at ``position`` [m] with heading ``yaw`` [rad]."""
    x = np.zeros(N_STATES)
    x[[State.X, State.Y, State.Z]] = finite_array("position", position, (3,))
    x[State.PSI] = yaw
    return x


def hover_input(params: QuadParams = QuadParams()) -> np.ndarray:
    """Input holding hover: T = m g, zero moments."""
    return np.array([params.hover_thrust, 0.0, 0.0, 0.0])


def linearize(x, u, params: QuadParams = QuadParams()) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time Jacobians A = dF/dX and B = dF/dU of (3.30) at (x, u), by CasADi AD."""
    xs = ca.SX.sym("x", N_STATES)
    us = ca.SX.sym("u", N_INPUTS)
    F = casadi_dynamics(params)(xs, us)
    jac = ca.Function("jac_F", [xs, us], [ca.jacobian(F, xs), ca.jacobian(F, us)])
    x = finite_array("x", x, (N_STATES,))
    check_not_singular(x[State.THETA], "linearize")
    A, B = jac(x, finite_array("u", u, (N_INPUTS,)))
    return np.asarray(A), np.asarray(B)
