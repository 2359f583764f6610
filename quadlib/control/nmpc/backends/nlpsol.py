"""Base of the backends that hand the whole NLP to a CasADi ``nlpsol`` plugin (IPOPT, FATROP, ...)."""
from __future__ import annotations

from typing import ClassVar

import casadi as ca
import numpy as np

from quadlib.control.nmpc.backend import Backend, BackendResult, Iterate, status_string
from quadlib.control.nmpc.ocp import OCP
from quadlib.control.nmpc.settings import NMPCSettings, merge_options
from quadlib.core.casadi_buffer import check_size
from quadlib.vehicle.model import N_STATES

_COMMON_SOLVER_OPTIONS = {"print_time": False, "error_on_fail": False}


class NlpsolBackend(Backend):
    """Solve the NLP with the ``nlpsol`` plugin :attr:`plugin`; not registered itself.

    Subclasses give :meth:`options` (ours, for a cold or a warm-started solve; ``NMPCSettings.solver_options``
    are merged over them).  Warm start: the shifted primal-dual point (the plugin may ignore the duals).
    With ``retry_warm_failures_cold`` a warm solve that fails is retried once with the cold options
    (counted in ``stats['warm_retries']``) before it counts as a failure.  With ``isolate`` the solver runs
    in a child process (:mod:`quadlib.control.nmpc.backends.isolated`) and a solve that has not returned
    after ``solve_timeout`` seconds is stopped and counts as a failure (``stats['timeouts']``).
    """

    plugin: ClassVar[str]
    retry_warm_failures_cold: ClassVar[bool] = False
    #: The plugin checks its own option names only when it is first called (FATROP): with user options,
    #: one probe solve at build time turns an unknown name into a ``ValueError`` there.
    checks_options_on_call: ClassVar[bool] = False
    isolate: ClassVar[bool] = False
    solve_timeout: ClassVar[float] = 30.0

    def __init__(self, ocp: OCP, settings: NMPCSettings, in_process: bool = False) -> None:
        super().__init__(ocp, settings)
        #: NLP backends: warm solves retried with the cold options; solves stopped by the watchdog.
        self.stats = {"warm_retries": 0, "timeouts": 0}
        self._remote = None
        self._solvers: dict[bool, ca.Function] = {}
        if self.isolate and not in_process:
            from quadlib.control.nmpc.backends.isolated import IsolatedSolver
            self._remote = IsolatedSolver(type(self), ocp, settings, self.solve_timeout)
        else:
            self._solvers[False] = self._build(False)
            if settings.warm_start:
                self._solvers[True] = self._build(True)

    @classmethod
    def available(cls) -> bool:
        return ca.has_nlpsol(cls.plugin)

    def options(self, warm: bool) -> dict:
        """Our ``nlpsol`` options for a cold (``warm=False``) or a warm-started solve."""
        raise NotImplementedError

    def _build(self, warm: bool) -> ca.Function:
        ocp, lay = self.ocp, self.ocp.layout
        opts = merge_options(merge_options(_COMMON_SOLVER_OPTIONS, self.options(warm)), self.settings.solver_options)
        name = f"nmpc_{self.name}" + ("_warm" if warm else "")
        try:
            solver = ca.nlpsol(name, self.plugin, ocp.nlp, opts)
            if self.settings.solver_options and self.checks_options_on_call:
                hover = np.zeros(N_STATES)
                solver(x0=ocp.cold_guess(hover), p=ocp.parameter_vector(hover, np.zeros(lay.p_ref.shape)),
                       lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg)
        except RuntimeError as exc:
            if not self.settings.solver_options:
                raise
            raise ValueError(f"NMPCSettings.solver_options={self.settings.solver_options!r} rejected by "
                             f"{self.plugin}: {_reason(exc)}") from exc
        for arg, n in (("x0", lay.n_w), ("lbx", lay.n_w), ("ubx", lay.n_w), ("p", lay.n_p),
                       ("lbg", lay.n_g), ("ubg", lay.n_g), ("lam_x0", lay.n_w), ("lam_g0", lay.n_g)):
            check_size(f"{solver.name()} input {arg}", (solver.numel_in(arg),), (n,))
        return solver

    def _solver(self, warm: bool) -> ca.Function:
        if warm not in self._solvers:                  # e.g. a backup solver asked for a warm solve
            self._solvers[warm] = self._build(warm)
        return self._solvers[warm]

    def solve_raw(self, warm: bool, args: dict) -> tuple[dict | None, dict, str | None]:
        """One call of the cold or warm solver: ``(x/lam_x/lam_g arrays or None, stats, error message)``."""
        if self._remote is not None:
            sol, stats, error = self._remote.solve(warm, args)
            if error is not None and self._remote.timed_out:
                self.stats["timeouts"] += 1
            return sol, stats, error
        solver = self._solver(warm)
        try:
            sol = solver(**args)
        except RuntimeError as exc:  # CasADi raises on evaluation errors (e.g. NaN in a function)
            return None, {}, str(exc)
        return {k: np.asarray(sol[k]).ravel() for k in ("x", "lam_x", "lam_g")}, solver.stats(), None

    def solve(self, p: np.ndarray, x0: np.ndarray, warm: Iterate | None) -> BackendResult:
        ocp = self.ocp
        args = dict(p=p, lbx=ocp.lbw, ubx=ocp.ubw, lbg=ocp.lbg, ubg=ocp.ubg)
        if warm is not None:
            args.update(x0=warm.w, lam_x0=warm.lam_x, lam_g0=warm.lam_g)
        else:
            args["x0"] = ocp.cold_guess(x0)
        sol, stats, error = self.solve_raw(warm is not None, args)
        if (warm is not None and self.retry_warm_failures_cold
                and (error is not None or not bool(stats.get("success", False)))):
            self.stats["warm_retries"] += 1          # robust retry: cold barrier from the shifted plan
            sol, stats, error = self.solve_raw(False, args)
        if error is not None:
            return BackendResult(False, "solver exception", 0, None, detail=error)
        iterate = Iterate(w=sol["x"], lam_x=sol["lam_x"], lam_g=sol["lam_g"])
        return BackendResult(bool(stats.get("success", False)), status_string(stats),
                             int(stats.get("iter_count", -1)), iterate)

    def describe(self) -> dict:
        return {"nlp_stats": dict(self.stats)}


def _reason(exc: Exception) -> str:
    """The line of a CasADi error message that says what was wrong with an option."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in lines:
        if any(key in ln for key in ("Unknown option", "No such", "not supported", "Invalid")):
            return ln.split(": ", 1)[-1] if ln.startswith(".../") else ln
    return lines[-1] if lines else type(exc).__name__
