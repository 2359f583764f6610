"""The multiple-shooting optimal control problem of thesis section 4.3, written once for every backend.

The NLP (4.53)/(4.54) solved every control period k, with the tilt bounds (4.62) made soft:

    minimise    J_N + sum_j (S_phi,j + S_theta,j)                                  (4.40)-(4.42) + penalty
                J_N = sum_{j=0}^{N-1} ||X_j - Xref_j||_Q^2 + ||U_j||_R^2
    subject to  X_0 - X(k) = 0                                                     (4.49), first row
                X_{j+1} - f(X_j, U_j) = 0,   j = 0..N-1                            (4.48)/(4.60)
                U_min <= U_j <= U_max,       j = 0..N-1                            (4.61)
                |phi_{j+1}| <= tilt_ref_max + S_phi,j / rho,
                |theta_{j+1}| <= tilt_ref_max + S_theta,j / rho,   S_j >= 0,  j = 0..N-1   (4.62), soft

with f the explicit-Euler discretisation (4.47) of the model (3.30) (or RK4, optional), taken from
:func:`quadlib.vehicle.model.discrete_dynamics`: the NMPC never re-derives the equations.

Soft tilt bounds (as acados' and do-mpc's soft constraints): a tilt may exceed the bound by s = S / rho,
at the exact (L1) penalty rho s = S in the cost, rho = ``NMPCSettings.tilt_penalty`` [1/rad].  (The slack
variables S are the penalty itself, so the cost's gradient in them is 1 and the solvers' gradient-based
scaling of the cost is unchanged; with the slacks in radians, a cost gradient of rho = 1e4 made IPOPT
scale the whole cost by 1e-2 and stop less accurately.)  Whenever the hard problem is feasible and rho
exceeds its tilt multipliers, the soft problem has the same solution (s = 0); when it is not (a feedback tilt
beyond the bound, e.g. theta = 1.5 rad, makes |theta_1| > tilt_ref_max whatever U_0 is), the NLP stays
feasible and its solution brings the tilt back within the bound as fast as the inputs allow.  The
violation of a plan is reported (``NMPCSolution.tilt_violation``) and counted.

Neighbour avoidance (beyond the thesis, ``NMPCSettings.avoidance``, issue 15): the plan keeps a minimum distance
d_min to M neighbours' predicted positions q_{m,j+1}, given as parameters, with the same soft form,

                a_m (||r(X_{j+1}) - q_{m,j+1}||^2 - d_min^2) + D_{j,m} / rho_d >= 0,   D_j >= 0,   j = 0..N-1

(r the position of the state, a_m in {0, 1} switches row m off, rho_d = ``NeighbourAvoidance.penalty`` [1/m^2],
the slacks D in the cost like S).  In squared metres, so the rows are smooth everywhere (also where r = q).
Without avoidance (M = 0) the layout, the NLP and every index below are the thesis's plus the tilt slacks.

Layout (built once, as CasADi SX, and checked against its own index maps, :class:`NLPLayout`):

* decision vector ``w = [X_0, U_0, S_0, X_1, U_1, S_1, ..., X_{N-1}, U_{N-1}, S_{N-1}, X_N]``
  (stage-wise; S_j = (S_phi, S_theta) softens the tilt of X_{j+1}, followed by the M distance slacks D_j).
  Without the slacks this is a permutation of the W of (4.44)/(4.56) (which lists all U first, then all X);
  the stage-wise order is the one FATROP and HPIPM need to see the optimal-control structure.  ``dim W = 4N + 12(N+1)`` as in
  4.3.4, plus 2N slacks.
* constraints ``g = [gap_0, init, tilt_0, gap_1, tilt_1, ..., gap_{N-1}, tilt_{N-1}]`` (each tilt_j followed
  by the M distance rows dist_j) with
  ``gap_j = X_{j+1} - f(X_j, U_j)``, ``init = X_0 - X(k)`` (the rows of G_2 in (4.49)/(4.60)) and
  ``tilt_j = [phi, theta] -+ S_j / rho`` of f(X_j, U_j) (= X_{j+1}),
  so that each stage reads "dynamics to the next stage, then this stage's path constraints", functions of
  the stage's own variables only (the block form FATROP/HPIPM accept).  The sign convention
  ``x_{k+1} - f(x_k, u_k)`` is the one FATROP requires (+I on X_{j+1}).
* parameter ``p = [X(k) (12), Xref_0 (12), ..., Xref_N (12)(, q (N, M, 3), a (M))]``: the measured/estimated
  state, the reference matrix R_X(k) of (4.38) and the neighbours' predicted positions and flags, one vector
  so that every solver is built once.

Choices where the thesis is silent or inconsistent:

* (4.42) has no terminal (Mayer) term, so X_N enters only the last gap constraint and the bounds; U_{N-1}
  is therefore driven to the smallest admissible ||U||_R (T = 0).  We keep the cost as printed.
* The input penalty ||U_j||_R^2 is on U itself (not on U - U_hover), as printed in (4.40).  Together with
  the free end state of (4.42) it makes every plan cut the thrust over the last intervals, and the plan
  compensates by staying above the altitude ramp early on: the closed loop settles at a small constant
  altitude offset above the reference.  ``NMPCSettings.input_reference='hover'`` penalises U - U_hover
  instead, which removes the offset.
* (4.51) bounds X_U(k+j) for j in [0, N].  X_0 is pinned to the feedback state by (4.49), so the tilt
  bounds are applied to X_1..X_N (and made soft, see above: the thesis's bounds are hard).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from quadlib.control.nmpc.backend import Iterate, ShiftedIterate, take_values
from quadlib.control.nmpc.settings import NMPCSettings
from quadlib.core.casadi_buffer import BufferedCall, check_size
from quadlib.vehicle.model import N_INPUTS, N_STATES, State, discrete_dynamics, hover_input
from quadlib.vehicle.params import InputLimits, QuadParams

#: Bounded (tilt) states of (4.62).
TILT_STATES = (State.PHI, State.THETA)
#: Slack variables per stage (one per tilt state).
N_SLACKS = len(TILT_STATES)
#: A plan whose |phi| or |theta| exceeds tilt_ref_max by more than this [rad] counts as a tilt violation.
TILT_VIOLATION_TOL = 1e-6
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
    s : (N, 2 + M) positions of all slacks of stage j in w (penalty units): the tilt slacks S_j (of X_{j+1}:
        phi, theta; :attr:`s_tilt`) then the M neighbour-distance slacks D_j (:attr:`s_dist`; M = 0 without
        neighbour avoidance)
    g_init : (12,) rows of ``X_0 - X(k)`` in g
    g_gap : (N, 12) rows of ``X_{j+1} - f(X_j, U_j)`` in g
    g_tilt : (N, 4) rows ``[phi, theta] - S_j / rho`` (upper bounds) then ``+ S_j / rho`` (lower) of X_{j+1}
    g_dist : (N, M) rows ``a_m (||r(X_{j+1}) - q_{m,j+1}||^2 - d_min^2) + D_{j,m} / rho_d`` (>= 0), see
        :mod:`quadlib.control.nmpc.ocp` (neighbour avoidance)
    p_x0 : (12,) positions of X(k) in the parameter vector p
    p_ref : (N+1, 12) positions of Xref_j in p
    p_nb : (N, M, 3) positions of neighbour m's predicted position q_{m,j+1} [m] in p
    p_active : (M,) positions of the activity flags a_m (1 = a neighbour, 0 = an unused row) in p
    """

    x: np.ndarray
    u: np.ndarray
    s: np.ndarray
    g_init: np.ndarray
    g_gap: np.ndarray
    g_tilt: np.ndarray
    p_x0: np.ndarray
    p_ref: np.ndarray
    g_dist: np.ndarray
    p_nb: np.ndarray
    p_active: np.ndarray

    @classmethod
    def stagewise(cls, horizon: int, neighbours: int = 0) -> NLPLayout:
        """The layout of the module docstring for N = ``horizon`` and M = ``neighbours`` avoided neighbours."""
        N, M, nx, nu, nt = horizon, neighbours, N_STATES, N_INPUTS, 2 * N_SLACKS
        ns, nc = N_SLACKS + M, nt + M                                 # slacks / path rows per stage
        start = (nx + nu + ns) * np.arange(N + 1)                     # stage j of w starts here
        g_start = np.concatenate([[0], nx + nx + nc + (nx + nc) * np.arange(N - 1)])   # gap_j in g
        g_gap = g_start[:, None] + np.arange(nx)
        g_tilt = g_gap[:, -1:] + 1 + np.arange(nt)
        g_tilt[0] += nx                                               # after init in stage 0
        n_ref = nx * (N + 2)
        return cls(x=start[:, None] + np.arange(nx), u=start[:N, None] + nx + np.arange(nu),
                   s=start[:N, None] + nx + nu + np.arange(ns), g_init=nx + np.arange(nx), g_gap=g_gap,
                   g_tilt=g_tilt, p_x0=np.arange(nx), p_ref=nx + np.arange(nx * (N + 1)).reshape(N + 1, nx),
                   g_dist=g_tilt[:, -1:] + 1 + np.arange(M), p_nb=n_ref + np.arange(N * M * 3).reshape(N, M, 3),
                   p_active=n_ref + N * M * 3 + np.arange(M))

    @property
    def horizon(self) -> int:
        return self.u.shape[0]

    @property
    def neighbours(self) -> int:
        """M, the number of neighbours whose predicted positions the plan keeps away from (0: no avoidance)."""
        return self.g_dist.shape[1]

    @property
    def s_tilt(self) -> np.ndarray:
        """(N, 2) positions of the tilt slacks S_j in w."""
        return self.s[:, :N_SLACKS]

    @property
    def s_dist(self) -> np.ndarray:
        """(N, M) positions of the neighbour-distance slacks D_j in w."""
        return self.s[:, N_SLACKS:]

    @property
    def n_w(self) -> int:
        return self.x.size + self.u.size + self.s.size

    @property
    def n_w_thesis(self) -> int:
        """dim W of section 4.3.4, 4N + 12(N+1): the decision variables without the tilt slacks."""
        return self.x.size + self.u.size

    @property
    def n_g(self) -> int:
        return self.g_init.size + self.g_gap.size + self.g_tilt.size + self.g_dist.size

    @property
    def n_g_equality(self) -> int:
        """Equality constraints G_2 of (4.49): 12(N+1) (the tilt rows are inequalities)."""
        return self.g_init.size + self.g_gap.size

    @property
    def n_p(self) -> int:
        return self.p_x0.size + self.p_ref.size + self.p_nb.size + self.p_active.size

    @cached_property
    def costate(self) -> np.ndarray:
        """(N+1, 12) rows of g whose multipliers are the costates lambda_0..lambda_N (init, gap_0..)."""
        return np.vstack([self.g_init[None, :], self.g_gap])

    @property
    def stage_sizes(self) -> dict[str, list[int]]:
        """Stage structure (FATROP/HPIPM 'manual' structure): nx, nu, ng per stage 0..N."""
        N, nt = self.horizon, self.g_tilt.shape[1] + self.neighbours
        return {"N": N, "nx": [N_STATES] * (N + 1), "nu": [N_INPUTS + self.s.shape[1]] * N + [0],
                "ng": [N_STATES + nt] + [nt] * (N - 1) + [0]}


def shift_stages(values: np.ndarray) -> np.ndarray:
    """Shift a stage-wise array (rows = time) by one step, doubling the last row, (4.58)-(4.59)."""
    values = np.asarray(values)
    return np.concatenate([values[1:], values[-1:]], axis=0)


def strided_view(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``values[index]`` as a view of the 1-D array ``values`` (reads and writes go to ``values``), for an
    (R, C) index array whose rows are C consecutive positions a fixed stride apart (the layout's stage blocks,
    e.g. :attr:`NLPLayout.u`); ``ValueError`` for any other index array."""
    index = np.asarray(index)
    if values.ndim != 1 or not values.flags.c_contiguous or index.ndim != 2 or index.size == 0:
        raise ValueError(f"strided_view needs a contiguous 1-D array and a non-empty (R, C) index, got "
                         f"shapes {values.shape}, {index.shape}")
    rows, cols = index.shape
    first = int(index[0, 0])
    stride = int(index[1, 0]) - first if rows > 1 else cols
    if not (np.array_equal(index, first + stride * np.arange(rows)[:, None] + np.arange(cols))
            and stride >= cols and first >= 0 and index[-1, -1] < values.size):
        raise ValueError("strided_view: the index rows are not consecutive positions a fixed stride apart "
                         "within the array")
    step = values.itemsize
    return np.lib.stride_tricks.as_strided(values[first:], shape=(rows, cols), strides=(stride * step, step))


class OCP:
    """The NLP of the module docstring for one set of settings, model parameters and limits, built once.

    Attributes: ``layout`` (:class:`NLPLayout`), ``nlp`` (CasADi ``{"x", "p", "f", "g"}``), the bounds
    ``lbw, ubw, lbg, ubg``, ``f_d`` (prediction model), ``u_ref`` (what the R-term pulls towards),
    ``u_hover`` (hover input clipped to the bounds), ``stage_cost`` (SX ``l(x, u, xref)`` of (4.40)),
    ``cost_function`` (``J_N(w, p)`` of (4.42), without the slack penalty) and ``constraint_function``
    (``g(w, p)``).
    """

    def __init__(self, settings: NMPCSettings, params: QuadParams, limits: InputLimits) -> None:
        self.settings, self.params, self.limits = settings, params, limits
        self.horizon = N = settings.horizon
        self.f_d = discrete_dynamics(params, settings.dt, settings.integrator, 1)
        self.u_ref = hover_input(params) if settings.input_reference == "hover" else np.zeros(N_INPUTS)
        self.u_hover = np.clip(hover_input(params), limits.u_min, limits.u_max)
        self.avoidance = settings.avoidance
        self.layout = lay = NLPLayout.stagewise(N, 0 if settings.avoidance is None else settings.avoidance.neighbours)

        x, u, xr = ca.SX.sym("x", N_STATES), ca.SX.sym("u", N_INPUTS), ca.SX.sym("xr", N_STATES)
        e, v = x - xr, u - ca.DM(self.u_ref)                               # u_ref = 0 in (4.40)
        self.stage_cost = ca.Function("l", [x, u, xr], [ca.bilin(ca.diag(ca.DM(settings.Q)), e, e)
                                                        + ca.bilin(ca.diag(ca.DM(settings.R)), v, v)])  # (4.40)
        w, p = ca.SX.sym("w", lay.n_w), ca.SX.sym("p", lay.n_p)
        f, g = self.objective(w, p), self.constraints(w, p)
        self._check_layout(w, p, g)
        self.nlp = {"x": w, "p": p, "f": f, "g": g}
        X, U, _ = self.stages(w)
        self.cost_function = ca.Function("J_N", [w, p], [self.tracking_cost(X, U, self.parameters(p)[1])],
                                         ["w", "p"], ["J"])
        self.constraint_function = ca.Function("G", [w, p], [g], ["w", "p"], ["g"])
        self._cost_w, self._cost_p, self._cost_out = np.zeros(lay.n_w), np.zeros(lay.n_p), np.zeros(1)
        self._cost_call = BufferedCall(self.cost_function, [self._cost_w, self._cost_p], [self._cost_out])
        self._build_bounds()

    # --- the stage layout, derived here only --------------------------------------------------------------
    def stages(self, w):
        """(X (12, N+1), U (4, N), S (2 + M, N)) of a stage-wise decision vector (CasADi SX/MX), columns = stages;
        S holds the tilt slacks (rows 0, 1) and the M neighbour-distance slacks."""
        N, nx, nu = self.horizon, N_STATES, N_INPUTS
        width = nx + nu + self.layout.s.shape[1]
        Z = ca.reshape(w[:width * N], width, N)
        return ca.horzcat(Z[:nx, :], w[width * N:]), Z[nx:nx + nu, :], Z[nx + nu:, :]

    def join(self, X, U, S):
        """The decision vector of stage matrices X (12, N+1), U (4, N), S (2 + M, N): inverse of :meth:`stages`."""
        N = self.horizon
        return ca.vertcat(ca.vec(ca.vertcat(X[:, :N], U, S)), X[:, N])

    def parameters(self, p):
        """(X(k) (12,), R_X(k) (12, N+1)) of a parameter vector (CasADi), column j = Xref_j."""
        N = self.horizon
        return p[:N_STATES], ca.reshape(p[N_STATES:N_STATES * (N + 2)], N_STATES, N + 1)

    def neighbour_parameters(self, p):
        """([Q_m (3, N) for m < M], a (M,)) of a parameter vector (CasADi): column j of Q_m is neighbour m's
        predicted position q_{m,j+1} [m] at the time of X_{j+1}; a_m its activity flag."""
        N, M = self.horizon, self.layout.neighbours
        start = N_STATES * (N + 2)                                # p = [X(k), R_X(k), q (N, M, 3), a (M,)]
        block = ca.reshape(p[start:start + 3 * M * N], 3 * M, N)   # column j: q_{0,j+1}, q_{1,j+1}, ...
        return [block[3 * m:3 * m + 3, :] for m in range(M)], p[start + 3 * M * N:start + 3 * M * N + M]

    def tracking_cost(self, X, U, XR):
        """J_N of (4.42): the stage cost (4.40) summed over j = 0..N-1 (no terminal term), CasADi."""
        N = self.horizon
        return ca.sum2(self.stage_cost.map(N)(X[:, :N], U, XR[:, :N]))

    def objective(self, w, p):
        """J_N plus the exact penalty of the tilt slacks (SX: expanded, for the NLP solvers; MX: mapped)."""
        X, U, S = self.stages(w)
        return self.tracking_cost(X, U, self.parameters(p)[1]) + ca.sum1(ca.sum2(S))    # rho |excess| (see tilt)

    def constraints(self, w, p):
        """g(w, p) in the layout's order [gap_0, init, tilt_0, gap_1, tilt_1, ...] (SX or MX, see objective)."""
        X, U, S = self.stages(w)
        N = self.horizon
        F = self.f_d.map(N)(X[:, :N], U)                                       # f(X_j, U_j) = X_{j+1}
        gaps = X[:, 1:] - F                                                    # (4.48), FATROP sign
        tilt = F[list(TILT_STATES), :]
        excess = S[:N_SLACKS, :] / self.settings.tilt_penalty   # S is the penalty rho s itself: unit gradient
        soft = ca.vertcat(tilt - excess, tilt + excess)                        # (4.62), soft
        path = ca.vertcat(soft, self.distance_rows(F, S[N_SLACKS:, :], p))    # + neighbour avoidance (if any)
        return ca.vertcat(gaps[:, 0], X[:, 0] - self.parameters(p)[0], path[:, 0],     # (4.49) first row
                          ca.vec(ca.vertcat(gaps[:, 1:], path[:, 1:])))

    def distance_rows(self, F, D, p):
        """(M, N) soft neighbour-distance rows a_m (||r_{j+1} - q_{m,j+1}||^2 - d_min^2) + D_{m,j} / rho_d (>= 0),
        r_{j+1} the position of F[:, j] = X_{j+1}, in squared metres (see the module docstring)."""
        if self.avoidance is None:
            return ca.DM.zeros(0, self.horizon)
        Q, active = self.neighbour_parameters(p)
        r = F[[State.X, State.Y, State.Z], :]
        d2 = self.avoidance.min_distance ** 2
        rows = [active[m] * (ca.sum1((r - Q[m]) ** 2) - d2) for m in range(len(Q))]
        return ca.vertcat(*rows) + D / self.avoidance.penalty

    def _check_layout(self, w, p, g) -> None:
        """Sizes and index maps against the symbols (no blind slicing); sparse, so memory grows with N."""
        lay, N, nx, nu = self.layout, self.horizon, N_STATES, N_INPUTS
        M = lay.neighbours
        check_size("decision vector w", w.shape, (nu * N + nx * (N + 1) + (N_SLACKS + M) * N, 1))   # 4.3.4 + slacks
        check_size("constraints g", g.shape, (nx * (N + 1) + (2 * N_SLACKS + M) * N, 1))
        check_size("parameters p", p.shape, (nx * (N + 2) + 3 * M * N + M, 1))
        check_size("layout n_w", (lay.n_w,), (w.shape[0],))
        check_size("layout n_g", (lay.n_g,), (g.shape[0],))

        def positions(M, v, n):
            return np.asarray(ca.evalf(ca.substitute(ca.vec(M), v, ca.DM(np.arange(n))))).ravel()

        if not all(np.array_equal(positions(M, w, lay.n_w), idx.ravel())
                   for M, idx in zip(self.stages(w), (lay.x, lay.u, lay.s))):
            raise AssertionError("NMPC layout: index maps of X/U/S do not match the decision vector")
        if not all(np.array_equal(positions(M, p, lay.n_p), idx.ravel())
                   for M, idx in zip(self.parameters(p), (lay.p_x0, lay.p_ref))):
            raise AssertionError("NMPC layout: index maps of the parameter vector do not match p")
        self._p_ref_end = N_STATES * (N + 2)                         # p = [X(k), R_X(k), ...] (parameter_vector)
        if not np.array_equal(np.concatenate([lay.p_x0, lay.p_ref.ravel()]), np.arange(self._p_ref_end)):
            raise AssertionError("NMPC layout: X(k) and R_X(k) are not the leading entries of p")
        Q, active = self.neighbour_parameters(p)
        if not (all(np.array_equal(positions(Q[m], p, lay.n_p), lay.p_nb[:, m].ravel()) for m in range(M))
                and np.array_equal(positions(active, p, lay.n_p), lay.p_active)):
            raise AssertionError("NMPC layout: index maps of the neighbour parameters do not match p")
        jac = ca.Function("jac_probe", [w, p], [ca.jacobian(g, w)])(np.zeros(lay.n_w), np.zeros(lay.n_p))

        def block(rows, cols):
            return ca.DM(jac[np.ravel(rows).tolist(), np.ravel(cols).tolist()]).full()

        eye = np.eye(nx)
        if not all(np.array_equal(block(r, c), eye) for r, c in
                   [(lay.g_init, lay.x[0])] + [(lay.g_gap[j], lay.x[j + 1]) for j in range(N)]):
            raise AssertionError("NMPC layout: constraint rows do not have +I on the states they close")
        slack_sign = np.vstack([-np.eye(N_SLACKS), np.eye(N_SLACKS)]) / self.settings.tilt_penalty
        if not all(np.array_equal(block(lay.g_tilt[j], lay.s_tilt[j]), slack_sign) for j in range(N)):
            raise AssertionError("NMPC layout: tilt rows do not hold -s (upper) and +s (lower) of their slacks")
        if M and not all(np.array_equal(block(lay.g_dist[j], lay.s_dist[j]), np.eye(M) / self.avoidance.penalty)
                         for j in range(N)):
            raise AssertionError("NMPC layout: distance rows do not hold +D / rho_d of their slacks")

    def _build_bounds(self) -> None:
        lay, lim = self.layout, self.limits
        lbw = np.full(lay.n_w, -np.inf)
        ubw = np.full(lay.n_w, np.inf)
        lbw[lay.u] = lim.u_min                                               # (4.61)
        ubw[lay.u] = lim.u_max
        lbw[lay.s] = 0.0                                                     # slacks >= 0 (tilt, distance)
        self.lbw, self.ubw = lbw, ubw
        self.lbg = np.zeros(lay.n_g)                                         # G_2(W) = 0 (4.49)
        self.ubg = np.zeros(lay.n_g)
        half = N_SLACKS
        self.ubg[lay.g_tilt[:, :half]], self.lbg[lay.g_tilt[:, :half]] = lim.tilt_ref_max, -np.inf   # (4.62)
        self.lbg[lay.g_tilt[:, half:]], self.ubg[lay.g_tilt[:, half:]] = -lim.tilt_ref_max, np.inf
        self.ubg[lay.g_dist] = np.inf                                        # distance rows >= 0
        for name, arr, n in (("lbx", lbw, lay.n_w), ("ubx", ubw, lay.n_w), ("lbg", self.lbg, lay.n_g),
                             ("ubg", self.ubg, lay.n_g)):
            check_size(name, arr.shape, (n,))
        self.tilt_index = lay.x[1:][:, list(TILT_STATES)].ravel()

    def max_tilt(self, w: np.ndarray) -> float:
        """Largest |phi|, |theta| of X_1..X_N of a decision vector [rad]."""
        return float(np.max(np.abs(w[self.tilt_index])))

    def tilt_violation(self, w: np.ndarray, max_tilt: float | None = None) -> float:
        """Largest |phi|, |theta| of X_1..X_N beyond tilt_ref_max [rad] (0 when (4.62) holds); ``max_tilt``:
        :meth:`max_tilt` of ``w`` when the caller has it already."""
        return max(0.0, (self.max_tilt(w) if max_tilt is None else max_tilt) - self.limits.tilt_ref_max)

    # --- numeric helpers ----------------------------------------------------------------------------------
    def cold_guess(self, x0: np.ndarray) -> np.ndarray:
        """Initial guess without a previous plan: X_j = X(k) for all j, U_j = hover input, S_j = the tilt
        violation of X(k) (so that the guess satisfies the soft bounds)."""
        w = np.zeros(self.layout.n_w)
        w[self.layout.x] = x0
        w[self.layout.u] = self.u_hover
        excess = np.maximum(0.0, np.abs(np.asarray(x0)[list(TILT_STATES)]) - self.limits.tilt_ref_max)
        w[self.layout.s_tilt] = self.settings.tilt_penalty * excess
        return w

    def parameter_vector(self, x0: np.ndarray, x_ref: np.ndarray, neighbours=None) -> np.ndarray:
        """p = [X(k), Xref_0, ..., Xref_N(, q, a)] through the layout's index maps.

        ``neighbours`` (avoidance only): ``(positions, active)`` with positions (M', N+1, 3) [m] the
        neighbours' predicted positions at t_k + jT (row 0, the present, is not constrained) and active (M',)
        booleans, M' <= M (missing rows are inactive); ``None``: no neighbour is active.
        """
        lay = self.layout
        p = np.zeros(lay.n_p)
        p[:N_STATES] = x0                                   # = p[lay.p_x0], p[lay.p_ref]: the leading entries
        p[N_STATES:self._p_ref_end].reshape(-1, N_STATES)[:] = x_ref     # (checked by _check_layout)
        if neighbours is not None:
            if lay.neighbours == 0:
                raise ValueError("neighbours given, but this NMPC has no neighbour avoidance "
                                 "(NMPCSettings.avoidance is None)")
            q, active = np.asarray(neighbours[0], float), np.asarray(neighbours[1], bool)
            n, N = q.shape[0], self.horizon
            if q.shape != (n, N + 1, 3) or active.shape != (n,) or n > lay.neighbours:
                raise ValueError(f"neighbours must be (positions (M, N+1, 3) = (M, {N + 1}, 3) [m], active (M,)) "
                                 f"with M <= {lay.neighbours}, got shapes {q.shape}, {active.shape}")
            q = np.where(active[:, None, None], q, 0.0)         # inactive rows carry no (maybe NaN) data
            p[lay.p_nb[:, :n]] = q[:, 1:].transpose(1, 0, 2)
            p[lay.p_active[:n]] = active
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
    @cached_property
    def _shift_w_index(self) -> np.ndarray:
        """w[index] is w shifted by one stage: each stage-wise block's rows moved up, the last one doubled."""
        lay = self.layout
        index = np.arange(lay.n_w)
        for block in (lay.x, lay.u, lay.s):
            index[block] = shift_stages(block)
        return index

    @cached_property
    def _shift_g_index(self) -> np.ndarray:
        lay = self.layout
        index = np.arange(lay.n_g)
        for block in (lay.costate, lay.g_tilt, lay.g_dist):
            index[block] = shift_stages(block)
        return index

    @cached_property
    def _shift_stage_index(self) -> np.ndarray:
        """rows[index] are (N, ...) stage rows shifted by one stage, the last one doubled (:func:`shift_stages`)."""
        return shift_stages(np.arange(self.horizon))

    def shift_w(self, w: np.ndarray) -> np.ndarray:
        """Decision vector (or bound multipliers) shifted by one stage, last stage doubled, (4.57)-(4.59)."""
        return take_values(w, self._shift_w_index)

    def shift_lam_g(self, lam_g: np.ndarray) -> np.ndarray:
        """Constraint multipliers shifted by one stage (costates lambda_j -> lambda_{j+1}, tilt rows alike)."""
        return take_values(lam_g, self._shift_g_index)

    def shift(self, it: Iterate) -> ShiftedIterate:
        """The iterate shifted by one stage: the warm start of the next control period (its multipliers shifted
        when first read, :class:`ShiftedIterate`)."""
        return ShiftedIterate(it, self._shift_w_index, self._shift_g_index, self._shift_stage_index)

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
