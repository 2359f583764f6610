"""``'fatrop'``: the same NLP solved by FATROP (structure-exploiting interior point, Riccati-based linear
algebra) with the stage structure given explicitly (``structure_detection='manual'``).

FATROP's CasADi interface takes only a primal initial guess; see :data:`FATROP_WARM_OPTIONS` for the warm
solve.  A warm solve that fails is retried once with the cold options (robust barrier) before it counts
as a failure.  FATROP runs in a child process whose calls are watched by a timeout
(:mod:`quadlib.control.nmpc.backends.isolated`): on some far-off-nominal problems it cannot solve, FATROP
1.1.8 never returns.
"""
from __future__ import annotations

from quadlib.control.nmpc.backend import register
from quadlib.control.nmpc.backends.nlpsol import NlpsolBackend

#: FATROP options added for warm-started solves.  FATROP takes no dual guess through CasADi, so its bound
#: multipliers start far from the (mostly inactive) optimum and the fraction-to-boundary rule limits how
#: fast they can shrink; starting the barrier at (almost) zero and pushing the shifted primal guess only
#: 1e-10 into the bounds lets the warm solve converge in a few iterations instead of ~9 at N = 100.
FATROP_WARM_OPTIONS = {"mu_init": 1e-16, "bound_push": 1e-10, "bound_frac": 1e-10}


@register
class FatropBackend(NlpsolBackend):
    """The NLP solved by FATROP through CasADi's ``nlpsol``, stage structure given."""

    name = "fatrop"
    plugin = "fatrop"
    retry_warm_failures_cold = True
    checks_options_on_call = True
    #: FATROP can loop forever on some problems it cannot solve: it runs in a child process, watched.
    isolate = True

    def options(self, warm: bool) -> dict:
        s = self.settings
        fatrop = {"print_level": 0, "max_iter": s.max_iter, "tolerance": s.tol}
        return {"structure_detection": "manual", **self.ocp.layout.stage_sizes,
                "fatrop": {**fatrop, **FATROP_WARM_OPTIONS} if warm else fatrop}
