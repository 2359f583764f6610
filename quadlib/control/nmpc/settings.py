"""Settings of the NMPC of section 4.3 (defaults: thesis Table 4.4), validated when they are made."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import casadi as ca
import numpy as np

from quadlib.control.nmpc import backend as registry
from quadlib.core.validate import finite_scalar, positive, positive_int, psd_matrix, spd_matrix
from quadlib.vehicle.model import N_INPUTS, N_STATES

INTEGRATORS = ("euler", "rk4")
#: What the input weight R of (4.40) is measured from (see NMPCSettings.input_reference).
INPUT_REFERENCES = ("zero", "hover")
#: General sparse QP solvers (CasADi ``conic`` plugins) usable by the RTI/SQP backends.
CONIC_QP_SOLVERS = ("hpipm", "osqp", "qrqp", "piqp", "proxqp")
#: QP solvers of the RTI/SQP backends: ``'riccati'`` (:class:`~quadlib.control.nmpc.riccati.RiccatiKernel`,
#: structure-exploiting) or a general CasADi ``conic`` plugin.
RTI_QP_SOLVERS = ("riccati",) + CONIC_QP_SOLVERS
#: Thesis Table 4.4 weights, 12-entry reading of the printed diag(1,...,1,0): ones on x..q, 0 on the yaw
#: rate r (the thesis prints 11 entries for 12 states).
Q_TABLE_4_4 = (1.0,) * 11 + (0.0,)
R_TABLE_4_4 = (1.0, 1.0, 1.0, 1.0)
#: Horizons N accepted: N = 1 cannot work (X_0 is pinned, so J_N = ||X_0 - Xref_0||_Q^2 + ||U_0||_R^2 and
#: the optimal control is always U_0 = U_ref); MAX_HORIZON (100 s of prediction at Table 4.4's 50 ms) bounds
#: the memory and time of building the NLP, which grow linearly in N (the README lists the measured cost).
MIN_HORIZON, MAX_HORIZON = 2, 2000
#: Default exact-penalty weight of the soft tilt bounds (4.62) [1/rad]: above the tilt-bound multipliers of
#: the hard problem up to ~100 m initial errors (measured: 2.2e3 at N = 100 for a 100 m error), so the soft
#: and hard solutions agree whenever the hard problem is feasible in that range.
TILT_PENALTY = 1e4
#: Types accepted as solver option values (besides one level of nested plugin dicts, e.g. ``{"ipopt": {...}}``).
_OPTION_SCALARS = (bool, int, float, str, np.integer, np.floating)


#: Default exact-penalty weight of the soft neighbour-distance constraints [1/m^2] (see NeighbourAvoidance).
DISTANCE_PENALTY = 1e3


@dataclass(frozen=True)
class NeighbourAvoidance:
    """Soft minimum distance of the NMPC's plan to its neighbours' predicted trajectories (beyond the thesis).

    Every planned position r_{j+1} (j = 0..N-1) keeps ||r_{j+1} - q_{m,j+1}|| >= ``min_distance`` from each of
    up to ``neighbours`` predicted neighbour positions q_m, which enter the NLP as parameters (one build serves
    every period); the constraint is soft, in squared metres, with an exact L1 penalty (as the tilt bounds),
    so the NLP stays feasible (:mod:`quadlib.control.nmpc.ocp`).

    Attributes
    ----------
    neighbours : M, how many neighbour trajectories the NLP holds (>= 1; unused rows are switched off)
    min_distance : d_min [m], > 0
    penalty : exact-penalty weight rho_d [1/m^2] on the violation d_min^2 - ||r - q||^2, > 0
    """

    neighbours: int
    min_distance: float
    penalty: float = DISTANCE_PENALTY

    def __post_init__(self) -> None:
        object.__setattr__(self, "neighbours", positive_int("NeighbourAvoidance.neighbours", self.neighbours))
        object.__setattr__(self, "min_distance", positive("NeighbourAvoidance.min_distance", self.min_distance))
        object.__setattr__(self, "penalty", positive("NeighbourAvoidance.penalty", self.penalty))


def available_rti_qp_solvers() -> tuple[str, ...]:
    """QP solvers of :data:`RTI_QP_SOLVERS` usable with the installed CasADi."""
    return tuple(q for q in RTI_QP_SOLVERS if q == "riccati" or ca.has_conic(q))


@dataclass(frozen=True)
class NMPCSettings:
    """Settings of the NMPC of section 4.3 (defaults: thesis Table 4.4).

    Attributes
    ----------
    dt : sampling time T of (4.47) = length of one shooting interval [s] (Table 4.4: 0.05 s)
    horizon : number of shooting intervals N (Table 4.4: 100, i.e. a 5 s prediction horizon), from
        :data:`MIN_HORIZON` = 2 (with N = 1 the cost cannot depend on the control) to :data:`MAX_HORIZON`
    Q : the 12 diagonal entries of the state weight of (4.40)-(4.41), order of (3.24), units
        [1/unit(state)^2].  Default: Table 4.4's ``diag(1,...,1,0)`` printed with 11 entries for 12 states,
        read as ones on x..q and 0 on the yaw rate r.  Must be >= 0 (positive semi-definite).
    R : the 4 diagonal entries of the input weight of (4.40), [1/N^2, 1/(N m)^2 x3]; must be > 0
        (positive definite).  Table 4.4: ``diag(1,1,1,1)``.
    integrator : prediction model ``'euler'`` (thesis eq. 4.47) or ``'rk4'`` (one RK4 step per interval)
    backend : a registered solver backend (:data:`quadlib.control.nmpc.BACKENDS`): ``'ipopt'`` (thesis),
        ``'fatrop'`` (same NLP, structure-exploiting interior point), ``'rti'`` (default: real-time
        iteration, one Gauss-Newton SQP step per control period; the fastest backend whose closed loop
        reproduces IPOPT's) or ``'sqp'`` (the same SQP iterated to convergence: exact-Hessian Newton steps,
        the exact NLP optimum)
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
    rti_qp_solver : QP solver of ``'rti'``/``'sqp'``: ``'riccati'`` (default; Riccati recursion with an
        active set on the input bounds) or a CasADi ``conic`` plugin of :data:`CONIC_QP_SOLVERS`
        (Gauss-Newton Hessian)
    fallback_qp_solver : ``conic`` plugin that solves the QP when the Riccati solver cannot (a tilt bound
        (4.62) is active, or the active set does not settle)
    jit : C-compile the Riccati solver and the merit function (once, cached, see
        :func:`quadlib.core.jit.compile_function`); without a compiler they run, slower, in
        CasADi's virtual machine with the same results
    input_reference : what the input term of (4.40) penalises: ``'zero'`` = ||U||_R^2 as printed (thesis;
        with the free end state it leaves a small constant altitude offset), or ``'hover'`` =
        ||U - U_hover||_R^2 with U_hover = [m g, 0, 0, 0] (not in the thesis; removes it)
    tilt_penalty : exact (L1) penalty weight rho on the slacks of the soft tilt bounds (4.62) [1/rad], > 0
        (default :data:`TILT_PENALTY`): the tilt bounds are soft so that the NLP is feasible from any state
        (see :mod:`quadlib.control.nmpc.ocp`); the thesis's bounds are hard
    solver_options : CasADi ``nlpsol`` options passed through to the NLP solver (as do-mpc's
        ``nlpsol_opts``), merged over ours: top-level CasADi options and the plugin's own dict, e.g.
        ``{"ipopt": {"linear_solver": "mumps"}}`` or, flat, ``{"ipopt.max_iter": 50}``.  They go to IPOPT
        for ``'ipopt'`` (and the IPOPT backup of ``'rti'``/``'sqp'``), to FATROP for ``'fatrop'``.  Values
        must be bool, int, float, str or lists of these; names the solver does not know are rejected when
        the NMPC is built.
    avoidance : :class:`NeighbourAvoidance` (soft minimum distance to neighbours' predicted trajectories) or
        ``None`` (default, the thesis's NLP).  The Riccati QP solver handles input bounds only, so with
        avoidance the RTI/SQP backends need a general QP solver (``rti_qp_solver`` of
        :data:`CONIC_QP_SOLVERS`)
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
    tilt_penalty: float = TILT_PENALTY
    solver_options: dict = field(default_factory=dict)
    avoidance: NeighbourAvoidance | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", positive("NMPCSettings.dt", self.dt))
        horizon = positive_int("NMPCSettings.horizon", self.horizon, MIN_HORIZON)
        if horizon > MAX_HORIZON:
            raise ValueError(f"NMPCSettings.horizon must be <= {MAX_HORIZON} (memory and time of building the "
                             f"NLP grow with N), got {self.horizon!r}")
        object.__setattr__(self, "horizon", horizon)
        object.__setattr__(self, "Q", _diagonal("NMPCSettings.Q", self.Q, N_STATES, definite=False))
        object.__setattr__(self, "R", _diagonal("NMPCSettings.R", self.R, N_INPUTS, definite=True))
        _choice("NMPCSettings.integrator", self.integrator, INTEGRATORS)
        names, available = registry.names(), registry.available_backends()
        if not isinstance(self.backend, str) or self.backend not in names:
            raise ValueError(f"NMPCSettings.backend must be one of {list(names)} (available in this CasADi "
                             f"{ca.__version__}: {list(available)}), got {self.backend!r}")
        if self.backend not in available:
            raise ValueError(f"NMPCSettings.backend={self.backend!r} is not available in the installed CasADi "
                             f"{ca.__version__}; available backends: {list(available)}")
        object.__setattr__(self, "max_iter", positive_int("NMPCSettings.max_iter", self.max_iter))
        object.__setattr__(self, "tol", positive("NMPCSettings.tol", self.tol))
        _flag("NMPCSettings.warm_start", self.warm_start)
        if not isinstance(self.rti_qp_solver, str) or self.rti_qp_solver not in RTI_QP_SOLVERS:
            raise ValueError(f"NMPCSettings.rti_qp_solver must be one of {list(RTI_QP_SOLVERS)} (available: "
                             f"{list(available_rti_qp_solvers())}), got {self.rti_qp_solver!r}")
        _choice("NMPCSettings.input_reference", self.input_reference, INPUT_REFERENCES)
        _choice("NMPCSettings.fallback_qp_solver", self.fallback_qp_solver, CONIC_QP_SOLVERS)
        _flag("NMPCSettings.jit", self.jit)
        object.__setattr__(self, "tilt_penalty", positive("NMPCSettings.tilt_penalty", self.tilt_penalty))
        object.__setattr__(self, "solver_options", solver_options("NMPCSettings.solver_options",
                                                                  self.solver_options))
        if self.avoidance is not None:
            if not isinstance(self.avoidance, NeighbourAvoidance):
                raise ValueError(f"NMPCSettings.avoidance must be a NeighbourAvoidance or None, "
                                 f"got {type(self.avoidance).__name__}")
        registry.backend_class(self.backend).check_settings(self)

    @property
    def horizon_s(self) -> float:
        """Prediction horizon length N T [s] (Table 4.4: 5 s)."""
        return self.horizon * self.dt


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


def _flag(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be a bool, got {value!r}")


def _diagonal(name: str, value: Any, n: int, definite: bool) -> tuple[float, ...]:
    """Validate ``n`` real diagonal weight entries (PSD or PD) and return them as a tuple of floats."""
    if isinstance(value, (str, bytes, Mapping)) or not np.iterable(value):
        raise ValueError(f"{name} must be the {n} diagonal entries of a weight matrix, got {value!r}")
    if np.ndim(value) != 1 or len(value) != n:
        raise ValueError(f"{name} must be the {n} diagonal entries of a weight matrix, got shape "
                         f"{np.shape(value)}")
    arr = np.array([finite_scalar(f"{name}[{i}]", v) for i, v in enumerate(value)])   # no complex, no str
    (spd_matrix if definite else psd_matrix)(name, arr, n)
    return tuple(float(v) for v in arr)


def _option_value(name: str, value: Any) -> Any:
    """One solver option value: a finite real, bool, str, or a list of these."""
    if isinstance(value, (list, tuple)):
        return [_option_value(f"{name}[{i}]", v) for i, v in enumerate(value)]
    if not isinstance(value, _OPTION_SCALARS):
        raise ValueError(f"{name} must be a bool, int, float, str or a list of these, got {value!r} "
                         f"({type(value).__name__})")
    if isinstance(value, (float, np.floating)) and not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value.item() if isinstance(value, (np.integer, np.floating)) else value


def solver_options(name: str, value: Any) -> dict:
    """Validate a CasADi options dict (flat ``'plugin.option'`` names are nested); a new plain dict."""
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a dict of solver options, got {value!r} ({type(value).__name__})")
    out: dict = {}
    for key, v in value.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"{name} keys must be option names (non-empty str), got {key!r}")
        plugin, dot, option = key.partition(".")
        if dot:
            out.setdefault(plugin, {})
            if not isinstance(out[plugin], dict):
                raise ValueError(f"{name}[{key!r}] conflicts with the option {plugin!r} given as a value")
            out[plugin][option] = _option_value(f"{name}[{key!r}]", v)
        elif isinstance(v, Mapping):
            nested = solver_options(f"{name}[{key!r}]", v)
            if any(isinstance(x, dict) for x in nested.values()):
                raise ValueError(f"{name}[{key!r}] may hold option values only, not further dicts")
            out.setdefault(key, {})
            if not isinstance(out[key], dict):
                raise ValueError(f"{name}[{key!r}] conflicts with the option {key!r} given as a value")
            out[key].update(nested)
        else:
            out[key] = _option_value(f"{name}[{key!r}]", v)
    return out


def merge_options(defaults: Mapping, overrides: Mapping) -> dict:
    """``defaults`` with ``overrides`` merged over them (plugin dicts merged one level deep)."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in defaults.items()}
    for k, v in overrides.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = dict(v) if isinstance(v, Mapping) else v
    return out
