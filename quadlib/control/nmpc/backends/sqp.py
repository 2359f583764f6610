"""``'sqp'``: the SQP of ``'rti'`` iterated to convergence every period: the exact NLP optimum.

Exact-Hessian (Newton) steps on the Riccati kernel (Gauss-Newton when a Newton step is unusable) and an
exact-penalty line search.  When the Riccati solver does not apply (an active tilt bound) or SQP does not
converge within :data:`~quadlib.control.nmpc.sqp_solver.SQP_MAX_STEPS` steps, IPOPT solves the NLP from
the SQP iterate (``stats['nlp_backups']``), so a success is always a converged solution.
"""
from __future__ import annotations

from quadlib.control.nmpc.backend import register
from quadlib.control.nmpc.sqp_solver import SQPBackend


@register
class SQPNewtonBackend(SQPBackend):
    """Converged SQP with Newton steps and an IPOPT backup."""

    name = "sqp"
    exact_hessian = True
    converge_every_call = True
    conic_fallback = False
