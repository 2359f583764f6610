"""``'rti'`` (default): real-time iteration, one SQP step per control period (Diehl et al.).

The cost is a linear least-squares term, so its Gauss-Newton Hessian is the exact, constant cost Hessian;
the dynamics are linearised at the shifted previous plan and the QP is solved by the Riccati kernel
(``rti_qp_solver='riccati'``, :mod:`quadlib.control.nmpc.riccati`): in the closed loop the active set is
almost always empty, so one Riccati solve per period.  QPs with an active tilt bound (4.62), which the
Riccati solver does not handle, go to the general sparse QP solver ``fallback_qp_solver`` (PIQP; counted
in ``stats['conic_fallbacks']``).  The very first call (no previous plan) iterates the SQP (line search)
to convergence, so that the real-time iterations start from a converged plan.  A period whose QP step
reaches a tilt bound is handed to the backup IPOPT, warm-started from the shifted plan (far from the
reference one linearised step is not enough; counted in ``stats['escalations']``).
"""
from __future__ import annotations

from quadlib.control.nmpc.backend import register
from quadlib.control.nmpc.sqp_solver import SQPBackend


@register
class RTIBackend(SQPBackend):
    """Real-time iteration: Gauss-Newton SQP, one step per call after the first."""

    name = "rti"
    exact_hessian = False
    converge_every_call = False
    conic_fallback = True
    escalate_at_tilt_bound = True
