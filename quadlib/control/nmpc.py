"""Multiple-shooting NMPC of thesis section 4.3, eqs. (4.33)-(4.62), with four solver backends.

The optimal control problem solved every control period k is the NLP (4.53)/(4.54):

    minimise    J_N = sum_{j=0}^{N-1} ||X_j - Xref_j||_Q^2 + ||U_j||_R^2          (4.40)-(4.42)
    subject to  X_0 - X(k) = 0                                                     (4.49), first row
                X_{j+1} - f(X_j, U_j) = 0,   j = 0..N-1                            (4.48)/(4.60)
                U_min <= U_j <= U_max,       j = 0..N-1                            (4.61)
                |phi_j|, |theta_j| <= tilt_ref_max,  j = 1..N                      (4.62)

with f the explicit-Euler discretisation (4.47) of the model (3.30) (or RK4, optional), taken from
:func:`quadlib.vehicle.model.discrete_dynamics`: the NMPC never re-derives the equations.

Layout of the NLP (built once, as CasADi SX, and checked against its own index maps):

* decision vector ``w = [X_0, U_0, X_1, U_1, ..., X_{N-1}, U_{N-1}, X_N]`` (stage-wise).  This is a
  permutation of the W of (4.44)/(4.56) (which lists all U first, then all X); the stage-wise order is the
  one FATROP and HPIPM need to see the optimal-control structure.  ``dim w = 4N + 12(N+1)`` as in 4.3.4.
* constraints ``g = [gap_0, init, gap_1, ..., gap_{N-1}]`` with ``gap_j = X_{j+1} - f(X_j, U_j)`` and
  ``init = X_0 - X(k)``: the rows of G_2 in (4.49)/(4.60), permuted so that each stage reads
  "dynamics to the next stage, then this stage's path constraints" (the block form FATROP/HPIPM accept).
  The sign convention ``x_{k+1} - f(x_k, u_k)`` is the one FATROP requires (+I on X_{j+1}).
* parameter ``p = [X(k) (12), Xref_0 (12), ..., Xref_N (12)]``: the measured/estimated state and the
  reference matrix R_X(k) of (4.38), one vector so that the solver is built once.

Choices where the thesis is silent or inconsistent (also surfaced in :class:`NMPCSettings`):

* Table 4.4 prints ``Q = diag(1,1,1,1,1,1,1,1,1,1,0)`` (11 entries for 12 states).  We read it as ones on
  the first 11 states and 0 on the yaw rate r: ``Q = diag(1, ..., 1, 0)`` with 12 entries.
* (4.42) has no terminal (Mayer) term, so X_N enters only the last gap constraint and the bounds; U_{N-1}
  is therefore driven to the smallest admissible ||U||_R (T = 0).  We keep the cost as printed.
* The input penalty ||U_j||_R^2 is on U itself (not on U - U_hover), as printed in (4.40).  Together with
  the free end state of (4.42) it makes every plan cut the thrust over the last intervals (falling costs
  little there), and the plan compensates by staying above the altitude ramp early on: the closed loop
  settles at a constant altitude offset above the reference (measured: +1.2 mm at N = 100, +2.6 cm at
  N = 40).  Kept faithful by default; ``NMPCSettings.input_reference='hover'`` penalises U - U_hover
  instead, which removes the offset (down to ~1e-5 m, the Euler-model mismatch).
* (4.51) bounds X_U(k+j) for j in [0, N].  X_0 is pinned to the feedback state by (4.49); bounding it as
  well only makes the NLP infeasible whenever a (noisy, estimated) feedback tilt exceeds the bound, so the
  tilt bounds are applied to X_1..X_N.

Backends (``NMPCSettings.backend``; all solve this same NLP, built from the same model):

* ``'ipopt'``: the thesis's interior-point solver (MUMPS), the reference.  Warm start: primal shift
  (4.57)-(4.59) plus shifted multipliers with ``warm_start_init_point`` and a small initial barrier (see
  :data:`IPOPT_WARM_OPTIONS`).
* ``'fatrop'``: the same NLP solved by FATROP (structure-exploiting interior point, Riccati-based linear
  algebra) with the stage structure given explicitly (``structure_detection='manual'``).  FATROP's
  CasADi interface takes only a primal initial guess; see :data:`FATROP_WARM_OPTIONS` for the warm solve.
* ``'rti'`` (default): real-time iteration (one SQP step per control period, Diehl et al.).  The cost is a
  linear least-squares term, so its Gauss-Newton Hessian is the exact, constant cost Hessian
  ``blockdiag(2Q, 2R, ..., 2Q, 2R, 0)``; the dynamics are linearised at the shifted previous plan and the
  QP is solved by :class:`RiccatiKernel` (``rti_qp_solver='riccati'``): a Riccati recursion over the
  stages with the active input bounds fixed by a primal-dual active-set loop (in the closed loop the
  set is almost always empty: one Riccati solve per period), the whole linearisation + solve in ONE
  C-compiled CasADi function called through CasADi's buffer interface.  QPs with an active tilt bound
  (4.62), which the Riccati solver does not handle, go to the general sparse QP solver
  ``fallback_qp_solver`` (PIQP).  The very first call (no previous plan) iterates the SQP (line search)
  to convergence, so that the real-time iterations start from a converged plan.
* ``'sqp'``: the same SQP iterated to convergence every period, with exact-Hessian (Newton) steps on the
  Riccati kernel (Gauss-Newton when a Newton step is unusable) and an exact-penalty line search: the exact
  NLP optimum (agrees with IPOPT to ~1e-8 in the closed loop).  When the Riccati solver does not apply
  (an active tilt bound) or SQP does not converge within :data:`SQP_MAX_STEPS` steps, IPOPT solves the
  NLP from the SQP iterate (``qp_stats['nlp_backups']``), so a success is always a converged solution.

Profile of the previous RTI (N = 100, PIQP): ~6 ms per period, of which the QP solver ~5 ms, building the
sparse Jacobian and converting it between NumPy and CasADi ~0.5 ms, the Jacobian evaluation itself
~0.07 ms.  CasADi's HPIPM interface was no faster (it bounds every variable with +-1e8, allocates per call,
takes no dual warm start: 15-30 iterations of ~0.4 ms).  The Riccati kernel exploits what the generic
solvers cannot: A_j has 38 and B_j 6 nonzeros out of 144 and 48, Q and R are diagonal, and no input
bound is active, so one solve is one backward and one forward sweep (~5 000 scalar operations per stage,
compiled in ~2 s once, cached); passing buffers instead of arrays removes the conversion cost.

Performance (N = 100, chapter-4 closed loop, this 2-core machine, ``python -m quadlib bench``; ratios of
medians measured in one process): IPOPT ~11 ms (3.7 iterations), FATROP ~5 ms (3 iterations, 2.2x),
RTI ~0.3 ms (35x, RMS closed-loop position difference from IPOPT 2e-5 m), SQP ~1 ms (3 Newton steps,
12x, 1e-10 m).  Default backend: ``'rti'``, the fastest backend whose closed loop reproduces IPOPT's
(2e-5 m RMS on the chapter-4 loop, 2e-3 m in the EKF formation, both under the 1 cm criterion); the
thesis's IPOPT stays one parameter away (``backend='ipopt'``; the reproduction notebooks pin it), the
exact ``'sqp'`` too.  Code generation is used only for the small kernels (Riccati solve, merit
function; :func:`compile_function`), never for the whole NLP (JIT-compiling the N = 100 NLP with
``gcc -O1`` ran for more than 11 minutes); without a C compiler the kernels run in CasADi's virtual
machine (~2 ms per RTI step, same numbers).  No solver threads are configured (CasADi's bundled
OpenBLAS/MUMPS use at most the 2 available cores; ``map`` over the stages stays serial: a stage costs
~2 microseconds, less than a thread hand-off).

Failure handling: a failed solve (solver reports failure, raises, or returns non-finite numbers; or a
non-finite feedback state) never applies its result.  The controller applies the first control of the
previous plan shifted by one step (4.58)-(4.59) (or, with no plan yet, the hover thrust clipped to the
bounds), marks ``success=False, fallback=True`` and counts the event in :attr:`NMPC.counters`.
"""
from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from quadlib.core.validate import finite_array, positive, positive_int, psd_matrix, spd_matrix
from quadlib.vehicle.model import N_INPUTS, N_STATES, State, discrete_dynamics, hover_input
from quadlib.vehicle.params import InputLimits, QuadParams

#: Solver backends (see the module docstring).
BACKENDS = ("ipopt", "fatrop", "rti", "sqp")
INTEGRATORS = ("euler", "rk4")
#: What the input weight R of (4.40) is measured from (see NMPCSettings.input_reference).
INPUT_REFERENCES = ("zero", "hover")
#: General sparse QP solvers (CasADi ``conic`` plugins) usable by the RTI/SQP backends.
CONIC_QP_SOLVERS = ("hpipm", "osqp", "qrqp", "piqp", "proxqp")
#: QP solvers of the RTI/SQP backends: ``'riccati'`` (:class:`RiccatiKernel`, structure-exploiting) or a
#: general CasADi ``conic`` plugin.
RTI_QP_SOLVERS = ("riccati",) + CONIC_QP_SOLVERS
#: Thesis Table 4.4 weights, 12-entry reading of the printed diag(1,...,1,0) (see module docstring).
Q_TABLE_4_4 = (1.0,) * 11 + (0.0,)
R_TABLE_4_4 = (1.0, 1.0, 1.0, 1.0)
#: Bounded (tilt) states of (4.62).
TILT_STATES = (State.PHI, State.THETA)

_COMMON_SOLVER_OPTIONS = {"print_time": False, "error_on_fail": False}
#: IPOPT options for a cold solve (thesis solver, quiet).
IPOPT_COLD_OPTIONS = {"print_level": 0, "sb": "yes"}
#: IPOPT options added for warm-started solves: start from the shifted primal-dual point with a small
#: barrier parameter and tight bound pushes (measured: ~3-5 iterations instead of ~14 at N = 100).
IPOPT_WARM_OPTIONS = {"warm_start_init_point": "yes", "mu_init": 1e-6, "warm_start_bound_push": 1e-6,
                      "warm_start_mult_bound_push": 1e-6, "warm_start_slack_bound_push": 1e-6}
#: FATROP options added for warm-started solves.  FATROP takes no dual guess through CasADi, so its bound
#: multipliers start far from the (mostly inactive) optimum and the fraction-to-boundary rule limits how
#: fast they can shrink; starting the barrier at (almost) zero and pushing the shifted primal guess only
#: 1e-10 into the bounds lets the warm solve converge in 3 iterations instead of 9 (measured at N = 100 on
#: the chapter-4 closed loop: first control within 3e-9 of IPOPT's).  A warm solve that fails is retried
#: once with the cold options (robust barrier) before it counts as a failure.
FATROP_WARM_OPTIONS = {"mu_init": 1e-16, "bound_push": 1e-10, "bound_frac": 1e-10}


def available_backends() -> tuple[str, ...]:
    """Backends usable with the installed CasADi (RTI/SQP need no plugin: their Riccati QP is built here)."""
    return tuple(b for b in BACKENDS if b in ("rti", "sqp") or ca.has_nlpsol(b))


def available_rti_qp_solvers() -> tuple[str, ...]:
    """QP solvers of :data:`RTI_QP_SOLVERS` usable with the installed CasADi."""
    return tuple(q for q in RTI_QP_SOLVERS if q == "riccati" or ca.has_conic(q))


@dataclass(frozen=True)
class NMPCSettings:
    """Settings of the NMPC of section 4.3 (defaults: thesis Table 4.4).

    Attributes
    ----------
    dt : sampling time T of (4.47) = length of one shooting interval [s] (Table 4.4: 0.05 s)
    horizon : number of shooting intervals N (Table 4.4: 100, i.e. a 5 s prediction horizon)
    Q : the 12 diagonal entries of the state weight of (4.40)-(4.41), order of (3.24), units
        [1/unit(state)^2].  Default: Table 4.4's ``diag(1,...,1,0)`` printed with 11 entries for 12 states,
        read as ones on x..q and 0 on the yaw rate r.  Must be >= 0 (positive semi-definite).
    R : the 4 diagonal entries of the input weight of (4.40), [1/N^2, 1/(N m)^2 x3]; must be > 0
        (positive definite).  Table 4.4: ``diag(1,1,1,1)``.
    integrator : prediction model ``'euler'`` (thesis eq. 4.47) or ``'rk4'`` (one RK4 step per interval)
    backend : ``'ipopt'`` (thesis), ``'fatrop'`` (same NLP, structure-exploiting interior point),
        ``'rti'`` (default: real-time iteration, one Gauss-Newton SQP step per control period; the fastest
        backend whose closed loop reproduces IPOPT's, see the module docstring) or ``'sqp'`` (the same SQP
        iterated to convergence: exact-Hessian Newton steps, the exact NLP optimum)
    max_iter : iteration limit of the NLP solver (default 200; IPOPT's own default is 3000, but a
        real-time controller prefers a counted fallback to a long solve); for ``'rti'`` the limit of SQP
        steps of the first (initialising) call, later calls take exactly one step; for ``'sqp'`` the limit
        of SQP steps of every call
    tol : convergence tolerance of the NLP solver (IPOPT ``tol``, FATROP ``tolerance``); for ``'rti'`` /
        ``'sqp'`` the relative step-size tolerance ||dw||_inf <= tol (1 + ||w||_inf) that ends the SQP
        iterations (initialising call of ``'rti'``, every call of ``'sqp'``)
    warm_start : initialise each solve from the previous plan shifted by one step (4.57)-(4.59), with
        multipliers (and, RTI/SQP, the active set) where the backend takes them; ``False`` solves every
        problem from the cold guess
    rti_qp_solver : QP solver of ``'rti'``/``'sqp'``: ``'riccati'`` (default; :class:`RiccatiKernel`,
        Riccati recursion with an active set on the input bounds) or a CasADi ``conic`` plugin of
        :data:`CONIC_QP_SOLVERS` (Gauss-Newton Hessian)
    fallback_qp_solver : ``conic`` plugin that solves the QP when the Riccati solver cannot (a tilt bound
        (4.62) is active, or the active set does not settle in :data:`AS_MAX_SOLVES` solves)
    jit : C-compile the Riccati solver (once, cached, see :func:`compile_function`); without a compiler it
        runs, slower, in CasADi's virtual machine with the same results
    input_reference : what the input term of (4.40) penalises: ``'zero'`` = ||U||_R^2 as printed (thesis;
        with the free end state it leaves a small constant altitude offset, see the module docstring), or
        ``'hover'`` = ||U - U_hover||_R^2 with U_hover = [m g, 0, 0, 0] (not in the thesis; removes it)
    """

    dt: float = 0.05
    horizon: int = 100
    Q: tuple[float, ...] = Q_TABLE_4_4
    R: tuple[float, ...] = R_TABLE_4_4
    integrator: str = "euler"
    backend: str = "rti"
    max_iter: int = 200
    tol: float = 1e-8
    warm_start: bool = True
    rti_qp_solver: str = "riccati"
    input_reference: str = "zero"
    fallback_qp_solver: str = "piqp"
    jit: bool = True

    def __post_init__(self) -> None:
        positive("NMPCSettings.dt", self.dt)
        positive_int("NMPCSettings.horizon", self.horizon)
        object.__setattr__(self, "Q", _diagonal("NMPCSettings.Q", self.Q, N_STATES, definite=False))
        object.__setattr__(self, "R", _diagonal("NMPCSettings.R", self.R, N_INPUTS, definite=True))
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"NMPCSettings.integrator must be one of {list(INTEGRATORS)}, got {self.integrator!r}")
        available = available_backends()
        if self.backend not in BACKENDS:
            raise ValueError(f"NMPCSettings.backend must be one of {list(BACKENDS)} (available in this CasADi "
                             f"{ca.__version__}: {list(available)}), got {self.backend!r}")
        if self.backend not in available:
            raise ValueError(f"NMPCSettings.backend={self.backend!r} is not available in the installed CasADi "
                             f"{ca.__version__}; available backends: {list(available)}")
        positive_int("NMPCSettings.max_iter", self.max_iter)
        positive("NMPCSettings.tol", self.tol)
        if not isinstance(self.warm_start, bool):
            raise ValueError(f"NMPCSettings.warm_start must be a bool, got {self.warm_start!r}")
        if self.rti_qp_solver not in RTI_QP_SOLVERS:
            raise ValueError(f"NMPCSettings.rti_qp_solver must be one of {list(RTI_QP_SOLVERS)} (available: "
                             f"{list(available_rti_qp_solvers())}), got {self.rti_qp_solver!r}")
        if self.input_reference not in INPUT_REFERENCES:
            raise ValueError(f"NMPCSettings.input_reference must be one of {list(INPUT_REFERENCES)}, "
                             f"got {self.input_reference!r}")
        if self.fallback_qp_solver not in CONIC_QP_SOLVERS:
            raise ValueError(f"NMPCSettings.fallback_qp_solver must be one of {list(CONIC_QP_SOLVERS)}, "
                             f"got {self.fallback_qp_solver!r}")
        if not isinstance(self.jit, bool):
            raise ValueError(f"NMPCSettings.jit must be a bool, got {self.jit!r}")
        if self.backend in ("rti", "sqp"):
            for name in ("rti_qp_solver", "fallback_qp_solver"):
                q = getattr(self, name)
                if q != "riccati" and not ca.has_conic(q):
                    raise ValueError(f"NMPCSettings.{name}={q!r} is not available in the installed CasADi; "
                                     f"available: {list(available_rti_qp_solvers())}")

    @property
    def horizon_s(self) -> float:
        """Prediction horizon length N T [s] (Table 4.4: 5 s)."""
        return self.horizon * self.dt


def _diagonal(name: str, value: Any, n: int, definite: bool) -> tuple[float, ...]:
    """Validate ``n`` diagonal weight entries (PSD or PD) and return them as a tuple of floats."""
    arr = np.asarray(value, dtype=float) if np.ndim(value) else np.asarray([value], dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"{name} must be the {n} diagonal entries of a weight matrix, got shape {arr.shape}")
    (spd_matrix if definite else psd_matrix)(name, arr, n)
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class NLPLayout:
    """Index maps of the multiple-shooting NLP, built once with the NLP (see the module docstring).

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


@dataclass
class NMPCSolution:
    """Result of one NMPC solve.

    Attributes
    ----------
    u : (4,) control to apply now, U(k) of (4.34) [N, N m, N m, N m] (clipped to the bounds (4.61))
    U : (N, 4) planned controls P_U(k) of (4.34), rows = time
    X : (N+1, 12) predicted states P_X(k) of (4.36), transposed to rows = time
    success : the solver converged (RTI: the QP was solved; SQP: the steps converged) with finite numbers
    status : solver status string from the solver's own statistics (e.g. IPOPT ``'Solve_Succeeded'``;
        RTI/SQP ``'QP solved (riccati)'``, ``'<status> (piqp fallback)'``, ``'<status> (ipopt backup)'``), or
        ``'non-finite feedback state'`` / ``'solver exception'`` for failures detected before/around the call
    iterations : NLP iterations (RTI/SQP: SQP steps, plus the backup solver's iterations if it ran)
    solve_time : wall time of the whole :meth:`NMPC.solve` call [s] (``time.perf_counter``; checks, warm
        start, solver(s), result -- the same measure for every backend)
    cost : optimal J_N of (4.42) (NaN when the solve failed)
    fallback : the returned plan is the shifted previous plan (or hover), not a new solution
    qp_iterations : RTI/SQP only: QP solves summed over the SQP steps (Riccati solves of the active-set
        loop, or the general QP solver's iterations)
    detail : what the fallback did, or the exception message (empty for a normal solve)
    """

    u: np.ndarray
    U: np.ndarray
    X: np.ndarray
    success: bool
    status: str
    iterations: int
    solve_time: float
    cost: float
    fallback: bool = False
    qp_iterations: int | None = None
    detail: str = ""


def shift_stages(values: np.ndarray) -> np.ndarray:
    """Shift a stage-wise array (rows = time) by one step, doubling the last row, (4.58)-(4.59)."""
    values = np.asarray(values)
    return np.concatenate([values[1:], values[-1:]], axis=0)


class NMPC:
    """The multiple-shooting NMPC (4.44)-(4.62), built once; :meth:`solve` per control period.

    Parameters
    ----------
    settings : :class:`NMPCSettings`
    params : model parameters of the prediction model (3.30)
    limits : input bounds (4.61) and the tilt bound of (4.62)
    """

    def __init__(self, settings: NMPCSettings = NMPCSettings(), params: QuadParams = QuadParams(),
                 limits: InputLimits = InputLimits()) -> None:
        if not isinstance(settings, NMPCSettings):
            raise ValueError(f"settings must be an NMPCSettings, got {type(settings).__name__}")
        self.settings = settings
        self.params = params
        self.limits = limits
        self.f_d = discrete_dynamics(params, settings.dt, settings.integrator, 1)
        self._build_nlp()
        self._build_bounds()
        self._build_solvers()
        self.counters = {"nmpc_failures": 0, "nmpc_fallbacks": 0}
        #: NLP backends: warm solves retried with the cold options (FATROP only).
        self.nlp_stats = {"warm_retries": 0}
        self.reset()

    # ---------------------------------------------------------------------------------------------
    # construction
    # ---------------------------------------------------------------------------------------------
    def _build_nlp(self) -> None:
        s = self.settings
        N, nx, nu = s.horizon, N_STATES, N_INPUTS
        X = [ca.SX.sym(f"X{j}", nx) for j in range(N + 1)]
        U = [ca.SX.sym(f"U{j}", nu) for j in range(N)]
        p = ca.SX.sym("p", nx * (N + 2))
        x_k = p[:nx]
        x_ref = ca.reshape(p[nx:], nx, N + 1)  # column j = Xref_j (column-major reshape of the stacked rows)
        Qm, Rm = ca.diag(ca.DM(s.Q)), ca.diag(ca.DM(s.R))
        u_ref = ca.DM(self._input_reference())

        w_parts: list[ca.SX] = []
        g_parts: list[ca.SX] = []
        ix = np.empty((N + 1, nx), dtype=int)
        iu = np.empty((N, nu), dtype=int)
        g_gap = np.empty((N, nx), dtype=int)
        g_init = None
        n_w = n_g = 0
        cost = 0
        for j in range(N):
            w_parts += [X[j], U[j]]
            ix[j] = n_w + np.arange(nx)
            iu[j] = n_w + nx + np.arange(nu)
            n_w += nx + nu
            e = X[j] - x_ref[:, j]
            du = U[j] - u_ref                                                 # u_ref = 0 in (4.40)
            cost += ca.bilin(Qm, e, e) + ca.bilin(Rm, du, du)                 # (4.40)-(4.42)
            g_parts.append(X[j + 1] - self.f_d(X[j], U[j]))                  # (4.48), FATROP sign
            g_gap[j] = n_g + np.arange(nx)
            n_g += nx
            if j == 0:
                g_parts.append(X[0] - x_k)                                    # (4.49) first row
                g_init = n_g + np.arange(nx)
                n_g += nx
        w_parts.append(X[N])
        ix[N] = n_w + np.arange(nx)
        n_w += nx

        w = ca.vertcat(*w_parts)
        g = ca.vertcat(*g_parts)
        layout = NLPLayout(x=ix, u=iu, g_init=g_init, g_gap=g_gap, p_x0=np.arange(nx),
                           p_ref=nx + np.arange(nx * (N + 1)).reshape(N + 1, nx))
        # --- size and index-map checks (no blind slicing) --------------------------------------
        expected_w = nu * N + nx * (N + 1)                                    # dimension stated in 4.3.4
        _check_size("decision vector w", w.shape, (expected_w, 1))
        _check_size("constraints g", g.shape, (nx * (N + 1), 1))
        _check_size("parameters p", p.shape, (nx * (N + 2), 1))
        _check_size("layout n_w", (layout.n_w,), (expected_w,))
        _check_size("layout n_g", (layout.n_g,), (g.shape[0],))
        probe = ca.Function("probe", [w], [ca.vertcat(*X), ca.vertcat(*U)])
        xs, us = (np.asarray(v).ravel() for v in probe(np.arange(expected_w, dtype=float)))
        if not (np.array_equal(xs, ix.ravel()) and np.array_equal(us, iu.ravel())):
            raise AssertionError("NMPC layout: index maps of X/U do not match the decision vector")
        probe_p = ca.Function("probe_p", [p], [x_k, ca.vec(x_ref)])
        pk, pr = (np.asarray(v).ravel() for v in probe_p(np.arange(p.shape[0], dtype=float)))
        if not (np.array_equal(pk, layout.p_x0) and np.array_equal(pr, layout.p_ref.ravel())):
            raise AssertionError("NMPC layout: index maps of the parameter vector do not match p")
        jac = ca.Function("jac_probe", [w, p], [ca.jacobian(g, w)])(np.zeros(expected_w), np.zeros(p.shape[0]))
        jac = np.asarray(ca.DM(jac).full())
        eye = np.eye(nx)
        ok = np.array_equal(jac[np.ix_(g_init, ix[0])], eye)
        ok &= all(np.array_equal(jac[np.ix_(g_gap[j], ix[j + 1])], eye) for j in range(N))
        if not ok:
            raise AssertionError("NMPC layout: constraint rows do not have +I on the states they close")

        self.layout = layout
        self._w_sym, self._p_sym, self._g_sym, self._f_sym = w, p, g, cost
        self.nlp = {"x": w, "p": p, "f": cost, "g": g}
        self._cost_fn = ca.Function("J_N", [w, p], [cost], ["w", "p"], ["J"])
        self._g_fn = ca.Function("G", [w, p], [g], ["w", "p"], ["g"])

    def _input_reference(self) -> np.ndarray:
        """The input the R-term of (4.40) pulls towards: 0 (thesis) or the hover input (T = m g)."""
        if self.settings.input_reference == "hover":
            return hover_input(self.params)
        return np.zeros(N_INPUTS)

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
            _check_size(name, arr.shape, (n,))
        self.u_hover = np.clip(hover_input(self.params), lim.u_min, lim.u_max)

    def _build_solvers(self) -> None:
        s, lay = self.settings, self.layout
        self._solver_warm = None
        if s.backend == "ipopt":
            cold = {**IPOPT_COLD_OPTIONS, "max_iter": s.max_iter, "tol": s.tol}
            self._solver_cold = ca.nlpsol("nmpc_ipopt", "ipopt", self.nlp,
                                          {**_COMMON_SOLVER_OPTIONS, "ipopt": cold})
            if s.warm_start:
                self._solver_warm = ca.nlpsol("nmpc_ipopt_warm", "ipopt", self.nlp,
                                              {**_COMMON_SOLVER_OPTIONS, "ipopt": {**cold, **IPOPT_WARM_OPTIONS}})
        elif s.backend == "fatrop":
            cold = {"print_level": 0, "max_iter": s.max_iter, "tolerance": s.tol}
            base = {**_COMMON_SOLVER_OPTIONS, "structure_detection": "manual", **lay.stage_sizes}
            self._solver_cold = ca.nlpsol("nmpc_fatrop", "fatrop", self.nlp, {**base, "fatrop": cold})
            if s.warm_start:
                self._solver_warm = ca.nlpsol("nmpc_fatrop_warm", "fatrop", self.nlp,
                                              {**base, "fatrop": {**cold, **FATROP_WARM_OPTIONS}})
        else:
            self._build_rti()
        for solver in (self._solver_cold, self._solver_warm):
            if solver is None or s.backend in ("rti", "sqp"):
                continue
            for name, n in (("x0", lay.n_w), ("lbx", lay.n_w), ("ubx", lay.n_w), ("p", lay.n_p),
                            ("lbg", lay.n_g), ("ubg", lay.n_g), ("lam_x0", lay.n_w), ("lam_g0", lay.n_g)):
                _check_size(f"{solver.name()} input {name}", (solver.numel_in(name),), (n,))

    def _build_rti(self) -> None:
        """SQP pieces: the Riccati QP kernel and/or the general sparse QP (Gauss-Newton Hessian).

        The general QP (constant cost Hessian, linearised constraints) is always built: it is the QP of
        ``rti_qp_solver`` when that is a ``conic`` plugin, and the fallback of the Riccati solver otherwise.
        """
        s, lay = self.settings, self.layout
        w, p, g, f = self._w_sym, self._p_sym, self._g_sym, self._f_sym
        H = ca.hessian(f, w)[0]
        if ca.depends_on(H, ca.vertcat(w, p)):
            raise AssertionError("RTI: the cost Hessian must be constant (linear least-squares cost (4.40))")
        H = ca.DM(ca.evalf(H))
        c = ca.substitute(ca.gradient(f, w), w, ca.DM.zeros(lay.n_w))  # f = 1/2 w'Hw + c(p)'w + const
        J = ca.jacobian(g, w)
        self._rti_lin = ca.Function("rti_lin", [w, p], [g, J, c], ["w", "p"], ["g", "J", "c"])
        self._rti_H = H
        conic = s.rti_qp_solver if s.rti_qp_solver != "riccati" else s.fallback_qp_solver
        qp_opts = dict(_COMMON_SOLVER_OPTIONS)
        qp_opts.update(_rti_qp_options(conic, lay))
        self._qp = ca.conic("nmpc_rti_qp", conic, {"h": H.sparsity(), "a": J.sparsity()}, qp_opts)
        self._solver_cold = self._qp
        _check_size("RTI QP h", (self._qp.size1_in("h"), self._qp.size2_in("h")), (lay.n_w, lay.n_w))
        _check_size("RTI QP a", (self._qp.size1_in("a"), self._qp.size2_in("a")), (lay.n_g, lay.n_w))
        self.kernel: RiccatiKernel | None = None
        if s.rti_qp_solver == "riccati":
            exact = s.backend == "sqp"
            self.kernel = RiccatiKernel(self.f_d, s.Q, s.R, self._input_reference(), s.horizon, exact, s.jit,
                                        "nmpc_riccati_" + ("newton" if exact else "gn"))
            N = s.horizon
            self._u_lo = np.tile(self.limits.u_min, (N, 1))
            self._u_hi = np.tile(self.limits.u_max, (N, 1))
            self._tilt_index = lay.x[1:][:, list(TILT_STATES)].ravel()
        #: Merit function of the line search of the converging SQP iterations.
        self.merit = MeritFunction(self.f_d, s.Q, s.R, self._input_reference(), s.horizon, s.jit)
        #: QP statistics of the run: Riccati solves, general-QP fallbacks, rejected Newton steps, line-search
        #: backtracking steps.
        self.qp_stats = {"riccati_solves": 0, "conic_fallbacks": 0, "newton_steps_rejected": 0, "backtracks": 0,
                         "nlp_backups": 0}
        self._backup = None

    # ---------------------------------------------------------------------------------------------
    # warm start bookkeeping
    # ---------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous plan (warm start) and zero the counters."""
        self._plan_w: np.ndarray | None = None      # last accepted (or shifted) plan, decision vector
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._active: np.ndarray | None = None      # RTI/SQP: active input bounds (N, 4): -1 lower, +1 upper
        self._costate: np.ndarray | None = None     # RTI/SQP: costates lambda_0..lambda_N (N+1, 12)
        for key in self.counters:
            self.counters[key] = 0
        for stats in (getattr(self, "qp_stats", {}), getattr(self, "nlp_stats", {})):
            for key in stats:
                stats[key] = 0

    def _shift_w(self, w: np.ndarray) -> np.ndarray:
        """Decision vector shifted by one stage, last state and control doubled, (4.57)-(4.59)."""
        lay = self.layout
        out = np.array(w, dtype=float, copy=True)
        out[lay.x] = shift_stages(w[lay.x])
        out[lay.u] = shift_stages(w[lay.u])
        return out

    def _shift_lam_x(self, lam_x: np.ndarray) -> np.ndarray:
        return self._shift_w(lam_x)

    def _shift_lam_g(self, lam_g: np.ndarray) -> np.ndarray:
        rows = self.layout.costate
        out = np.array(lam_g, dtype=float, copy=True)
        out[rows] = shift_stages(lam_g[rows])
        return out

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
        """(X (N+1, 12), U (N, 4)) of a decision vector."""
        w = np.asarray(w, dtype=float).ravel()
        return w[self.layout.x], w[self.layout.u]

    def constraint_values(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """g(w, p) of the NLP (for diagnostics and tests)."""
        return np.asarray(self._g_fn(w, p)).ravel()

    def cost(self, w: np.ndarray, p: np.ndarray) -> float:
        """J_N(w; p) of (4.42)."""
        return float(self._cost_fn(w, p))

    # ---------------------------------------------------------------------------------------------
    # solve
    # ---------------------------------------------------------------------------------------------
    def solve(self, x0, x_ref) -> NMPCSolution:
        """Solve the NLP (4.53) for feedback state ``x0`` (12,) and reference ``x_ref`` (N+1, 12).

        ``x_ref`` row j is X^ref(k+j) of (4.38).  A non-finite ``x0`` is treated as a solver failure
        (fallback, counted); a wrongly shaped or non-finite reference raises ``ValueError``.  The reported
        ``solve_time`` is the wall time of this whole call (checks, warm start, solver, result), the same
        measure for every backend.
        """
        t_start = time.perf_counter()
        N = self.settings.horizon
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (N_STATES,):
            raise ValueError(f"x0 must have shape ({N_STATES},) (state of eq. 3.24), got shape {x0.shape}")
        x_ref = finite_array("x_ref", x_ref)
        if x_ref.shape != (N + 1, N_STATES):
            raise ValueError(f"x_ref must have shape (N+1, 12) = ({N + 1}, {N_STATES}) (reference matrix R_X(k) "
                             f"of (4.38), rows = time), got shape {x_ref.shape}")
        shifted = None if self._plan_w is None else self._shift_w(self._plan_w)
        if not np.all(np.isfinite(x0)):
            return self._fallback(shifted, x0, "non-finite feedback state", 0, t_start)
        p = self.parameter_vector(x0, x_ref)
        if self.settings.backend in ("rti", "sqp"):
            return self._solve_sqp(x0, p, shifted, t_start)
        return self._solve_nlp(x0, p, shifted, t_start)

    def _solve_nlp(self, x0: np.ndarray, p: np.ndarray, shifted: np.ndarray | None, t_start: float) -> NMPCSolution:
        warm = self.settings.warm_start and shifted is not None
        args = dict(p=p, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg)
        if warm:
            solver = self._solver_warm
            args["x0"] = shifted
            args["lam_x0"] = self._shift_lam_x(self._lam_x)
            args["lam_g0"] = self._shift_lam_g(self._lam_g)
        else:
            solver = self._solver_cold
            args["x0"] = self.cold_guess(x0)
        try:
            sol = solver(**args)
            error = None
        except RuntimeError as exc:  # CasADi raises on evaluation errors (e.g. NaN in a function)
            sol, error = None, exc
        if (warm and self.settings.backend == "fatrop"
                and (error is not None or not bool(solver.stats().get("success", False)))):
            self.nlp_stats["warm_retries"] += 1          # robust retry: cold barrier from the shifted plan
            solver = self._solver_cold
            try:
                sol, error = solver(**args), None
            except RuntimeError as exc:
                sol, error = None, exc
        if error is not None:
            return self._fallback(shifted, x0, "solver exception", 0, t_start, detail=str(error))
        stats = solver.stats()
        status = _status_string(stats)
        iterations = int(stats.get("iter_count", -1))
        w = np.asarray(sol["x"]).ravel()
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        cost = float(sol["f"])
        finite = np.all(np.isfinite(w)) and np.all(np.isfinite(lam_x)) and np.all(np.isfinite(lam_g))
        if not (bool(stats.get("success", False)) and finite and math.isfinite(cost)):
            return self._fallback(shifted, x0, status, iterations, t_start)
        self._plan_w, self._lam_x, self._lam_g = w, lam_x, lam_g
        return self._solution(w, True, status, iterations, t_start, cost)

    # --- RTI / SQP --------------------------------------------------------------------------------
    def _solve_sqp(self, x0: np.ndarray, p: np.ndarray, shifted: np.ndarray | None, t_start: float) -> NMPCSolution:
        """SQP iterations on the NLP from the shifted plan (or the cold guess).

        ``'rti'``: one Gauss-Newton step per call, the QP solved by the Riccati solver (or the general QP
        solver when a tilt bound is active).  The first call, and every call without warm start, iterates
        the Gauss-Newton SQP (line search) to convergence, at most ``max_iter`` steps.

        ``'sqp'``: exact-Hessian Newton steps (Gauss-Newton whenever a Newton step is not a descent
        direction or does not contract), line search on an exact-penalty merit function, until the step is
        below ``tol``.  Whenever the Riccati solver does not apply (an active tilt bound) or the iterations
        do not converge within ``min(max_iter, SQP_MAX_STEPS)`` steps, the NLP is solved by the backup
        interior-point solver (IPOPT, warm-started from the SQP iterate), so a reported success is always
        a converged NLP solution; the backup failing too is a failure (fallback, counted).
        """
        s = self.settings
        N = s.horizon
        initialising = shifted is None or not s.warm_start
        exact = s.backend == "sqp"
        converge = initialising or exact
        max_steps = min(s.max_iter, SQP_MAX_STEPS) if converge else 1
        if initialising:
            w = self.cold_guess(x0)
            active, costate = np.zeros((N, N_INPUTS), dtype=np.int8), np.zeros((N + 1, N_STATES))
        else:
            w = shifted
            active = shift_stages(self._active) if self._active is not None else np.zeros((N, N_INPUTS), np.int8)
            costate = shift_stages(self._costate) if self._costate is not None else np.zeros((N + 1, N_STATES))
        newton = exact
        self.merit.p[:] = p
        qp_iter, status, cost, converged, prev_step = 0, "not run", float("nan"), False, math.inf
        step, mu, ok, lam_x = 0, 0.0, False, None
        try:
            for step in range(1, max_steps + 1):
                ok, w_new, active_new, costate_new, lam_x, n_qp, status, cost = self._qp_step(
                    w, p, active, costate, newton, allow_conic=not exact)
                qp_iter += n_qp
                if not ok:
                    break
                dw = w_new - w
                w_scale = 1.0 + float(np.max(np.abs(w)))
                step_norm = float(np.max(np.abs(dw)))
                alpha = 1.0
                if converge and step_norm > LS_FULL_STEP * w_scale:
                    # line search on the exact penalty J_N + mu ||g||_1 (Nocedal & Wright 18.3)
                    J0, g0, dJ = self.merit(w, dw)
                    mu = max(mu, 1.1 * float(np.max(np.abs(costate_new))) + 1e-8)
                    slope = dJ - mu * g0
                    if newton and not slope < 0.0:       # Newton direction not a descent direction
                        newton = False
                        self.qp_stats["newton_steps_rejected"] += 1
                        continue
                    phi0 = J0 + mu * g0
                    while True:
                        Jt, gt, _ = self.merit(w + alpha * dw)
                        if Jt + mu * gt <= phi0 + LS_ARMIJO * alpha * min(slope, 0.0) or alpha <= LS_ALPHA_MIN:
                            break
                        alpha *= 0.5
                        self.qp_stats["backtracks"] += 1
                    if alpha < 1.0:
                        cost = Jt
                if alpha == 1.0:
                    w, costate = w_new, costate_new
                else:
                    w, costate = w + alpha * dw, costate + alpha * (costate_new - costate)
                active = active_new
                if newton and step_norm > prev_step:        # no contraction: plain Gauss-Newton from here
                    newton = False
                    self.qp_stats["newton_steps_rejected"] += 1
                prev_step = step_norm
                if converge and alpha == 1.0 and step_norm <= s.tol * w_scale:
                    converged = True
                    break
            error = None
        except RuntimeError as exc:
            ok, error = False, exc
        if converge and not converged:
            # exactness first: the backup interior-point solver, warm-started from the SQP iterate
            ok, w, active, costate, lam_x, n_it, status, cost = self._backup_solve(w, p, costate, lam_x, step > 1)
            step += n_it
            if not ok:
                return self._fallback(shifted, x0, status, step, t_start, qp_iter)
        elif error is not None:
            return self._fallback(shifted, x0, "QP solver exception", 0, t_start, detail=str(error))
        elif not ok:
            return self._fallback(shifted, x0, status, step, t_start, qp_iter)
        self._plan_w, self._active, self._costate = w, active, costate
        self._lam_x = lam_x if lam_x is not None else np.zeros(self.layout.n_w)
        self._lam_g = self._costate_to_lam_g(costate)
        if not math.isfinite(cost):
            cost = self.cost(w, p)
        return self._solution(w, True, status, step, t_start, cost, qp_iterations=qp_iter)

    def _backup_solve(self, w: np.ndarray, p: np.ndarray, costate: np.ndarray, lam_x: np.ndarray | None,
                      warm: bool):
        """Solve the NLP with IPOPT from ``w`` (built on first use); same return tuple as :meth:`_qp_step`."""
        s, lay = self.settings, self.layout
        self.qp_stats["nlp_backups"] += 1
        if self._backup is None:
            cold = {**IPOPT_COLD_OPTIONS, "max_iter": s.max_iter, "tol": s.tol}
            self._backup = (ca.nlpsol("nmpc_backup", "ipopt", self.nlp, {**_COMMON_SOLVER_OPTIONS, "ipopt": cold}),
                            ca.nlpsol("nmpc_backup_warm", "ipopt", self.nlp,
                                      {**_COMMON_SOLVER_OPTIONS, "ipopt": {**cold, **IPOPT_WARM_OPTIONS}}))
        solver = self._backup[1 if warm else 0]
        args = dict(x0=w, p=p, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg)
        if warm:
            args.update(lam_x0=lam_x if lam_x is not None else np.zeros(lay.n_w),
                        lam_g0=self._costate_to_lam_g(costate))
        try:
            sol = solver(**args)
        except RuntimeError as exc:
            return False, w, None, costate, lam_x, 0, f"backup solver exception: {exc}", float("nan")
        stats = solver.stats()
        w_new = np.asarray(sol["x"]).ravel()
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w_new)) and np.all(np.isfinite(lam_g)))
        status = f"{_status_string(stats)} (ipopt backup)"
        active = self._active_from_multipliers(w_new, lam_x)
        return (ok, w_new, active, -lam_g[lay.costate], lam_x, int(stats.get("iter_count", 0)), status,
                float(sol["f"]))

    def _active_from_multipliers(self, w: np.ndarray, lam_x: np.ndarray) -> np.ndarray:
        """Active input bounds (N, 4) from bound multipliers (CasADi sign) of a solution ``w``."""
        lam_u, U = lam_x[self.layout.u], w[self.layout.u]
        lo = (lam_u < -AS_TOL) & (U <= self.limits.u_min + 1e-6)
        hi = (lam_u > AS_TOL) & (U >= self.limits.u_max - 1e-6)
        return np.where(lo, -1, np.where(hi, 1, 0)).astype(np.int8)

    def _costate_to_lam_g(self, costate: np.ndarray) -> np.ndarray:
        """NLP multipliers of g (CasADi sign) from costates: lam(init) = -lambda_0, lam(gap_j) = -lambda_{j+1}."""
        lam_g = np.empty(self.layout.n_g)
        lam_g[self.layout.costate] = -costate
        return lam_g

    def _qp_step(self, w: np.ndarray, p: np.ndarray, active: np.ndarray, costate: np.ndarray, newton: bool,
                 allow_conic: bool = True):
        """One SQP step: solve the QP at ``w`` (Riccati with active set, else the general QP solver).

        Returns ``(ok, w_new, active, costate, lam_x, n_qp, status, cost)``; ``cost`` is NaN when not known.
        With ``allow_conic=False`` a QP the Riccati solver cannot handle returns ``ok=False`` instead.
        """
        k = self.kernel
        if k is None:
            return self._conic_step(w, p, self.settings.rti_qp_solver)
        lay, N, lim = self.layout, self.settings.horizon, self.limits
        nz = (N_STATES + N_INPUTS) * N
        k.w[:] = w
        k.p[:] = p
        U = k.w[:nz].reshape(N, N_STATES + N_INPUTS)[:, N_STATES:]          # a view (stage-wise layout)
        use_newton = newton and k.exact_hessian
        if k.exact_hessian:
            k.lam[:] = costate[1:] if use_newton else 0.0
        active = active.copy()
        n_qp = 0
        settled = False
        while n_qp < AS_MAX_SOLVES:
            free = active == 0
            if free.all():                                   # the usual case: no input on a bound
                k.free.fill(1.0)
                k.fix.fill(0.0)
            else:
                k.free[:] = free
                k.fix[:] = np.where(active < 0, self._u_lo - U, np.where(active > 0, self._u_hi - U, 0.0))
            n_qp += 1
            self.qp_stats["riccati_solves"] += 1
            if not k():
                if use_newton:                               # Hessian not positive definite: Gauss-Newton
                    use_newton = False
                    k.lam[:] = 0.0
                    self.qp_stats["newton_steps_rejected"] += 1
                    continue
                return self._conic_step(w, p, self.settings.fallback_qp_solver, n_qp, allow_conic)
            U_new = k.w_new[:nz].reshape(N, N_STATES + N_INPUTS)[:, N_STATES:]
            add_lo = free & (U_new < self._u_lo - AS_TOL)
            add_hi = free & (U_new > self._u_hi + AS_TOL)
            drop = ((active < 0) & (k.nu > AS_TOL)) | ((active > 0) & (k.nu < -AS_TOL))
            if not (add_lo.any() or add_hi.any() or drop.any()):
                settled = True
                break
            active[add_lo], active[add_hi], active[drop] = -1, 1, 0
        if not settled:
            return self._conic_step(w, p, self.settings.fallback_qp_solver, n_qp, allow_conic)
        if np.max(np.abs(k.w_new[self._tilt_index])) > lim.tilt_ref_max + AS_TOL:   # (4.62) active: general QP
            return self._conic_step(w, p, self.settings.fallback_qp_solver, n_qp, allow_conic)
        w_new = k.w_new.copy()
        lam_x = np.zeros(lay.n_w)
        if not free.all():
            lam_x[lay.u] = np.where(active != 0, k.nu, 0.0)
        return True, w_new, active, k.costate.copy(), lam_x, n_qp, "QP solved (riccati)", float(k.cost[0])

    def _conic_step(self, w: np.ndarray, p: np.ndarray, solver: str, n_before: int = 0, allow: bool = True):
        """One SQP step with the general sparse QP (Gauss-Newton Hessian) of ``rti_qp_solver``/fallback."""
        lay = self.layout
        if not allow:
            return False, w, None, None, None, n_before, "QP outside the Riccati solver's scope", float("nan")
        if self.kernel is not None:
            self.qp_stats["conic_fallbacks"] += 1
        g_k, J_k, c_k = self._rti_lin(w, p)
        rhs = ca.mtimes(J_k, w) - g_k          # J (w_new - w) + g(w) = 0  <=>  J w_new = J w - g
        lam_x0 = self._lam_x if self._lam_x is not None and self._lam_x.shape == (lay.n_w,) else np.zeros(lay.n_w)
        sol = self._qp(h=self._rti_H, g=c_k, a=J_k, lba=rhs, uba=rhs, lbx=self.lbw, ubx=self.ubw, x0=w,
                       lam_x0=lam_x0, lam_a0=np.zeros(lay.n_g))
        stats = self._qp.stats()
        status = _status_string(stats)
        if self.kernel is not None:
            status = f"{status} ({solver} fallback)"
        n_qp = int(stats.get("iter_count", -1))
        w_new = np.asarray(sol["x"]).ravel()
        lam_x, lam_a = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_a"]).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w_new)))
        costate = -lam_a[lay.costate]
        active = self._active_from_multipliers(w_new, lam_x)
        return ok, w_new, active, costate, lam_x, n_before + max(n_qp, 0), status, float("nan")

    # ---------------------------------------------------------------------------------------------
    def _solution(self, w: np.ndarray, success: bool, status: str, iterations: int, t_start: float,
                  cost: float, fallback: bool = False, qp_iterations: int | None = None) -> NMPCSolution:
        X, U = self.unpack(w)
        u = np.clip(U[0], self.limits.u_min, self.limits.u_max)  # IPOPT may relax bounds by ~1e-8
        return NMPCSolution(u=u, U=U, X=X, success=success, status=status, iterations=iterations,
                            solve_time=time.perf_counter() - t_start, cost=cost, fallback=fallback,
                            qp_iterations=qp_iterations)

    def _fallback(self, shifted: np.ndarray | None, x0: np.ndarray, status: str, iterations: int,
                  t_start: float, qp_iterations: int | None = None, detail: str = "") -> NMPCSolution:
        """Failed solve: apply the shifted previous plan (4.58)-(4.59), or hover when there is none."""
        self.counters["nmpc_failures"] += 1
        self.counters["nmpc_fallbacks"] += 1
        if shifted is not None:
            self._plan_w = shifted                    # the plan we now follow; duals keep their shift too
            if self._lam_g is not None:
                self._lam_x, self._lam_g = self._shift_lam_x(self._lam_x), self._shift_lam_g(self._lam_g)
            if self._active is not None:
                self._active, self._costate = shift_stages(self._active), shift_stages(self._costate)
            sol = self._solution(shifted, False, status, iterations, t_start, float("nan"), fallback=True,
                                 qp_iterations=qp_iterations)
            sol.detail = detail or "applied the shifted previous plan (4.58)-(4.59)"
            return sol
        N = self.settings.horizon
        U = np.tile(self.u_hover, (N, 1))
        X = np.full((N + 1, N_STATES), np.nan)
        if np.all(np.isfinite(x0)):
            X[0] = x0
            for j in range(N):
                X[j + 1] = np.asarray(self.f_d(X[j], U[j])).ravel()
        return NMPCSolution(u=self.u_hover.copy(), U=U, X=X, success=False, status=status, iterations=iterations,
                            solve_time=time.perf_counter() - t_start, cost=float("nan"), fallback=True,
                            qp_iterations=qp_iterations,
                            detail=detail or "no previous plan: applied the hover input clipped to the bounds")


class NMPCController:
    """Closed-loop wrapper of :class:`NMPC` implementing the :mod:`quadlib.simulation.closed_loop` controller protocol.

    At time ``t`` [s] the reference horizon is ``reference.states(t + T * arange(N+1))`` (R_X(k) of
    (4.38), T = ``nmpc.settings.dt``), the NLP is solved and the first control is returned.

    After each call, :attr:`last_info` holds ``solve_time`` [s], ``iterations``, ``success``, ``fallback``,
    ``cost`` and ``prediction`` (the (N+1, 12) matrix P_X(k) of (4.36)), so that ``Result.info`` stacks
    them over the run (``Result.info["prediction"]`` has shape (K, N+1, 12)).  :attr:`predictions` keeps
    the same matrices, :attr:`solutions` the full :class:`NMPCSolution` objects, and :attr:`counters` the
    failure / fallback counts of the run.
    """

    def __init__(self, nmpc: NMPC, reference) -> None:
        if not isinstance(nmpc, NMPC):
            raise ValueError(f"nmpc must be an NMPC, got {type(nmpc).__name__}")
        if not callable(getattr(reference, "states", None)):
            raise ValueError("reference must provide states(t) -> (..., 12)")
        self.nmpc = nmpc
        self.reference = reference
        self._offsets = nmpc.settings.dt * np.arange(nmpc.settings.horizon + 1)
        self.reset()

    @property
    def counters(self) -> dict[str, int]:
        return dict(self.nmpc.counters)

    def reset(self) -> None:
        self.nmpc.reset()
        self.predictions: list[np.ndarray] = []
        self.solutions: list[NMPCSolution] = []
        self.last_info: dict[str, Any] = {}

    def __call__(self, t: float, x: np.ndarray) -> np.ndarray:
        x_ref = self.reference.states(float(t) + self._offsets)
        sol = self.nmpc.solve(x, x_ref)
        self.predictions.append(sol.X)
        self.solutions.append(sol)
        self.last_info = {"solve_time": sol.solve_time, "iterations": sol.iterations, "success": sol.success,
                          "fallback": sol.fallback, "cost": sol.cost, "prediction": sol.X}
        return sol.u


# -------------------------------------------------------------------------------------------------
def _check_size(name: str, got: tuple, expected: tuple) -> None:
    if tuple(got) != tuple(expected):
        raise AssertionError(f"NMPC: {name} has size {tuple(got)}, expected {tuple(expected)}")


def _status_string(stats: dict) -> str:
    status = stats.get("return_status", stats.get("unified_return_status", "unknown"))
    if not isinstance(status, str):
        status = f"{status} ({stats.get('unified_return_status', '?')})"
    return status


def _rti_qp_options(name: str, layout: NLPLayout) -> dict:
    """Options of the RTI QP solver (quiet, structure given where the solver takes it)."""
    if name == "hpipm":
        return {**layout.stage_sizes, "hpipm": {"mode": "speed", "iter_max": 100, "res_g_max": 1e-6,
                                                "res_b_max": 1e-6, "res_d_max": 1e-6, "res_m_max": 1e-6}}
    if name == "osqp":
        return {"osqp": {"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7, "polish": True,
                         "max_iter": 20000}, "warm_start_primal": True, "warm_start_dual": True}
    if name == "qrqp":
        return {"print_iter": False, "print_header": False, "print_info": False}
    if name == "piqp":
        return {"piqp": {"verbose": False}}
    if name == "proxqp":
        return {"proxqp": {"verbose": False}}
    raise ValueError(f"unknown RTI QP solver {name!r}")


# =================================================================================================
# Structure-exploiting QP for the RTI / SQP backends: Riccati recursion + primal-dual active set
# =================================================================================================
#: Primal / dual tolerance of the active-set test on the input bounds (absolute, [N] / [N m] and
#: multiplier units).
AS_TOL = 1e-9
#: Largest number of active-set changes (Riccati solves) per QP before the general QP solver is used.
AS_MAX_SOLVES = 20
#: Line search of the converging SQP iterations: full steps below LS_FULL_STEP (1 + ||w||_inf) are taken
#: without a merit test (local convergence region), Armijo constant, smallest step.
LS_FULL_STEP, LS_ARMIJO, LS_ALPHA_MIN = 1e-6, 1e-4, 1e-6
#: Largest number of SQP steps of the ``'sqp'`` backend before the NLP goes to the backup solver (IPOPT).
SQP_MAX_STEPS = 30
#: Environment variables: ``QUADLIB_JIT_DIR`` (compile cache folder, see :func:`jit_cache_dir`) and
#: ``QUADLIB_NO_JIT=1`` (never compile).
JIT_DIR_ENV, NO_JIT_ENV = "QUADLIB_JIT_DIR", "QUADLIB_NO_JIT"
JIT_FLAGS = ("-O2", "-fPIC", "-shared")


def _chol_solve(M: ca.SX, rhs: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Explicit Cholesky ``M = L L'`` of a small SPD SX matrix; returns ``(L, L^{-1} rhs)``.

    A matrix that is not positive definite gives NaN (square root of a negative number), which the
    caller detects numerically.
    """
    n = M.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = ca.sqrt(s)
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s / L[j][j]
    cols = []
    for c in range(rhs.shape[1]):
        y = [None] * n
        for i in range(n):
            s = rhs[i, c]
            for k in range(i):
                s = s - L[i][k] * y[k]
            y[i] = s / L[i][i]
        cols.append(ca.vertcat(*y))
    Lm = ca.SX(n, n)
    for i in range(n):
        for j in range(i + 1):
            Lm[i, j] = L[i][j]
    return Lm, ca.horzcat(*cols)


def _back_substitute(L: ca.SX, Y: ca.SX) -> ca.SX:
    """Solve ``L' X = Y`` for a lower-triangular SX ``L`` (explicit back substitution)."""
    n = L.shape[0]
    cols = []
    for c in range(Y.shape[1]):
        z = [None] * n
        for i in reversed(range(n)):
            s = Y[i, c]
            for k in range(i + 1, n):
                s = s - L[k, i] * z[k]
            z[i] = s / L[i, i]
        cols.append(ca.vertcat(*z))
    return ca.horzcat(*cols)


def jit_cache_dir() -> Path:
    """Folder of the compiled kernels: ``$QUADLIB_JIT_DIR``, else ``<system temp>/quadlib-jit-<uid>``.

    Outside the repository on purpose (nothing to commit, nothing for the pipeline's staging copy of
    ``results/`` to carry around); a reboot only costs a recompilation (a few seconds per configuration).
    """
    env = os.environ.get(JIT_DIR_ENV)
    if env:
        return Path(env)
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    return Path(tempfile.gettempdir()) / f"quadlib-jit-{uid}"


def _private_folder(folder: Path) -> bool:
    """Create ``folder`` (mode 700) if needed; ``True`` if it is ours and nobody else can write to it."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = folder.stat()
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return False
    return not (st.st_mode & 0o022)


def compile_function(fn: ca.Function) -> tuple[ca.Function, str]:
    """C-compile a CasADi function once (cached by a hash of its generated source) and load it.

    Returns ``(function, how)`` with ``how`` one of ``'compiled'``, ``'cached'`` or ``'vm: <reason>'``
    (the CasADi virtual machine, i.e. ``fn`` itself, when compilation is disabled via
    ``QUADLIB_NO_JIT=1``, no C compiler is found, or compilation fails).  The compiled function evaluates
    the same operations in the same order (no fast-math flags), so both give the same numbers.
    """
    if os.environ.get(NO_JIT_ENV, "") not in ("", "0"):
        return fn, f"vm: {NO_JIT_ENV} is set"
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return fn, "vm: no C compiler (gcc/cc) found"
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    gen.add(fn)
    src = gen.dump()
    key = hashlib.sha256("\n".join([src, ca.__version__, cc, *JIT_FLAGS]).encode()).hexdigest()[:20]
    folder = jit_cache_dir()
    lib = folder / f"{fn.name()}_{key}.so"
    how = "cached"
    try:
        if not _private_folder(folder):                   # never load code others could have planted
            return fn, f"vm: cache folder {folder} is not private to this user"
        if not lib.exists():
            with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
                c_file, so_tmp = Path(tmp) / f"{fn.name()}.c", Path(tmp) / "lib.so"
                c_file.write_text(src)
                proc = subprocess.run([cc, *JIT_FLAGS, "-o", str(so_tmp), str(c_file), "-lm"],
                                      capture_output=True, text=True, timeout=300)
                if proc.returncode != 0:
                    return fn, f"vm: compilation failed ({proc.stderr.strip()[:200]})"
                os.replace(so_tmp, lib)                     # atomic: concurrent builders agree
            how = "compiled"
        return ca.external(fn.name(), str(lib)), how
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        return fn, f"vm: {type(exc).__name__}: {str(exc)[:200]}"


class BufferedCall:
    """Evaluate a CasADi function on fixed NumPy arrays in place (CasADi's buffer interface).

    ``inputs``/``outputs`` are C-contiguous float arrays with the functions's numbers of nonzeros; the
    function reads and writes them directly (no conversion per call).  Falls back to ordinary calls when
    the buffer interface is not available.
    """

    def __init__(self, fn: ca.Function, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        for i, a in enumerate(inputs):
            _check_size(f"{fn.name()} input {i}", (a.size,), (fn.nnz_in(i),))
        for i, a in enumerate(outputs):
            _check_size(f"{fn.name()} output {i}", (a.size,), (fn.nnz_out(i),))
        self.fn, self._ins, self._outs = fn, inputs, outputs
        try:
            buf, self._trigger = fn.buffer()
            for i, a in enumerate(inputs):
                buf.set_arg(i, memoryview(a.reshape(-1)))
            for i, a in enumerate(outputs):
                buf.set_res(i, memoryview(a.reshape(-1)))
            self._buffer = buf
        except (AttributeError, RuntimeError, TypeError, NotImplementedError):
            self._buffer = None

    def __call__(self) -> bool:
        """Evaluate; ``False`` if the function reported an error."""
        if self._buffer is not None:
            self._trigger()
            return self._buffer.ret() == 0
        res = self.fn(*[a.reshape(-1) for a in self._ins])
        res = res if isinstance(res, (list, tuple)) else [res]
        for out, r in zip(self._outs, res):
            out.reshape(-1)[:] = np.asarray(r).ravel()
        return True


class MeritFunction:
    """Exact-penalty merit of the SQP line search: ``J_N(w)``, ``||g(w)||_1`` and ``grad J_N(w)' dw``.

    One compiled function (the dynamics mapped over the N stages); ``w``, ``p``, ``dw`` are input buffers,
    ``out = [J, ||g||_1, grad J' dw]`` the output buffer.
    """

    def __init__(self, f_d: ca.Function, Q, R, u_ref, horizon: int, jit: bool) -> None:
        nx, nu, N = N_STATES, N_INPUTS, horizon
        n_w = nx * (N + 1) + nu * N
        W, Pp, DW = ca.MX.sym("w", n_w), ca.MX.sym("p", nx * (N + 2)), ca.MX.sym("dw", n_w)
        Z = ca.reshape(W[:(nx + nu) * N], nx + nu, N)
        X, U, XN = Z[:nx, :], Z[nx:, :], W[(nx + nu) * N:]
        DZ = ca.reshape(DW[:(nx + nu) * N], nx + nu, N)
        gaps = ca.horzcat(X[:, 1:], XN) - f_d.map(N)(X, U)                 # (4.48)
        g1 = ca.sum1(ca.sum2(ca.fabs(gaps))) + ca.sum1(ca.fabs(X[:, 0] - Pp[:nx]))   # + (4.49)
        E, V = X - ca.reshape(Pp[nx:], nx, N + 1)[:, :N], U - ca.DM(np.asarray(u_ref, float))
        Qd, Rd = ca.DM(np.asarray(Q, float)), ca.DM(np.asarray(R, float))
        J = ca.dot(ca.sum2(E * E), Qd) + ca.dot(ca.sum2(V * V), Rd)
        dJ = 2 * ca.dot(ca.sum2(E * DZ[:nx, :]), Qd) + 2 * ca.dot(ca.sum2(V * DZ[nx:, :]), Rd)
        fn = ca.Function("nmpc_merit", [W, Pp, DW], [ca.vertcat(J, g1, dJ)])
        self.function, self.how = compile_function(fn) if jit else (fn, "vm: jit=False")
        self.w, self.p, self.dw, self.out = np.zeros(n_w), np.zeros(nx * (N + 2)), np.zeros(n_w), np.zeros(3)
        self._call = BufferedCall(self.function, [self.w, self.p, self.dw], [self.out])

    def __call__(self, w: np.ndarray, dw: np.ndarray | None = None) -> tuple[float, float, float]:
        self.w[:] = w
        if dw is None:
            self.dw[:] = 0.0
        else:
            self.dw[:] = dw
        if not self._call():
            return math.nan, math.nan, math.nan
        return float(self.out[0]), float(self.out[1]), float(self.out[2])


class RiccatiKernel:
    """One Riccati solve of the RTI/SQP quadratic program of the multiple-shooting NLP, as ONE function.

    The QP of an SQP step at the linearisation point ``w`` (stage-wise ``X_j, U_j``) is, in step form
    ``dX_j, dU_j``::

        min  sum_j 1/2 [dX;dU]' H_j [dX;dU] + [q_j; r_j]' [dX; dU]
        s.t. dX_0 = X(k) - X_0,   dX_{j+1} = A_j dX_j + B_j dU_j + d_j,   some dU_j components fixed

    with A_j, B_j the Jacobians of f of (4.47) at (X_j, U_j), d_j = f(X_j, U_j) - X_{j+1} (minus the gap),
    q_j = 2 Q (X_j - Xref_j), r_j = 2 R (U_j - U_ref) and ``H_j`` the Gauss-Newton Hessian
    ``blockdiag(2Q, 2R)`` (``exact_hessian=False``) or the exact Hessian of the Lagrangian
    ``blockdiag(2Q, 2R) + d2(lambda_{j+1}' f)/d(X_j, U_j)^2`` (``exact_hessian=True``, costates
    ``lambda`` as input).  Inputs on an active bound are fixed (``free = 0``, step ``fix``) by masking,
    which keeps every matrix's structure fixed.

    It is solved by the backward Riccati recursion (a ``mapaccum`` of one stage function, P_N = 0: no
    terminal cost) and a forward roll-out (another ``mapaccum``), which also returns the costates
    ``lambda_j = P_j dX_j + p_j`` (the multipliers of the linearised dynamics) and the multipliers of the
    fixed inputs.  The stage functions are CasADi SX (structural zeros of A_j, B_j and the diagonal
    weights are exploited symbolically); the whole solve is C-compiled once (:func:`compile_function`,
    cached) and called through CasADi's buffer interface (no array conversion per call).

    ``w``/``p``/``free``/``fix``/``lam`` are NumPy input buffers; ``w_new`` (= w + dw), ``costate``
    (N+1, 12), ``nu`` (N, 4) (minus the gradient of the Lagrangian w.r.t. U: the bound multipliers of the
    fixed inputs, CasADi's sign convention) and ``cost`` (J_N of (4.42) at ``w_new``) are output buffers.
    """

    def __init__(self, f_d: ca.Function, Q, R, u_ref, horizon: int, exact_hessian: bool, jit: bool,
                 tag: str) -> None:
        nx, nu, N = N_STATES, N_INPUTS, horizon
        self.horizon, self.exact_hessian = N, exact_hessian
        Q2, R2 = 2.0 * np.asarray(Q, float), 2.0 * np.asarray(R, float)
        u_ref = np.asarray(u_ref, float)

        # --- backward stage: (P_{j+1}, p_{j+1}) -> (P_j, p_j), feedback K_j, k_j ------------------
        x, xn, xr = (ca.SX.sym(s, nx) for s in ("x", "xn", "xr"))
        u, free, fix = (ca.SX.sym(s, nu) for s in ("u", "free", "fix"))
        lam1 = ca.SX.sym("lam1", nx)
        acc = ca.SX.sym("acc", nx * nx + nx)
        P, p = ca.reshape(acc[:nx * nx], nx, nx), acc[nx * nx:]
        fx = f_d(x, u)
        A, B = ca.jacobian(fx, x), ca.jacobian(fx, u)
        d = fx - xn
        q, r = Q2 * (x - xr), R2 * (u - u_ref)
        Rh, Sh, Qh = ca.SX(ca.diag(R2)), ca.SX(nu, nx), ca.SX(ca.diag(Q2))
        if exact_hessian:
            Hl = ca.hessian(ca.dot(lam1, fx), ca.vertcat(x, u))[0]
            Qh, Sh, Rh = Qh + Hl[:nx, :nx], Sh + Hl[nx:, :nx], Rh + Hl[nx:, nx:]
        F, Fc = ca.diag(free), ca.diag(1 - free)
        fixed_step = (1 - free) * fix
        Bm = ca.mtimes(B, F)
        d_eff = d + ca.mtimes(B, fixed_step)
        r_eff = r + ca.mtimes(Rh, fixed_step)
        q_eff = q + ca.mtimes(Sh.T, fixed_step)
        s_vec = ca.mtimes(P, d_eff) + p
        PA = ca.mtimes(P, A)
        Quu = ca.mtimes([F, Rh, F]) + Fc + ca.mtimes([Bm.T, P, Bm])
        Qux = ca.mtimes(F, Sh) + ca.mtimes(Bm.T, PA)
        Qxx = Qh + ca.mtimes(A.T, PA)
        qu = free * (r_eff + ca.mtimes(B.T, s_vec)) - fixed_step
        qx = q_eff + ca.mtimes(A.T, s_vec)
        L, Y = _chol_solve(Quu, ca.horzcat(Qux, qu))
        Yx, yq = Y[:, :nx], Y[:, nx]
        P_new = ca.densify(ca.tril2symm(ca.tril(Qxx - ca.mtimes(Yx.T, Yx))))   # lower triangle only
        p_new = qx - ca.mtimes(Yx.T, yq)
        KK = -_back_substitute(L, ca.horzcat(Yx, yq))                           # [K_j, k_j]
        ins = [acc, x, u, xn, xr, free, fix] + ([lam1] if exact_hessian else [])
        outs = [ca.vertcat(ca.vec(P_new), p_new), ca.vec(A), ca.vec(B), d, ca.vec(KK), acc]
        if exact_hessian:
            outs.append(ca.vec(ca.densify(ca.horzcat(Sh, Rh))))
        backward = ca.Function(f"{tag}_bw", ins, outs)

        # --- forward stage: dX_j -> dX_{j+1}, dU_j, lambda_{j+1}, multipliers of the inputs ----------
        dx = ca.SX.sym("dx", nx)
        Av, Bv, dv = ca.SX.sym("A", nx * nx), ca.SX.sym("B", nx * nu), ca.SX.sym("d", nx)
        KKv, acc1, uu = ca.SX.sym("KK", nu * (nx + 1)), ca.SX.sym("acc1", nx * nx + nx), ca.SX.sym("u", nu)
        SRv = ca.SX.sym("SR", nu * (nx + nu))
        A_, B_ = ca.reshape(Av, nx, nx), ca.reshape(Bv, nx, nu)
        KK_ = ca.reshape(KKv, nu, nx + 1)
        P1, p1 = ca.reshape(acc1[:nx * nx], nx, nx), acc1[nx * nx:]
        du = ca.mtimes(KK_[:, :nx], dx) + KK_[:, nx]
        dxn = ca.mtimes(A_, dx) + ca.mtimes(B_, du) + dv
        lam_next = ca.mtimes(P1, dxn) + p1
        if exact_hessian:
            SR = ca.reshape(SRv, nu, nx + nu)
            grad_u = R2 * (uu - u_ref) + ca.mtimes(SR[:, :nx], dx) + ca.mtimes(SR[:, nx:], du)
        else:
            grad_u = R2 * (uu + du - u_ref)
        grad_u = grad_u + ca.mtimes(B_.T, lam_next)
        f_ins = [dx, Av, Bv, dv, KKv, acc1, uu] + ([SRv] if exact_hessian else [])
        forward = ca.Function(f"{tag}_fw", f_ins, [dxn, du, lam_next, -grad_u])

        # --- the whole solve (MX): stage data from w and p, backward then forward sweep -------------
        n_w = nx * (N + 1) + nu * N
        W, Pp = ca.MX.sym("w", n_w), ca.MX.sym("p", nx * (N + 2))
        FREE, FIX, LAM = ca.MX.sym("free", nu * N), ca.MX.sym("fix", nu * N), ca.MX.sym("lam", nx * N)
        Z = ca.reshape(W[:(nx + nu) * N], nx + nu, N)
        X, U, XN = Z[:nx, :], Z[nx:, :], W[(nx + nu) * N:]
        X_next = ca.horzcat(X[:, 1:], XN)
        XR = ca.reshape(Pp[nx:], nx, N + 1)[:, :N]
        rev = list(range(N - 1, -1, -1))
        b_args = [ca.MX.zeros(nx * nx + nx, 1), X[:, rev], U[:, rev], X_next[:, rev], XR[:, rev],
                  ca.reshape(FREE, nu, N)[:, rev], ca.reshape(FIX, nu, N)[:, rev]]
        if exact_hessian:
            b_args.append(ca.reshape(LAM, nx, N)[:, rev])
        b_out = backward.mapaccum(f"{tag}_bwN", N)(*b_args)
        acc_all, Am, Bm_, dm, KKm, acc_in = (b_out[i][:, rev] for i in range(6))
        P0 = ca.reshape(acc_all[:nx * nx, 0], nx, nx)
        p0 = acc_all[nx * nx:, 0]
        dx0 = Pp[:nx] - X[:, 0]                                      # linearised (4.49), first row
        f_args = [dx0, Am, Bm_, dm, KKm, acc_in, U] + ([b_out[6][:, rev]] if exact_hessian else [])
        DXn, DU, LAMn, NU = forward.mapaccum(f"{tag}_fwN", N)(*f_args)
        DX = ca.horzcat(dx0, DXn)
        dW = ca.vertcat(ca.vec(ca.vertcat(DX[:, :N], DU)), DX[:, N])
        costate = ca.horzcat(ca.mtimes(P0, dx0) + p0, LAMn)
        E, V = X + DX[:, :N] - XR, U + DU - ca.DM(u_ref)
        cost = ca.dot(ca.sum2(E * E), ca.DM(Q2 / 2)) + ca.dot(ca.sum2(V * V), ca.DM(R2 / 2))   # (4.42)
        m_ins = [W, Pp, FREE, FIX] + ([LAM] if exact_hessian else [])
        fn = ca.Function(tag, m_ins, [W + dW, ca.vec(costate), ca.vec(NU), cost])
        self.instructions = {"backward_stage": backward.n_instructions(), "forward_stage": forward.n_instructions()}
        self.function, self.how = compile_function(fn) if jit else (fn, "vm: jit=False")

        # --- buffers (the compiled function reads and writes these arrays in place) ---------------
        self.w, self.p = np.zeros(n_w), np.zeros(nx * (N + 2))
        self.free, self.fix = np.ones((N, nu)), np.zeros((N, nu))
        self.lam = np.zeros((N, nx))
        self.w_new, self.costate, self.nu = np.zeros(n_w), np.zeros((N + 1, nx)), np.zeros((N, nu))
        self.cost = np.zeros(1)
        self._call = BufferedCall(self.function, [self.w, self.p, self.free, self.fix]
                                  + ([self.lam] if exact_hessian else []),
                                  [self.w_new, self.costate, self.nu, self.cost])

    def __call__(self) -> bool:
        """Solve with the current input buffers; ``True`` if the outputs are finite."""
        if not self._call():
            return False
        return bool(np.isfinite(self.w_new).all() and np.isfinite(self.costate).all())
