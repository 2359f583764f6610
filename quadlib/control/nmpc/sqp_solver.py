"""SQP on the NMPC's NLP, shared by the ``'rti'`` and ``'sqp'`` backends.

A QP step at the linearisation point w: the Riccati kernel (:mod:`quadlib.control.nmpc.riccati`) with a
primal-dual active-set loop on the input bounds, or a general sparse QP solver (CasADi ``conic``) on the
same linearisation with the constant Gauss-Newton cost Hessian.  Converging iterations take exact-penalty
line-search steps (:mod:`quadlib.control.nmpc.linesearch`) and, when they do not converge, hand the NLP to
a backup interior-point solver (the registered IPOPT backend) warm-started from the SQP iterate.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

from quadlib.control.nmpc import backend as registry
from quadlib.control.nmpc.backend import Backend, BackendResult, Iterate, status_string
from quadlib.control.nmpc.linesearch import LS_FULL_STEP, MeritFunction, backtrack, penalty_parameter
from quadlib.control.nmpc.ocp import AS_TOL, OCP
from quadlib.control.nmpc.riccati import RiccatiKernel
from quadlib.control.nmpc.settings import CONIC_QP_SOLVERS, NMPCSettings, available_rti_qp_solvers
from quadlib.core.casadi_buffer import check_size
from quadlib.vehicle.model import N_INPUTS

#: Largest number of active-set changes (Riccati solves) per QP before the general QP solver is used.
AS_MAX_SOLVES = 20
#: Largest number of SQP steps of a converging call before the NLP goes to the backup solver (IPOPT).
SQP_MAX_STEPS = 30
#: Name of the registered backend that solves the NLP when the SQP iterations do not converge.
BACKUP_BACKEND = "ipopt"
_QP_COMMON_OPTIONS = {"print_time": False, "error_on_fail": False}


@dataclass
class QPStep:
    """One SQP step: the new point and its multipliers (CasADi signs), or ``ok=False``."""

    ok: bool
    w: np.ndarray
    lam_x: np.ndarray | None
    lam_g: np.ndarray | None
    active: np.ndarray | None
    qp_iterations: int
    status: str
    #: largest |phi|, |theta| of the new plan's X_1..X_N [rad] (NaN when not known)
    max_tilt: float = float("nan")
    #: J_N of (4.42) at ``w`` when the QP solver computed it (the Riccati kernel), else ``None``
    cost: float | None = None
    #: every number of ``w``, ``lam_x``, ``lam_g`` has been checked finite (``False``: not checked)
    finite: bool = False


class SQPSolver:
    """SQP iterations on ``ocp``; ``exact_hessian`` selects Newton (exact Lagrangian Hessian) QPs."""

    def __init__(self, ocp: OCP, settings: NMPCSettings, exact_hessian: bool) -> None:
        self.ocp, self.settings, self.exact_hessian = ocp, settings, exact_hessian
        lay, nlp = ocp.layout, ocp.nlp
        w, p, g, f = nlp["x"], nlp["p"], nlp["g"], nlp["f"]
        H = ca.hessian(f, w)[0]
        if ca.depends_on(H, ca.vertcat(w, p)):
            raise AssertionError("SQP: the cost Hessian must be constant (linear least-squares cost (4.40))")
        self.H = ca.DM(ca.evalf(H))
        c = ca.substitute(ca.gradient(f, w), w, ca.DM.zeros(lay.n_w))  # f = 1/2 w'Hw + c(p)'w + const
        J = ca.jacobian(g, w)
        self.linearisation = ca.Function("sqp_lin", [w, p], [g, J, c], ["w", "p"], ["g", "J", "c"])
        uses_riccati = settings.rti_qp_solver == "riccati"
        self.conic_name = settings.fallback_qp_solver if uses_riccati else settings.rti_qp_solver
        qp_opts = {**_QP_COMMON_OPTIONS, **conic_options(self.conic_name, ocp)}
        self.qp = ca.conic("nmpc_sqp_qp", self.conic_name, {"h": self.H.sparsity(), "a": J.sparsity()}, qp_opts)
        check_size("SQP QP h", (self.qp.size1_in("h"), self.qp.size2_in("h")), (lay.n_w, lay.n_w))
        check_size("SQP QP a", (self.qp.size1_in("a"), self.qp.size2_in("a")), (lay.n_g, lay.n_w))
        self.kernel: RiccatiKernel | None = None
        if uses_riccati:
            self.kernel = RiccatiKernel(ocp, exact_hessian, settings.jit,
                                        "nmpc_riccati_" + ("newton" if exact_hessian else "gn"))
            N = ocp.horizon
            self._u_lo = np.tile(ocp.limits.u_min, (N, 1))
            self._u_hi = np.tile(ocp.limits.u_max, (N, 1))
        #: Merit function of the line search of the converging SQP iterations.
        self.merit = MeritFunction(ocp, settings.jit)
        #: QP statistics of the run: Riccati solves, general-QP fallbacks, rejected Newton steps, line-search
        #: backtracking steps, NLPs handed to the backup solver, single-step (RTI) calls handed to it at a tilt bound.
        self.stats = {"riccati_solves": 0, "conic_fallbacks": 0, "newton_steps_rejected": 0, "backtracks": 0,
                      "nlp_backups": 0, "escalations": 0}
        self._backup = None
        if settings.solver_options:                     # they are the backup's: check them now
            self._backup = registry.backend_class(BACKUP_BACKEND)(ocp, settings)

    def fork(self) -> SQPSolver:
        """The same solver (functions, kernels, buffers) with its own statistics (see ``Backend.fork``)."""
        twin = copy.copy(self)
        twin.stats = dict.fromkeys(self.stats, 0)
        if self._backup is not None:
            twin._backup = self._backup.fork()
        return twin

    # ---------------------------------------------------------------------------------------------
    def iterate(self, p: np.ndarray, x0: np.ndarray, warm: Iterate | None, converge: bool,
                allow_conic: bool, escalate: bool = False) -> BackendResult:
        """SQP steps from ``warm`` (or the cold guess): one step, or until converged when ``converge``.

        With ``escalate``, a single-step call whose QP step reaches a tilt bound (4.62) is solved by the
        backup solver instead, warm-started from ``warm`` (counted in ``stats['escalations']``): one
        Gauss-Newton step linearised far from the solution is not enough there (measured: the RTI lost
        the vehicle from a 100 m error), and Gauss-Newton SQP iterations with the general QP solver did
        not converge there within ``SQP_MAX_STEPS``.

        Converging iterations take exact-Hessian Newton steps if ``exact_hessian`` (Gauss-Newton whenever
        a Newton step is not a descent direction or does not contract), line search on an exact-penalty
        merit function, until the step is below ``tol``.  Whenever they do not converge within
        ``min(max_iter, SQP_MAX_STEPS)`` steps, or a QP outside the Riccati solver's scope is met with
        ``allow_conic=False``, the NLP is solved by the backup interior-point solver, so a reported success
        of a converging call is always a converged NLP solution.
        """
        s, ocp = self.settings, self.ocp
        N = ocp.horizon
        max_steps = min(s.max_iter, SQP_MAX_STEPS) if converge else 1
        if warm is None:
            point = Iterate(ocp.cold_guess(x0), np.zeros(ocp.layout.n_w), np.zeros(ocp.layout.n_g),
                            np.zeros((N, N_INPUTS), dtype=np.int8))
        elif warm.active is None:
            point = Iterate(warm.w, warm.lam_x, warm.lam_g, np.zeros((N, N_INPUTS), np.int8))
        else:
            point = warm              # its multipliers are read only when needed (a ShiftedIterate shifts them then)
        newton = self.exact_hessian
        if converge:                                     # the merit function is used by converging calls only
            self.merit.p[:] = p
        qp_iter, status, converged, prev_step = 0, "not run", False, math.inf
        step, mu, ok, known = 0, 0.0, False, None
        try:
            while step < max_steps:
                step += 1
                qp = self.qp_step(point, p, newton, allow_conic)
                qp_iter += qp.qp_iterations
                status, ok = qp.status, qp.ok
                if not ok:
                    break
                if escalate and not converge and qp.max_tilt >= ocp.limits.tilt_ref_max - AS_TOL:
                    self.stats["escalations"] += 1
                    converge = True                      # not converged: the backup solves this period
                    break
                w = point.w
                alpha, measured = 1.0, converge or newton
                if measured:                             # the step's size: line search, contraction, convergence
                    dw = qp.w - w
                    w_scale = 1.0 + float(np.max(np.abs(w)))
                    step_norm = float(np.max(np.abs(dw)))
                if converge and step_norm > LS_FULL_STEP * w_scale:
                    f0, g0, df = self.merit(w, dw)
                    mu = penalty_parameter(mu, qp.lam_g)
                    slope = df - mu * g0
                    if newton and not slope < 0.0:       # Newton direction not a descent direction
                        newton = False
                        self.stats["newton_steps_rejected"] += 1
                        continue
                    alpha, n_back, _ = backtrack(self.merit, w, dw, mu, f0 + mu * g0, slope)
                    self.stats["backtracks"] += n_back
                if alpha == 1.0:
                    point = Iterate(qp.w, qp.lam_x, qp.lam_g, qp.active)
                    known = qp                           # the QP's point: its cost, tilt, finiteness are known
                else:
                    point = Iterate(w + alpha * dw, qp.lam_x, point.lam_g + alpha * (qp.lam_g - point.lam_g),
                                    qp.active)
                    known = None
                if newton and step_norm > prev_step:        # no contraction: plain Gauss-Newton from here
                    newton = False
                    self.stats["newton_steps_rejected"] += 1
                if measured:
                    prev_step = step_norm
                if converge and alpha == 1.0 and step_norm <= s.tol * w_scale:
                    converged = True
                    break
            error = None
        except RuntimeError as exc:
            ok, error = False, exc
        if converge and not converged:
            # exactness first: the backup interior-point solver, warm-started from the SQP iterate
            start = Iterate(point.w, point.lam_x, point.lam_g) if step > 1 or warm is not None else None
            res = self._backup_solve(p, x0, start)
            res.iterations += step
            res.qp_iterations = qp_iter
            return res
        if error is not None:
            return BackendResult(False, "QP solver exception", 0, None, detail=str(error))
        if not ok:
            return BackendResult(False, status, step, None, qp_iterations=qp_iter)
        return BackendResult(True, status, step, Iterate(point.w, point.lam_x, point.lam_g, point.active),
                             qp_iterations=qp_iter,
                             cost=None if known is None else known.cost,
                             max_tilt=None if known is None else known.max_tilt,
                             finite=known is not None and known.finite)

    def _backup_solve(self, p: np.ndarray, x0: np.ndarray, start: Iterate | None) -> BackendResult:
        """Solve the NLP with the backup backend (built on first use) from ``start`` (or the cold guess)."""
        self.stats["nlp_backups"] += 1
        if self._backup is None:
            self._backup = registry.backend_class(BACKUP_BACKEND)(self.ocp, self.settings)
        res = self._backup.solve(p, x0, start)
        res.status = f"{res.status} ({BACKUP_BACKEND} backup)"
        if res.iterate is not None:
            res.iterate.active = self.ocp.active_from_multipliers(res.iterate.w, res.iterate.lam_x)
        return res

    # ---------------------------------------------------------------------------------------------
    def qp_step(self, point: Iterate, p: np.ndarray, newton: bool, allow_conic: bool = True) -> QPStep:
        """One SQP step: solve the QP at ``point.w`` (Riccati with the active set ``point.active``, else the
        general QP solver).  ``point.lam_g`` is read for Newton steps only, ``point.lam_x`` by the general QP
        solver only (its warm start).

        With ``allow_conic=False`` a QP the Riccati solver cannot handle returns ``ok=False`` instead.
        """
        k, w = self.kernel, point.w
        if k is None:
            return self._conic_step(w, p, point.lam_x)
        ocp, lay = self.ocp, self.ocp.layout
        active = point.active
        k.w[:] = w
        k.p[:] = p
        use_newton = newton and k.exact_hessian
        if k.exact_hessian:
            k.lam[:] = ocp.costates(point.lam_g)[1:] if use_newton else 0.0
        owned = False                                        # `active` is still point's array
        n_qp = 0
        settled = False
        while n_qp < AS_MAX_SOLVES:
            all_free = not active.any()
            if all_free:                                     # the usual case: no input on a bound
                k.free.fill(1.0)
                k.fix.fill(0.0)
            else:
                free = active == 0
                U = w[lay.u]
                k.free[:] = free
                k.fix[:] = np.where(active < 0, self._u_lo - U, np.where(active > 0, self._u_hi - U, 0.0))
            n_qp += 1
            self.stats["riccati_solves"] += 1
            if not k():
                if use_newton:                               # Hessian not positive definite: Gauss-Newton
                    use_newton = False
                    k.lam[:] = 0.0
                    self.stats["newton_steps_rejected"] += 1
                    continue
                return self._conic_step(w, p, point.lam_x, n_qp, allow_conic)
            if all_free and k.beyond[0] == 0:               # nothing to drop, nothing to add
                settled = True
                break
            U_new = k.u_new                                  # a view of k.w_new
            add_lo = U_new < k.u_lower                       # (u_lower = u_min - AS_TOL)
            add_hi = U_new > k.u_upper
            if all_free:
                drop = None
            else:
                add_lo &= free
                add_hi &= free
                drop = ((active < 0) & (k.nu > AS_TOL)) | ((active > 0) & (k.nu < -AS_TOL))
                if not (add_lo.any() or add_hi.any() or drop.any()):
                    settled = True
                    break
            if not owned:
                active, owned = active.copy(), True
            active[add_lo], active[add_hi] = -1, 1
            if drop is not None:
                active[drop] = 0
        if not settled:
            return self._conic_step(w, p, point.lam_x, n_qp, allow_conic)
        max_tilt = float(k.max_tilt[0])                      # = ocp.max_tilt(k.w_new)
        if max_tilt > ocp.limits.tilt_ref_max + AS_TOL:   # (4.62) active: the general QP
            return self._conic_step(w, p, point.lam_x, n_qp, allow_conic)
        lam_x_new = np.zeros(lay.n_w)
        finite = True                                        # k() checked w_new and lam_g; lam_x_new is 0 ...
        if not all_free:
            lam_x_new[lay.u] = np.where(active != 0, k.nu, 0.0)
            finite = bool(np.isfinite(lam_x_new).all())      # ... except at the active bounds
        return QPStep(True, k.w_new.copy(), lam_x_new, k.lam_g.copy(), active, n_qp, "QP solved (riccati)",
                      max_tilt, float(k.cost[0]), finite)

    def _conic_step(self, w: np.ndarray, p: np.ndarray, lam_x: np.ndarray, n_before: int = 0,
                    allow: bool = True) -> QPStep:
        """One SQP step with the general sparse QP (Gauss-Newton Hessian) of ``rti_qp_solver``/fallback."""
        ocp, lay = self.ocp, self.ocp.layout
        if not allow:
            return QPStep(False, w, None, None, None, n_before, "QP outside the Riccati solver's scope")
        if self.kernel is not None:
            self.stats["conic_fallbacks"] += 1
        g_k, J_k, c_k = self.linearisation(w, p)
        Jw = ca.mtimes(J_k, w)                 # lbg <= g(w) + J (w_new - w) <= ubg
        sol = self.qp(h=self.H, g=c_k, a=J_k, lba=ocp.lbg - g_k + Jw, uba=ocp.ubg - g_k + Jw, lbx=ocp.lbw,
                      ubx=ocp.ubw, x0=w, lam_x0=lam_x, lam_a0=np.zeros(lay.n_g))
        stats = self.qp.stats()
        status = status_string(stats)
        if self.kernel is not None:
            status = f"{status} ({self.conic_name} fallback)"
        n_qp = int(stats.get("iter_count", -1))
        w_new = np.asarray(sol["x"]).ravel()
        lam_x_new, lam_a = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_a"]).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w_new)))
        return QPStep(ok, w_new, lam_x_new, lam_a, ocp.active_from_multipliers(w_new, lam_x_new),
                      n_before + max(n_qp, 0), status, ocp.max_tilt(w_new))

    def describe(self) -> dict:
        out = {"qp_solver": self.settings.rti_qp_solver, "qp_stats": dict(self.stats)}
        if self.kernel is not None:
            out["riccati_kernel"] = self.kernel.how
        return out


def conic_options(name: str, ocp: OCP) -> dict:
    """Options of a general QP solver (quiet, structure given where the solver takes it)."""
    if name == "hpipm":
        return {**ocp.layout.stage_sizes, "hpipm": {"mode": "speed", "iter_max": 100, "res_g_max": 1e-6,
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
    raise ValueError(f"unknown QP solver {name!r}")


class SQPBackend(Backend):
    """Base of the backends that run :class:`SQPSolver` (``'rti'``, ``'sqp'``); not registered itself.

    Subclasses set ``exact_hessian`` (Newton QPs), ``converge_every_call`` (iterate every call to
    convergence, else only the first, initialising call; later calls take one step) and
    ``conic_fallback`` (a QP the Riccati solver cannot handle goes to the general QP solver; otherwise the
    NLP goes to the backup solver) and ``escalate_at_tilt_bound`` (see :meth:`SQPSolver.iterate`).
    """

    exact_hessian: ClassVar[bool]
    converge_every_call: ClassVar[bool]
    conic_fallback: ClassVar[bool]
    escalate_at_tilt_bound: ClassVar[bool] = False

    def __init__(self, ocp: OCP, settings: NMPCSettings) -> None:
        super().__init__(ocp, settings)
        self.solver = SQPSolver(ocp, settings, self.exact_hessian)
        self.stats = self.solver.stats

    def fork(self) -> SQPBackend:
        twin = super().fork()
        twin.solver = self.solver.fork()
        twin.stats = twin.solver.stats
        return twin

    @property
    def kernel(self) -> RiccatiKernel | None:
        """The Riccati kernel (``None`` when ``rti_qp_solver`` is a general QP solver)."""
        return self.solver.kernel

    @classmethod
    def check_settings(cls, settings: NMPCSettings) -> None:
        if settings.avoidance is not None and settings.rti_qp_solver == "riccati":
            raise ValueError("NMPCSettings.avoidance needs a QP solver that handles path constraints: with "
                             f"backend={settings.backend!r}, rti_qp_solver must be one of "
                             f"{list(CONIC_QP_SOLVERS)}, got 'riccati' (the Riccati kernel keeps input bounds only)")
        for name in ("rti_qp_solver", "fallback_qp_solver"):
            q = getattr(settings, name)
            if q != "riccati" and not ca.has_conic(q):
                raise ValueError(f"NMPCSettings.{name}={q!r} is not available in the installed CasADi; "
                                 f"available: {list(available_rti_qp_solvers())}")

    def solve(self, p: np.ndarray, x0: np.ndarray, warm: Iterate | None) -> BackendResult:
        converge = warm is None or self.converge_every_call
        return self.solver.iterate(p, x0, warm, converge, allow_conic=self.conic_fallback,
                                   escalate=self.escalate_at_tilt_bound)

    def describe(self) -> dict:
        return self.solver.describe()
