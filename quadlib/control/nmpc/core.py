"""The NMPC of thesis section 4.3: the OCP built once, a registered backend, warm start and fallback.

Per control period :meth:`NMPC.solve` checks its input, shifts the previous iterate by one stage
(4.57)-(4.59) as the warm start, hands the parameter vector to the backend, and turns what the backend
returns into an :class:`NMPCSolution`.  Only here are solutions built and fallbacks applied, the same way
for every backend.

Failure handling: a failed solve (the backend reports failure, raises, or returns non-finite numbers; or
a non-finite feedback state) never applies its result.  The controller applies the first control of the
previous plan shifted by one step (4.58)-(4.59) (or, with no plan yet, the hover thrust clipped to the
bounds), marks ``success=False, fallback=True`` and counts the event in :attr:`NMPC.counters`.  With the
soft tilt bounds (4.62) the NLP itself is always feasible; a plan that needs the slacks is applied and
counted (``nmpc_tilt_violations``).

Yaw: the yaw reference of the horizon is unwrapped onto the current yaw (:func:`unwrap_yaw_reference`)
before it enters the NLP, so the NMPC turns the short way (from psi = pi - 0.01 towards a reference of
-pi + 0.01 it turns 0.02 rad, not 2 pi - 0.02; from psi = 6 pi towards 0 it does not turn at all).

Identical NMPCs share one build (``NMPC(..., share=True)``, what a formation's agents do): the OCP, the
backend's solvers and compiled kernels are built once per :func:`build_key` and kept in
:data:`BUILD_CACHE`; every sharing NMPC gets a :meth:`~quadlib.control.nmpc.backend.Backend.fork` of the
built backend, with its own warm start, counters and statistics.

Threads and processes: the cache is per process (a Dask worker builds its own once) and its lock makes
look-ups and builds safe from several threads; but NMPCs that share a build also share the solvers' work
buffers, so they must be solved from one thread at a time (a fleet steps its agents in turn).  Give each
thread its own NMPCs with ``share=False`` to solve them concurrently.
"""
from __future__ import annotations

import contextlib
import contextvars
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, fields, is_dataclass
from typing import Any, Iterator, Mapping

import numpy as np

from quadlib.control.nmpc import backend as registry
from quadlib.control.nmpc.backend import Backend, BackendResult, Iterate
from quadlib.control.nmpc.ocp import OCP, TILT_VIOLATION_TOL
from quadlib.control.nmpc.settings import NMPCSettings
from quadlib.core.jit import jit_environment
from quadlib.core.validate import finite_array
from quadlib.vehicle.model import N_STATES, THETA_SINGULAR, State
from quadlib.vehicle.params import InputLimits, QuadParams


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
    cost : J_N of (4.42) at the plan (NaN when the solve failed)
    fallback : the returned plan is the shifted previous plan (or hover), not a new solution
    qp_iterations : RTI/SQP only: QP solves summed over the SQP steps (Riccati solves of the active-set
        loop, or the general QP solver's iterations)
    detail : what the fallback did, or the exception message (empty for a normal solve)
    tilt_violation : largest |phi|, |theta| of the plan's X_1..X_N beyond tilt_ref_max [rad] (the soft
        bounds (4.62) at work; 0 when they hold)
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
    tilt_violation: float = 0.0


#: The states the NMPC solves for (its validated range): beyond these magnitudes a feedback state is
#: treated like a non-finite one (counted failure, fallback) and a reference is rejected.  The solvers
#: are not safe there (FATROP, for one, may never return from a 100 km position error).
STATE_RANGE = {"position [m]": ((State.X, State.Y, State.Z), 1e4),
               "velocity [m/s]": ((State.XDOT, State.YDOT, State.ZDOT), 1e2),
               "roll [rad]": ((State.PHI,), np.pi),
               "pitch [rad] (the Euler singularity of (3.20))": ((State.THETA,), THETA_SINGULAR),
               "yaw [rad]": ((State.PSI,), 1e6),
               "body rates [rad/s]": ((State.P, State.Q, State.R), 1e2)}


_STATE_LIMIT = np.empty(N_STATES)
for _idx, _limit in STATE_RANGE.values():
    _STATE_LIMIT[list(_idx)] = _limit


def out_of_range(x: np.ndarray) -> str:
    """Which part of the state(s) ``x`` (..., 12) lies outside :data:`STATE_RANGE` ('' if none)."""
    outside = np.abs(x) >= _STATE_LIMIT
    if not outside.any():
        return ""
    first = int(np.argmax(outside.reshape(-1, N_STATES).any(axis=0)))
    what = next(w for w, (idx, _) in STATE_RANGE.items() if first in idx)
    return f"{what} beyond {_STATE_LIMIT[first]:g}"


def unwrap_yaw_reference(x_ref: np.ndarray, psi: float) -> np.ndarray:
    """``x_ref`` (N+1, 12) with its yaw made continuous along the horizon and moved by a multiple of 2 pi to
    within pi of the current yaw ``psi`` [rad] (same headings, the shortest turn)."""
    yaw = x_ref[:, State.PSI]
    if abs(psi - yaw[0]) <= np.pi and (np.abs(yaw[1:] - yaw[:-1]) <= np.pi).all():
        return x_ref                                      # already continuous and within pi of psi
    out = np.array(x_ref, dtype=float, copy=True)
    yaw = np.unwrap(yaw)
    out[:, State.PSI] = yaw + 2 * np.pi * np.round((psi - yaw[0]) / (2 * np.pi))
    return out


# --- one build shared by identical NMPCs ---------------------------------------------------------------

def _frozen(value: Any) -> Any:
    """A hashable stand-in of ``value`` that tells apart what builds differently (types included: 50 and
    50.0 are different solver options)."""
    if is_dataclass(value) and not isinstance(value, type):
        return (type(value).__qualname__, tuple((f.name, _frozen(getattr(value, f.name))) for f in fields(value)))
    if isinstance(value, Mapping):
        return ("dict", tuple(sorted((str(k), _frozen(v)) for k, v in value.items())))
    if isinstance(value, (list, tuple)):
        return (type(value).__name__, tuple(_frozen(v) for v in value))
    if isinstance(value, np.ndarray):
        return ("ndarray", value.dtype.str, value.shape, value.tobytes())
    hash(value)                                           # anything else must be hashable as it is
    return (type(value).__name__, value)


def build_key(settings: NMPCSettings, params: QuadParams, limits: InputLimits) -> tuple:
    """Everything that determines what :class:`NMPC` builds, frozen and hashable: every field of the settings
    (horizon, dt, weights, integrator, backend, solver options, ...), the model parameters, the input
    limits, the registered backend class, and the compilation environment
    (:func:`~quadlib.core.jit.jit_environment`).  Two NMPCs share a build only if their keys
    are equal."""
    return (_frozen(settings), _frozen(params), _frozen(limits), registry.backend_class(settings.backend),
            jit_environment())


@dataclass
class _Build:
    """What identical NMPCs share: the OCP and the built backend they fork."""

    ocp: OCP
    backend: Backend


class BuildCache:
    """The builds of :class:`NMPC` shared by identical NMPCs (``share=True``), by :func:`build_key`.

    Keeps the ``maxsize`` most recently used builds (an evicted build lives on in the NMPCs that use it; a kept
    build keeps its solvers alive, e.g. an isolated FATROP's child process, until it is evicted or cleared).
    ``builds`` / ``hits`` count look-ups that built / found a build.  A lock serialises look-ups and builds,
    so threads may create NMPCs concurrently (see the module docstring for solving them).
    """

    def __init__(self, maxsize: int = 8) -> None:
        self.maxsize = maxsize
        self.builds = self.hits = 0
        self._entries: OrderedDict[tuple, _Build] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, settings: NMPCSettings, params: QuadParams, limits: InputLimits) -> _Build:
        """The build of these arguments, built now if there is none."""
        key = build_key(settings, params, limits)
        with self._lock:
            build = self._entries.get(key)
            if build is not None:
                self._entries.move_to_end(key)
                self.hits += 1
                return build
            ocp = OCP(settings, params, limits)
            build = _Build(ocp, registry.backend_class(settings.backend)(ocp, settings))
            self.builds += 1
            self._entries[key] = build
            while len(self._entries) > self.maxsize:
                self._entries.popitem(last=False)
            return build

    def clear(self) -> None:
        """Forget every build and zero the counts."""
        with self._lock:
            self._entries.clear()
            self.builds = self.hits = 0


#: The process's shared NMPC builds.
BUILD_CACHE = BuildCache()
_SHARING = contextvars.ContextVar("quadlib_nmpc_sharing", default=True)


@contextlib.contextmanager
def unshared() -> Iterator[None]:
    """Within this block ``NMPC(..., share=True)`` builds its own NMPC as ``share=False`` does (the baseline
    of the benchmark and of the tests that compare shared with unshared builds)."""
    token = _SHARING.set(False)
    try:
        yield
    finally:
        _SHARING.reset(token)


class NMPC:
    """The multiple-shooting NMPC (4.44)-(4.62), built once; :meth:`solve` per control period.

    Parameters
    ----------
    settings : :class:`~quadlib.control.nmpc.settings.NMPCSettings`
    params : model parameters of the prediction model (3.30)
    limits : input bounds (4.61) and the tilt bound of (4.62)
    share : use the process's one build for these arguments (:data:`BUILD_CACHE`, built on first use) instead
        of building a new one; this NMPC still has its own warm start, counters and backend statistics

    Attributes: ``ocp`` (the NLP, :class:`~quadlib.control.nmpc.ocp.OCP`), ``layout`` (its index maps),
    ``backend`` (the registered solver backend of ``settings.backend``; ``backend.stats`` counts its
    events), ``iterate`` (the last accepted or shifted primal-dual point, ``None`` before the first solve),
    ``counters`` (failures and fallbacks of the run).
    """

    def __init__(self, settings: NMPCSettings = NMPCSettings(), params: QuadParams = QuadParams(),
                 limits: InputLimits = InputLimits(), share: bool = False) -> None:
        if not isinstance(settings, NMPCSettings):
            raise ValueError(f"settings must be an NMPCSettings, got {type(settings).__name__}")
        if not isinstance(share, bool):
            raise ValueError(f"share must be a bool, got {share!r}")
        self.settings, self.params, self.limits = settings, params, limits
        if share and _SHARING.get():
            build = BUILD_CACHE.get(settings, params, limits)
            self.ocp, self.backend = build.ocp, build.backend.fork()
        else:
            self.ocp = OCP(settings, params, limits)
            self.backend = registry.backend_class(settings.backend)(self.ocp, settings)
        self.layout = self.ocp.layout
        self.f_d = self.ocp.f_d
        self._u_min, self._u_max = limits.u_min, limits.u_max
        self.counters = {"nmpc_failures": 0, "nmpc_fallbacks": 0, "nmpc_tilt_violations": 0}
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan (warm start) and zero the counters and the backend's statistics."""
        self.iterate: Iterate | None = None
        for key in self.counters:
            self.counters[key] = 0
        self.backend.reset()

    # --- thin access to the OCP (diagnostics, tests) ------------------------------------------------------
    def cold_guess(self, x0: np.ndarray) -> np.ndarray:
        return self.ocp.cold_guess(x0)

    def parameter_vector(self, x0: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
        return self.ocp.parameter_vector(x0, x_ref)

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.ocp.unpack(w)

    def constraint_values(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        return self.ocp.constraint_values(w, p)

    def cost(self, w: np.ndarray, p: np.ndarray) -> float:
        return self.ocp.cost(w, p)

    # --- solve --------------------------------------------------------------------------------------------
    def solve(self, x0, x_ref, neighbours=None) -> NMPCSolution:
        """Solve the NLP (4.53) for feedback state ``x0`` (12,) and reference ``x_ref`` (N+1, 12).

        ``x_ref`` row j is X^ref(k+j) of (4.38); its yaw is unwrapped onto the current yaw
        (:func:`unwrap_yaw_reference`).  A non-finite ``x0``, or one outside :data:`STATE_RANGE`, is
        treated as a solver failure (fallback, counted); a wrongly shaped, non-finite or out-of-range
        reference raises ``ValueError``.  The reported
        ``solve_time`` is the wall time of this whole call (checks, warm start, solver, result), the same
        measure for every backend.  ``neighbours``: the neighbours' predicted positions of an NMPC with
        neighbour avoidance (:meth:`quadlib.control.nmpc.ocp.OCP.parameter_vector`).
        """
        t_start = time.perf_counter()
        N = self.settings.horizon
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (N_STATES,):
            raise ValueError(f"x0 must have shape ({N_STATES},) (state of eq. 3.24), got shape {x0.shape}")
        real = isinstance(x_ref, np.ndarray) and x_ref.dtype.kind in "fiu"
        x_ref = np.asarray(x_ref, dtype=float) if real else finite_array("x_ref", x_ref)
        if x_ref.shape != (N + 1, N_STATES):
            raise ValueError(f"x_ref must have shape (N+1, 12) = ({N + 1}, {N_STATES}) (reference matrix R_X(k) "
                             f"of (4.38), rows = time), got shape {x_ref.shape}")
        if not (np.abs(x_ref) < _STATE_LIMIT).all():              # one pass: non-finite or out of range
            finite_array("x_ref", x_ref)
            raise ValueError(f"x_ref must lie within the NMPC's state range (STATE_RANGE): {out_of_range(x_ref)}")
        shifted = None if self.iterate is None else self.ocp.shift(self.iterate)
        if not (np.abs(x0) < _STATE_LIMIT).all():
            why = f"feedback state out of range: {out_of_range(x0)}" if np.all(np.isfinite(x0)) \
                else "non-finite feedback state"
            return self._fallback(shifted, x0, BackendResult(False, why, 0, None), t_start)
        p = self.ocp.parameter_vector(x0, unwrap_yaw_reference(x_ref, x0[State.PSI]), neighbours)
        try:
            res = self.backend.solve(p, x0, shifted if self.settings.warm_start else None)
        except RuntimeError as exc:  # a backend should catch its solver's errors; this is the safety net
            res = BackendResult(False, "solver exception", 0, None, detail=str(exc))
        it = res.iterate
        cost = float("nan")
        if res.success and it is not None:                # the backend's J_N of it.w if it has one (the same number)
            cost = self.ocp.cost(it.w, p) if res.cost is None else res.cost
        if not (res.success and (res.finite and it is not None or _finite(it)) and math.isfinite(cost)):
            return self._fallback(shifted, x0, res, t_start)
        self.iterate = it
        sol = self._solution(it.w, True, res, t_start, cost, max_tilt=res.max_tilt)
        if sol.tilt_violation > TILT_VIOLATION_TOL:
            self.counters["nmpc_tilt_violations"] += 1
        return sol

    def _solution(self, w: np.ndarray, success: bool, res: BackendResult, t_start: float, cost: float,
                  fallback: bool = False, max_tilt: float | None = None) -> NMPCSolution:
        """The solution of plan ``w``; ``max_tilt``: its largest tilt if known (see ``OCP.tilt_violation``)."""
        X, U = self.ocp.unpack(w)
        u = U[0].clip(self._u_min, self._u_max)  # IPOPT may relax bounds by ~1e-8 (np.clip, the method is cheaper)
        return NMPCSolution(u=u, U=U, X=X, success=success, status=res.status, iterations=res.iterations,
                            solve_time=time.perf_counter() - t_start, cost=cost, fallback=fallback,
                            qp_iterations=res.qp_iterations, tilt_violation=self.ocp.tilt_violation(w, max_tilt))

    def _fallback(self, shifted: Iterate | None, x0: np.ndarray, res: BackendResult,
                  t_start: float) -> NMPCSolution:
        """Failed solve: apply the shifted previous plan (4.58)-(4.59), or hover when there is none."""
        self.counters["nmpc_failures"] += 1
        self.counters["nmpc_fallbacks"] += 1
        if shifted is not None:
            self.iterate = shifted                    # the plan we now follow; duals keep their shift too
            sol = self._solution(shifted.w, False, res, t_start, float("nan"), fallback=True)
            sol.detail = res.detail or "applied the shifted previous plan (4.58)-(4.59)"
            return sol
        ocp, N = self.ocp, self.settings.horizon
        U = np.tile(ocp.u_hover, (N, 1))
        X = np.full((N + 1, N_STATES), np.nan)
        if np.all(np.isfinite(x0)):
            X[0] = x0
            for j in range(N):
                X[j + 1] = np.asarray(ocp.f_d(X[j], U[j])).ravel()
        return NMPCSolution(u=ocp.u_hover.copy(), U=U, X=X, success=False, status=res.status,
                            iterations=res.iterations, solve_time=time.perf_counter() - t_start,
                            cost=float("nan"), fallback=True, qp_iterations=res.qp_iterations,
                            detail=res.detail or "no previous plan: applied the hover input clipped to the bounds")


def _finite(it: Iterate | None) -> bool:
    """Every number of the iterate is finite."""
    return (it is not None and bool(np.isfinite(it.w).all()) and bool(np.isfinite(it.lam_x).all())
            and bool(np.isfinite(it.lam_g).all()))
