"""Exact-penalty line search of the converging SQP iterations (Nocedal & Wright, section 18.3)."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from quadlib.core.casadi_buffer import BufferedCall
from quadlib.core.jit import compile_function

if TYPE_CHECKING:
    from quadlib.control.nmpc.ocp import OCP

#: Full steps below LS_FULL_STEP (1 + ||w||_inf) are taken without a merit test (local convergence
#: region); Armijo constant; smallest step.
LS_FULL_STEP, LS_ARMIJO, LS_ALPHA_MIN = 1e-6, 1e-4, 1e-6


class MeritFunction:
    """Exact-penalty merit of the SQP line search: objective ``f(w)``, violation ``||g(w)||_1`` and ``f'(w) dw``.

    ``f`` and ``g`` are the OCP's own functions (no second definition of the cost); the violation counts
    how far g lies outside ``[lbg, ubg]``.  One compiled function; ``w``, ``p``, ``dw`` are input buffers,
    ``out = [f, ||g||_1, f' dw]`` the output buffer.
    """

    def __init__(self, ocp: OCP, jit: bool) -> None:
        lay = ocp.layout
        W, Pp, DW = ca.MX.sym("w", lay.n_w), ca.MX.sym("p", lay.n_p), ca.MX.sym("dw", lay.n_w)
        J, G = ocp.objective(W, Pp), ocp.constraints(W, Pp)          # mapped over the stages: compact code
        violation = ca.sum1(ca.fmax(ca.DM(ocp.lbg) - G, 0) + ca.fmax(G - ca.DM(ocp.ubg), 0))
        fn = ca.Function("nmpc_merit", [W, Pp, DW], [ca.vertcat(J, violation, ca.jtimes(J, W, DW))])
        self.function, self.how = compile_function(fn) if jit else (fn, "vm: jit=False")
        self.w, self.p, self.dw, self.out = np.zeros(lay.n_w), np.zeros(lay.n_p), np.zeros(lay.n_w), np.zeros(3)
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


def penalty_parameter(mu: float, multipliers: np.ndarray) -> float:
    """The exact-penalty weight: never decreased, above the largest constraint multiplier."""
    return max(mu, 1.1 * float(np.max(np.abs(multipliers), initial=0.0)) + 1e-8)


def backtrack(merit: MeritFunction, w: np.ndarray, dw: np.ndarray, mu: float, phi0: float,
              slope: float) -> tuple[float, int, float]:
    """Armijo backtracking on ``f + mu ||g||_1`` from ``w`` along ``dw``.

    Returns ``(alpha, backtracks, f(w + alpha dw))``.
    """
    alpha, backtracks = 1.0, 0
    while True:
        f_trial, g_trial, _ = merit(w + alpha * dw)
        if f_trial + mu * g_trial <= phi0 + LS_ARMIJO * alpha * min(slope, 0.0) or alpha <= LS_ALPHA_MIN:
            return alpha, backtracks, f_trial
        alpha *= 0.5
        backtracks += 1
