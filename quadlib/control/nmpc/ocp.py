"""The multiple-shooting optimal control problem of thesis section 4.3, written once for every backend.

The NLP (4.53)/(4.54) solved every control period k:

    minimise    J_N = sum_{j=0}^{N-1} ||X_j - Xref_j||_Q^2 + ||U_j||_R^2          (4.40)-(4.42)
    subject to  X_0 - X(k) = 0                                                     (4.49), first row
                X_{j+1} - f(X_j, U_j) = 0,   j = 0..N-1                            (4.48)/(4.60)
                U_min <= U_j <= U_max,       j = 0..N-1                            (4.61)
                |phi_j|, |theta_j| <= tilt_ref_max,  j = 1..N                      (4.62)

with f the explicit-Euler discretisation (4.47) of the model (3.30) (or RK4, optional), taken from
:func:`quadlib.vehicle.model.discrete_dynamics`: the NMPC never re-derives the equations.

Layout (built once, as CasADi SX, and checked against its own index maps, :class:`NLPLayout`):

* decision vector ``w = [X_0, U_0, X_1, U_1, ..., X_{N-1}, U_{N-1}, X_N]`` (stage-wise).  This is a
  permutation of the W of (4.44)/(4.56) (which lists all U first, then all X); the stage-wise order is the
  one FATROP and HPIPM need to see the optimal-control structure.  ``dim w = 4N + 12(N+1)`` as in 4.3.4.
* constraints ``g = [gap_0, init, gap_1, ..., gap_{N-1}]`` with ``gap_j = X_{j+1} - f(X_j, U_j)`` and
  ``init = X_0 - X(k)``: the rows of G_2 in (4.49)/(4.60), permuted so that each stage reads
  "dynamics to the next stage, then this stage's path constraints" (the block form FATROP/HPIPM accept).
  The sign convention ``x_{k+1} - f(x_k, u_k)`` is the one FATROP requires (+I on X_{j+1}).
* parameter ``p = [X(k) (12), Xref_0 (12), ..., Xref_N (12)]``: the measured/estimated state and the
  reference matrix R_X(k) of (4.38), one vector so that every solver is built once.

Choices where the thesis is silent or inconsistent:

* (4.42) has no terminal (Mayer) term, so X_N enters only the last gap constraint and the bounds; U_{N-1}
  is therefore driven to the smallest admissible ||U||_R (T = 0).  We keep the cost as printed.
* The input penalty ||U_j||_R^2 is on U itself (not on U - U_hover), as printed in (4.40).  Together with
  the free end state of (4.42) it makes every plan cut the thrust over the last intervals, and the plan
  compensates by staying above the altitude ramp early on: the closed loop settles at a small constant
  altitude offset above the reference.  ``NMPCSettings.input_reference='hover'`` penalises U - U_hover
  instead, which removes the offset.
* (4.51) bounds X_U(k+j) for j in [0, N].  X_0 is pinned to the feedback state by (4.49); bounding it as
  well only makes the NLP infeasible whenever a (noisy, estimated) feedback tilt exceeds the bound, so the
  tilt bounds are applied to X_1..X_N.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from quadlib.control.nmpc.backend import Iterate
from quadlib.control.nmpc.codegen import BufferedCall, check_size
from quadlib.control.nmpc.settings import NMPCSettings
from quadlib.vehicle.model import N_INPUTS, N_STATES, State, discrete_dynamics, hover_input
from quadlib.vehicle.params import InputLimits, QuadParams

#: Bounded (tilt) states of (4.62).
TILT_STATES = (State.PHI, State.THETA)
#: Primal / dual tolerance of the active-set test on the input bounds (absolute, [N] / [N m] and
#: multiplier units).
AS_TOL = 1e-9


@dataclass(frozen=True)
class NLPLayout:
    """Index maps of the multiple-shooting NLP (see the module docstring), made by :meth:`stagewise`.

    Attributes (integer arrays)
    ---------------------------
    x : (N+1, 12) positions of X_j in the decision vector w
    u : (N, 4) positions of U_j in w
    g_init : (12,) rows of ``X_0 - X(k)`` in g
    g_gap : (N, 12) rows of ``X_{j+1} - f(X_j, U_j)`` in g
    p_x0 : (12,) positions of X(k) in the parameter vector p
    p_ref : (N+1, 12) positions of Xref_j in p
    """

    x: np.ndarray
    u: np.ndarray
    g_init: np.ndarray
    g_gap: np.ndarray
    p_x0: np.ndarray
    p_ref: np.ndarray

    @classmethod
    def stagewise(cls, horizon: int) -> NLPLayout:
        """The layout of the module docstring for N = ``horizon`` (stage j starts at j (12 + 4))."""
        N, nx, nu = horizon, N_STATES, N_INPUTS
        start = (nx + nu) * np.arange(N + 1)
        g_gap = nx * np.arange(N + 1)[1:, None] + np.arange(nx)                 # gap_j after gap_0, init
        g_gap[0] = np.arange(nx)
        return cls(x=start[:, None] + np.arange(nx), u=start[:N, None] + nx + np.arange(nu),
                   g_init=nx + np.arange(nx), g_gap=g_gap, p_x0=np.arange(nx),
                   p_ref=nx + np.arange(nx * (N + 1)).reshape(N + 1, nx))

    @property
    def horizon(self) -> int:
        return self.u.shape[0]

    @property
    def n_w(self) -> int:
        return self.x.size + self.u.size

    @property
    def n_g(self) -> int:
        return self.g_init.size + self.g_gap.size

    @property
    def n_p(self) -> int:
        return self.p_x0.size + self.p_ref.size

    @property
    def costate(self) -> np.ndarray:
        """(N+1, 12) rows of g whose multipliers are the costates lambda_0..lambda_N (init, gap_0..)."""
        return np.vstack([self.g_init[None, :], self.g_gap])

    @property
    def stage_sizes(self) -> dict[str, list[int]]:
        """Stage structure (FATROP/HPIPM 'manual' structure): nx, nu, ng per stage 0..N."""
        N = self.horizon
        return {"N": N, "nx": [N_STATES] * (N + 1), "nu": [N_INPUTS] * N + [0], "ng": [N_STATES] + [0] * N}


def shift_stages(values: np.ndarray) -> np.ndarray:
    """Shift a stage-wise array (rows = time) by one step, doubling the last row, (4.58)-(4.59)."""
    values = np.asarray(values)
    return np.concatenate([values[1:], values[-1:]], axis=0)


class OCP:
    """The NLP of the module docstring for one set of settings, model parameters and limits, built once.

    Attributes: ``layout`` (:class:`NLPLayout`), ``nlp`` (CasADi ``{"x", "p", "f", "g"}``), the bounds
    ``lbw, ubw, lbg, ubg``, ``f_d`` (prediction model), ``u_ref`` (what the R-term pulls towards),
    ``u_hover`` (hover input clipped to the bounds), ``stage_cost`` (SX ``l(x, u, xref)`` of (4.40)),
    ``cost_function`` (``J_N(w, p)`` of (4.42)) and ``constraint_function`` (``g(w, p)``).
    """

    def __init__(self, settings: NMPCSettings, params: QuadParams, limits: InputLimits) -> None:
        self.settings, self.params, self.limits = settings, params, limits
        self.horizon = N = settings.horizon
        self.f_d = discrete_dynamics(params, settings.dt, settings.integrator, 1)
        self.u_ref = hover_input(params) if settings.input_reference == "hover" else np.zeros(N_INPUTS)
        self.u_hover = np.clip(hover_input(params), limits.u_min, limits.u_max)
        self.layout = lay = NLPLayout.stagewise(N)

        x, u, xr = ca.SX.sym("x", N_STATES), ca.SX.sym("u", N_INPUTS), ca.SX.sym("xr", N_STATES)
        e, v = x - xr, u - ca.DM(self.u_ref)                               # u_ref = 0 in (4.40)
        self.stage_cost = ca.Function("l", [x, u, xr], [ca.bilin(ca.diag(ca.DM(settings.Q)), e, e)
                                                        + ca.bilin(ca.diag(ca.DM(settings.R)), v, v)])  # (4.40)
        w, p = ca.SX.sym("w", lay.n_w), ca.SX.sym("p", lay.n_p)
        X, U = self.stages(w)
        x_k, XR = self.parameters(p)
        cost = self.tracking_cost(X, U, XR)
        gaps = X[:, 1:] - ca.horzcat(*[self.f_d(X[:, j], U[:, j]) for j in range(N)])   # (4.48), FATROP sign
        g = ca.vertcat(gaps[:, 0], X[:, 0] - x_k, *[gaps[:, j] for j in range(1, N)])    # (4.49) first row
        self._check_layout(w, p, g)
        self.nlp = {"x": w, "p": p, "f": cost, "g": g}
        self.cost_function = ca.Function("J_N", [w, p], [cost], ["w", "p"], ["J"])
        self.constraint_function = ca.Function("G", [w, p], [g], ["w", "p"], ["g"])
        self._cost_w, self._cost_p, self._cost_out = np.zeros(lay.n_w), np.zeros(lay.n_p), np.zeros(1)
        self._cost_call = BufferedCall(self.cost_function, [self._cost_w, self._cost_p], [self._cost_out])
        self._build_bounds()

    # --- the stage layout, derived here only --------------------------------------------------------------
    def stages(self, w):
        """(X (12, N+1), U (4, N)) of a stage-wise decision vector (CasADi SX/MX), columns = stages."""
        N, nx, nu = self.horizon, N_STATES, N_INPUTS
        Z = ca.reshape(w[:(nx + nu) * N], nx + nu, N)
        return ca.horzcat(Z[:nx, :], w[(nx + nu) * N:]), Z[nx:, :]

    def join(self, X, U):
        """The decision vector of stage matrices ``X`` (12, N+1), ``U`` (4, N): inverse of :meth:`stages`."""
        N = self.horizon
        return ca.vertcat(ca.vec(ca.vertcat(X[:, :N], U)), X[:, N])

    def parameters(self, p):
        """(X(k) (12,), R_X(k) (12, N+1)) of a parameter vector (CasADi), column j = Xref_j."""
        return p[:N_STATES], ca.reshape(p[N_STATES:], N_STATES, self.horizon + 1)

    def tracking_cost(self, X, U, XR):
        """J_N of (4.42): the stage cost (4.40) summed over j = 0..N-1 (no terminal term), CasADi."""
        N = self.horizon
        return ca.sum2(self.stage_cost.map(N)(X[:, :N], U, XR[:, :N]))

    def _check_layout(self, w, p, g) -> None:
        """Sizes and index maps against the symbols (no blind slicing); sparse, so memory grows with N."""
        lay, N, nx, nu = self.layout, self.horizon, N_STATES, N_INPUTS
        check_size("decision vector w", w.shape, (nu * N + nx * (N + 1), 1))        # dimension stated in 4.3.4
        check_size("constraints g", g.shape, (nx * (N + 1), 1))
        check_size("parameters p", p.shape, (nx * (N + 2), 1))
        check_size("layout n_w", (lay.n_w,), (w.shape[0],))
        check_size("layout n_g", (lay.n_g,), (g.shape[0],))
        X, U = self.stages(w)
        xs, us = (np.asarray(ca.evalf(ca.substitute(ca.vec(M), w, ca.DM(np.arange(lay.n_w))))).ravel()
                  for M in (X, U))
        if not (np.array_equal(xs, lay.x.ravel()) and np.array_equal(us, lay.u.ravel())):
            raise AssertionError("NMPC layout: index maps of X/U do not match the decision vector")
        x_k, XR = self.parameters(p)
        pk, pr = (np.asarray(ca.evalf(ca.substitute(ca.vec(M), p, ca.DM(np.arange(lay.n_p))))).ravel()
                  for M in (x_k, XR))
        if not (np.array_equal(pk, lay.p_x0) and np.array_equal(pr, lay.p_ref.ravel())):
            raise AssertionError("NMPC layout: index maps of the parameter vector do not match p")
        jac = ca.Function("jac_probe", [w, p], [ca.jacobian(g, w)])(np.zeros(lay.n_w), np.zeros(lay.n_p))
        eye = np.eye(nx)
        blocks = [(lay.g_init, lay.x[0])] + [(lay.g_gap[j], lay.x[j + 1]) for j in range(N)]
        if not all(np.array_equal(ca.DM(jac[rows.tolist(), cols.tolist()]).full(), eye) for rows, cols in blocks):
            raise AssertionError("NMPC layout: constraint rows do not have +I on the states they close")

    def _build_bounds(self) -> None:
        lay, lim = self.layout, self.limits
        lbw = np.full(lay.n_w, -np.inf)
        ubw = np.full(lay.n_w, np.inf)
        lbw[lay.u] = lim.u_min                                               # (4.61)
        ubw[lay.u] = lim.u_max
        tilt = np.array(TILT_STATES, dtype=int)
        lbw[lay.x[1:][:, tilt]] = -lim.tilt_ref_max                          # (4.62), X_1..X_N
        ubw[lay.x[1:][:, tilt]] = lim.tilt_ref_max
        self.lbw, self.ubw = lbw, ubw
        self.lbg = np.zeros(lay.n_g)                                         # G_2(W) = 0 (4.49)
        self.ubg = np.zeros(lay.n_g)
        for name, arr, n in (("lbx", lbw, lay.n_w), ("ubx", ubw, lay.n_w), ("lbg", self.lbg, lay.n_g),
                             ("ubg", self.ubg, lay.n_g)):
            check_size(name, arr.shape, (n,))
        self.tilt_index = lay.x[1:][:, list(TILT_STATES)].ravel()

    # --- numeric helpers ----------------------------------------------------------------------------------
    def cold_guess(self, x0: np.ndarray) -> np.ndarray:
        """Initial guess without a previous plan: X_j = X(k) for all j, U_j = hover input."""
        w = np.zeros(self.layout.n_w)
        w[self.layout.x] = x0
        w[self.layout.u] = self.u_hover
        return w

    def parameter_vector(self, x0: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
        """p = [X(k), Xref_0, ..., Xref_N] through the layout's index maps."""
        p = np.empty(self.layout.n_p)
        p[self.layout.p_x0] = x0
        p[self.layout.p_ref] = x_ref
        return p

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X (N+1, 12), U (N, 4)) of a decision vector, rows = time."""
        w = np.asarray(w, dtype=float).ravel()
        return w[self.layout.x], w[self.layout.u]

    def cost(self, w: np.ndarray, p: np.ndarray) -> float:
        """J_N(w; p) of (4.42)."""
        self._cost_w[:], self._cost_p[:] = w, p
        return float(self._cost_out[0]) if self._cost_call() else float("nan")

    def constraint_values(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """g(w, p) of the NLP (for diagnostics and tests)."""
        return np.asarray(self.constraint_function(w, p)).ravel()

    # --- warm start and multiplier maps -------------------------------------------------------------------
    def shift_w(self, w: np.ndarray) -> np.ndarray:
        """Decision vector (or bound multipliers) shifted by one stage, last stage doubled, (4.57)-(4.59)."""
        lay = self.layout
        out = np.array(w, dtype=float, copy=True)
        out[lay.x] = shift_stages(w[lay.x])
        out[lay.u] = shift_stages(w[lay.u])
        return out

    def shift_lam_g(self, lam_g: np.ndarray) -> np.ndarray:
        """Constraint multipliers shifted by one stage (the costates lambda_j -> lambda_{j+1})."""
        rows = self.layout.costate
        out = np.array(lam_g, dtype=float, copy=True)
        out[rows] = shift_stages(lam_g[rows])
        return out

    def shift(self, it: Iterate) -> Iterate:
        """The iterate shifted by one stage: the warm start of the next control period."""
        return Iterate(w=self.shift_w(it.w), lam_x=self.shift_w(it.lam_x), lam_g=self.shift_lam_g(it.lam_g),
                       active=None if it.active is None else shift_stages(it.active))

    def costates(self, lam_g: np.ndarray) -> np.ndarray:
        """Costates lambda_0..lambda_N (N+1, 12) of the multipliers of g (CasADi sign: lam = -lambda)."""
        return -lam_g[self.layout.costate]

    def lam_g_of_costates(self, costate: np.ndarray) -> np.ndarray:
        """Multipliers of g (CasADi sign) from costates: lam(init) = -lambda_0, lam(gap_j) = -lambda_{j+1}."""
        lam_g = np.zeros(self.layout.n_g)
        lam_g[self.layout.costate] = -costate
        return lam_g

    def active_from_multipliers(self, w: np.ndarray, lam_x: np.ndarray) -> np.ndarray:
        """Active input bounds (N, 4) from bound multipliers (CasADi sign) of a solution ``w``."""
        lam_u, U = lam_x[self.layout.u], w[self.layout.u]
        lo = (lam_u < -AS_TOL) & (U <= self.limits.u_min + 1e-6)
        hi = (lam_u > AS_TOL) & (U >= self.limits.u_max - 1e-6)
        return np.where(lo, -1, np.where(hi, 1, 0)).astype(np.int8)
