"""The EKF's two steps as compiled CasADi functions, evaluated for a batch of filters in one call.

:func:`prediction_function` is (4.69)-(4.70) and :func:`update_function` is (4.71)-(4.73) (H of (4.78), the
Joseph form of the covariance update).  They are the one implementation of the filter's equations:
:class:`quadlib.estimation.ekf.EKFBatch` calls them on fixed buffers (:class:`BatchedStep`) and keeps the
statuses, counters and errors around them.  Compiled with the NMPC's kernels
(:func:`quadlib.core.jit.compile_function`; CasADi's virtual machine without a C compiler), one call
predicts (6 us) or updates (11 us) the three filters of the thesis's formation; the same steps written with
NumPy's small-matrix operations took 41 and 83 us (bookkeeping included, a step now takes 21 and 39 us).

Both steps end with the covariance check of the module docstring of :mod:`quadlib.estimation.ekf`
(:func:`covariance_check`): the relative asymmetry of the new covariance before it is symmetrised, and the
diagonal of its Cholesky factor (every entry > 0 if and only if it is positive definite).

Missing measurement components (partial updates) are a 0/1 ``mask``: the masked rows of H are dropped by
zeroing them in the gain equation, S of the masked components is replaced by the identity, so the Cholesky
factor, the gain and the update are those of the fused components alone (the masked columns of K are exactly
zero).  Matrices are passed row-major: a batch of n covariances is an (n, 12, 12) array, each matrix
transposed on entry and exit (CasADi stores column by column).
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from quadlib.core.casadi_buffer import BufferedCall
from quadlib.core.jit import compile_function, jit_environment
from quadlib.core.sx_linalg import back_substitute, cholesky_forward
from quadlib.estimation.noise import Z_PSI
from quadlib.vehicle.model import MEASURED_STATES, N_INPUTS, N_STATES, discrete_dynamics, wrap_to_pi
from quadlib.vehicle.params import QuadParams

N_MEAS = len(MEASURED_STATES)


@lru_cache(maxsize=64)
def transition_function(params: QuadParams, dt: float, method: str = "euler", substeps: int = 1) -> ca.Function:
    """CasADi function ``(x, u) -> (x_next, Phi)``: the prediction model (4.65)/(4.69) and its AD Jacobian.

    ``Phi = d x_next / d x`` is the transition matrix used in (4.70) (``I + T dF/dX`` for one Euler step).
    """
    f = discrete_dynamics(params, dt, method, substeps)
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    x_next = f(x, u)
    return ca.Function("ekf_transition", [x, u], [ca.densify(x_next), ca.densify(ca.jacobian(x_next, x))],
                       ["x", "u"], ["x_next", "Phi"])


def covariance_check(P_raw: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """``(P, asymmetry, pivots)`` of a freshly computed covariance ``P_raw``: P = (P_raw + P_raw^T) / 2, the
    relative asymmetry max |P_raw - P_raw^T| / max |P_raw| of P_raw, and the diagonal of the Cholesky factor of
    P (all > 0 if and only if P is positive definite; NaN or 0 where the factorisation breaks down)."""
    asymmetry = ca.mmax(ca.fabs(P_raw - P_raw.T)) / ca.fmax(ca.mmax(ca.fabs(P_raw)), 1e-300)
    P = 0.5 * (P_raw + P_raw.T)
    L, _ = cholesky_forward(P, ca.SX(P.shape[0], 0))
    return P, asymmetry, ca.diag(L)


@lru_cache(maxsize=64)
def prediction_function(params: QuadParams, dt: float, method: str = "euler", substeps: int = 1) -> ca.Function:
    """``(x, u, P, Q) -> (x_next, P_next, asymmetry, pivots)``: X^- = f(X^+, U) (4.69) and
    P^- = Phi P^+ Phi^T + Q_xi (4.70) with Phi = df/dX of :func:`transition_function`, then
    :func:`covariance_check`.  ``P``, ``Q`` and ``P_next`` row-major (module docstring)."""
    x, u = ca.SX.sym("x", N_STATES), ca.SX.sym("u", N_INPUTS)
    P_in, Q_in = ca.SX.sym("P", N_STATES, N_STATES), ca.SX.sym("Q", N_STATES, N_STATES)
    x_next, Phi = transition_function(params, dt, method, substeps)(x, u)
    P_next, asymmetry, pivots = covariance_check(ca.mtimes([Phi, P_in.T, Phi.T]) + Q_in.T)
    return ca.Function("ekf_predict", [x, u, P_in, Q_in], [x_next, ca.densify(P_next.T), asymmetry, pivots],
                       ["x", "u", "P", "Q"], ["x_next", "P_next", "asymmetry", "pivots"])


@lru_cache(maxsize=1)
def update_function() -> ca.Function:
    """``(x, P, z, mask, R, gate) -> (x_new, P_new, nu, beyond_gate, asymmetry, pivots)``: the update
    (4.71)-(4.73) with the measurement ``z`` [x y z phi theta psi] of (3.29) (masked components: any finite
    value), H of (4.78), the yaw innovation wrapped to (-pi, pi], K = P H^T S^-1 (Cholesky of S), the
    Joseph form (I - K H) P (I - K H)^T + K R K^T, then :func:`covariance_check`.  ``beyond_gate`` counts
    the fused components with |nu_i| > gate sqrt(S_ii) (``gate = inf``: no gate); ``nu`` is every
    component's innovation z - h_mes(x)."""
    meas = list(MEASURED_STATES)
    x, z, mask = ca.SX.sym("x", N_STATES), ca.SX.sym("z", N_MEAS), ca.SX.sym("mask", N_MEAS)
    P_in, R_in = ca.SX.sym("P", N_STATES, N_STATES), ca.SX.sym("R", N_MEAS, N_MEAS)
    gate = ca.SX.sym("gate")
    P, R = P_in.T, R_in.T
    nu = z - x[meas]                                                            # innovation of (4.72)
    nu[Z_PSI] = wrap_to_pi(nu[Z_PSI])
    S = P[meas, meas] + R                                                       # H P H^T + R of (4.71)
    beyond_gate = ca.sum1(mask * (ca.fabs(nu) > gate * ca.sqrt(ca.diag(S))))
    S_fused = ca.mtimes(mask, mask.T) * S + ca.diag(1 - mask)                   # masked components: identity
    PHt = P[:, meas] * ca.repmat(mask.T, N_STATES, 1)                           # P H^T, masked columns 0
    L, Y = cholesky_forward(S_fused, PHt.T)
    K = back_substitute(L, Y).T                                                 # (4.71): K = P H^T S^-1
    x_new = x + ca.mtimes(K, mask * nu)                                         # (4.72)
    IKH = ca.SX.eye(N_STATES)
    IKH[:, meas] = IKH[:, meas] - K                                             # I - K H
    P_new, asymmetry, pivots = covariance_check(ca.mtimes([IKH, P, IKH.T]) + ca.mtimes([K, R, K.T]))  # (4.73)
    return ca.Function("ekf_update", [x, P_in, z, mask, R_in, gate],
                       [x_new, ca.densify(P_new.T), nu, beyond_gate, asymmetry, pivots],
                       ["x", "P", "z", "mask", "R", "gate"],
                       ["x_new", "P_new", "nu", "beyond_gate", "asymmetry", "pivots"])


@lru_cache(maxsize=64)
def _compiled(fn: ca.Function, environment: tuple) -> tuple[ca.Function, str]:
    """``fn`` compiled under ``environment`` (:func:`quadlib.core.jit.jit_environment`: a change, e.g.
    ``QUADLIB_NO_JIT=1``, is a new build)."""
    return compile_function(fn)


@lru_cache(maxsize=64)
def _compiled_map(fn: ca.Function, n: int, shared: tuple[int, ...], environment: tuple) -> tuple[ca.Function, str]:
    """``fn`` compiled (once per machine: one file for any number of filters) and mapped over ``n`` filters by
    CasADi (the inputs ``shared`` not repeated)."""
    compiled, how = _compiled(fn, environment)
    return compiled.map(f"{fn.name()}_{n}", "serial", n, list(shared), []), how


def _buffer(size: tuple[int, int], lead: tuple) -> np.ndarray:
    """Zeros for one (r, c) input or output of each of ``lead`` filters: (k,) for a k x 1 vector, () for a
    scalar, (c, r) for a matrix (see :class:`BatchedStep`)."""
    rows, cols = size
    if cols == 1:
        return np.zeros(lead + ((rows,) if rows > 1 else ()))
    return np.zeros(lead + (cols, rows))


class BatchedStep:
    """A step function mapped over ``n`` filters, compiled once, called on fixed buffers.

    ``inputs[name]`` and ``outputs[name]`` are the buffers: one row per filter ((n, k) for a k-vector, (n,)
    for a scalar, (n, c, r) for an r x c matrix: CasADi's column-major matrix read row-major is its transpose,
    which the step functions undo), except the inputs listed in ``shared`` (one copy for all filters, without
    the leading n).  ``how`` says how the function runs (``compile_function``).
    """

    def __init__(self, fn: ca.Function, n: int, shared: tuple[str, ...] = ()) -> None:
        shared_idx = tuple(fn.index_in(name) for name in shared)
        self.function, self.how = _compiled_map(fn, n, shared_idx, jit_environment())
        self.inputs = {fn.name_in(i): _buffer(fn.size_in(i), () if i in shared_idx else (n,))
                       for i in range(fn.n_in())}
        self.outputs = {fn.name_out(i): _buffer(fn.size_out(i), (n,)) for i in range(fn.n_out())}
        self._call = BufferedCall(self.function, list(self.inputs.values()), list(self.outputs.values()))

    def __call__(self) -> bool:
        """Evaluate on the current input buffers; ``False`` if the function reported an error."""
        return self._call()
