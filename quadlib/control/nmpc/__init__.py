"""Multiple-shooting NMPC of thesis section 4.3, eqs. (4.33)-(4.62), with registered solver backends.

Where things are:

* :mod:`~quadlib.control.nmpc.settings` -- :class:`NMPCSettings` (Table 4.4 defaults, validated),
  :data:`Q_TABLE_4_4`, the solver-option pass-through;
* :mod:`~quadlib.control.nmpc.ocp` -- the one NLP (layout, bounds, the cost (4.40), multiplier maps);
* :mod:`~quadlib.control.nmpc.backend` -- the backend interface and the registry (:data:`BACKENDS`);
* :mod:`~quadlib.control.nmpc.backends` -- one module per backend: ``ipopt`` (the thesis's solver),
  ``fatrop`` (structure-exploiting interior point), ``rti`` (default: real-time iteration, one Gauss-Newton
  SQP step per control period, whose closed loop reproduces IPOPT's), ``sqp`` (the same SQP iterated to
  convergence: the exact NLP optimum);
* :mod:`~quadlib.control.nmpc.sqp_solver`, :mod:`~quadlib.control.nmpc.riccati`,
  :mod:`~quadlib.control.nmpc.linesearch` -- the SQP of ``rti``/``sqp``: Riccati QP kernel, exact-penalty
  line search;
* :mod:`quadlib.core.jit` (below the package) -- C compilation of the small kernels into a private cache;
* :mod:`~quadlib.control.nmpc.core` -- :class:`NMPC` (warm start, fallback, :class:`NMPCSolution`);
* :mod:`~quadlib.control.nmpc.controller` -- :class:`NMPCController`, the closed-loop wrapper.

Solve times, speed-ups and closed-loop differences between the backends are measured by
``python -m quadlib bench`` (``results/bench.json``, README), not stated here.
"""
from quadlib.control.nmpc import backends as _backends  # noqa: F401  (registers the built-in backends)
from quadlib.control.nmpc.backend import Backend, BackendResult, Iterate, available_backends, register
from quadlib.control.nmpc.backend import names as _names
from quadlib.control.nmpc.controller import NMPCController
from quadlib.control.nmpc.core import NMPC, STATE_RANGE, NMPCSolution, unwrap_yaw_reference
from quadlib.control.nmpc.ocp import OCP, TILT_STATES, NLPLayout, shift_stages
from quadlib.control.nmpc.riccati import RiccatiKernel
from quadlib.control.nmpc.settings import (
    CONIC_QP_SOLVERS,
    INPUT_REFERENCES,
    INTEGRATORS,
    MAX_HORIZON,
    MIN_HORIZON,
    Q_TABLE_4_4,
    R_TABLE_4_4,
    RTI_QP_SOLVERS,
    NMPCSettings,
    NeighbourAvoidance,
    available_rti_qp_solvers,
)

#: Names of the registered solver backends (registration order; the thesis's IPOPT first).
BACKENDS = _names()
#: The thesis's solver: the reference the benchmark measures every other backend against.
THESIS_BACKEND = "ipopt"

__all__ = [
    "BACKENDS", "CONIC_QP_SOLVERS", "INPUT_REFERENCES", "INTEGRATORS", "MAX_HORIZON", "MIN_HORIZON", "NMPC",
    "OCP", "Q_TABLE_4_4", "R_TABLE_4_4", "RTI_QP_SOLVERS", "STATE_RANGE", "THESIS_BACKEND", "TILT_STATES", "Backend",
    "BackendResult", "Iterate", "NLPLayout", "NMPCController", "NMPCSettings", "NMPCSolution",
    "NeighbourAvoidance", "RiccatiKernel", "available_backends", "available_rti_qp_solvers", "register",
    "shift_stages", "unwrap_yaw_reference",
]
