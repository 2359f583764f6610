"""``'ipopt'``: the thesis's interior-point solver (MUMPS), the reference backend.

Warm start: primal shift (4.57)-(4.59) plus shifted multipliers with ``warm_start_init_point`` and a small
initial barrier (see :data:`IPOPT_WARM_OPTIONS`).
"""
from __future__ import annotations

from quadlib.control.nmpc.backend import register
from quadlib.control.nmpc.backends.nlpsol import NlpsolBackend

#: IPOPT options for a cold solve (thesis solver, quiet).
IPOPT_COLD_OPTIONS = {"print_level": 0, "sb": "yes"}
#: IPOPT options added for warm-started solves: start from the shifted primal-dual point with a small
#: barrier parameter and tight bound pushes (a few iterations instead of ~14 from the cold guess).
IPOPT_WARM_OPTIONS = {"warm_start_init_point": "yes", "mu_init": 1e-6, "warm_start_bound_push": 1e-6,
                      "warm_start_mult_bound_push": 1e-6, "warm_start_slack_bound_push": 1e-6}


@register
class IpoptBackend(NlpsolBackend):
    """The NLP solved by IPOPT through CasADi's ``nlpsol``."""

    name = "ipopt"
    plugin = "ipopt"

    def options(self, warm: bool) -> dict:
        s = self.settings
        ipopt = {**IPOPT_COLD_OPTIONS, "max_iter": s.max_iter, "tol": s.tol}
        return {"ipopt": {**ipopt, **IPOPT_WARM_OPTIONS} if warm else ipopt}
