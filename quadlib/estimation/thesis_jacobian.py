"""The thesis's hand-written EKF Jacobian (4.77) beside the exact one, dF/dX of (3.30) by CasADi AD (for the
comparison that :mod:`quadlib.estimation.ekf` describes; the filter itself uses neither)."""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from quadlib.core.validate import finite_array
from quadlib.vehicle.model import N_INPUTS, N_STATES, STATE_NAMES, State, casadi_dynamics
from quadlib.vehicle.params import QuadParams


@lru_cache(maxsize=32)
def _continuous_jacobian_function(params: QuadParams) -> ca.Function:
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", N_INPUTS)
    F = casadi_dynamics(params)(x, u)
    return ca.Function("dF_dX", [x, u], [ca.jacobian(F, x)], ["x", "u"], ["A"])


def exact_continuous_jacobian(x, u, params: QuadParams = QuadParams()) -> np.ndarray:
    """A = dF/dX (12, 12) of (3.30) at ``(x, u)`` (the quantity (4.67) defines), by CasADi AD."""
    x = finite_array("x", x, (N_STATES,))
    u = finite_array("u", u, (N_INPUTS,))
    return np.asarray(_continuous_jacobian_function(params)(x, u))


def thesis_jacobian_4_77(x, params: QuadParams = QuadParams()) -> np.ndarray:
    """The hand-written Jacobian A of eq. (4.77), EXACTLY as printed (for comparison only).

    The thesis lists its nonzero entries with 1-based indices A_{i,j}; entry A_{i,j} is stored here at
    ``[i - 1, j - 1]``.  It depends on the state only (no thrust term).  It is *not* dF/dX of (3.30): see
    :func:`jacobian_comparison`.
    """
    x = finite_array("x", x, (N_STATES,))
    p = params
    phi, theta = x[State.PHI], x[State.THETA]
    pr, qr, rr = x[State.P], x[State.Q], x[State.R]
    sf, cf, tt, ct, st = np.sin(phi), np.cos(phi), np.tan(theta), np.cos(theta), np.sin(theta)
    printed = {  # (i, j) 1-based, as in (4.77)
        (1, 4): 1.0,
        (2, 5): 1.0,
        (3, 6): 1.0,
        (7, 8): -(p.Iz - p.Iy) / p.Ix * rr,
        (7, 9): -(p.Iz - p.Iy) / p.Ix * qr,
        (8, 7): -(p.Ix - p.Iz) / p.Iy * rr,
        (8, 9): -(p.Ix - p.Iz) / p.Iy * pr,
        (9, 7): -(p.Iy - p.Ix) / p.Iz * qr,
        (9, 8): -(p.Iy - p.Ix) / p.Iz * pr,
        (10, 7): 1.0,
        (10, 8): sf * tt,
        (10, 9): cf * tt,
        (10, 10): cf * tt * qr,
        (10, 11): -sf * tt * rr,
        (11, 8): cf,
        (11, 9): -sf,
        (11, 10): -sf * qr - cf * rr,
        (12, 8): sf / ct,
        (12, 9): cf / ct,
        (12, 10): cf / ct * qr - sf / ct * rr,
        (12, 11): (sf * st * qr + cf * st * rr) / ct ** 2,
    }
    A = np.zeros((N_STATES, N_STATES))
    for (i, j), value in printed.items():
        A[i - 1, j - 1] = value
    return A


#: State order the thesis's (4.77) appears to use: rates (p q r) at 7-9, angles (phi theta psi) at 10-12.
THESIS_4_77_APPARENT_ORDER = (State.X, State.Y, State.Z, State.XDOT, State.YDOT, State.ZDOT,
                              State.P, State.Q, State.R, State.PHI, State.THETA, State.PSI)


def _entry_name(i: int, j: int) -> str:
    return f"d({STATE_NAMES[i]}')/d({STATE_NAMES[j]})"


def _differences(A_thesis: np.ndarray, A_exact: np.ndarray, atol: float, order) -> list[dict]:
    out = []
    for a in range(N_STATES):
        for b in range(N_STATES):
            if abs(A_thesis[a, b] - A_exact[a, b]) > atol:
                i, j = order[a], order[b]
                out.append({"thesis_index": (a + 1, b + 1), "entry": _entry_name(i, j),
                            "thesis": float(A_thesis[a, b]), "exact": float(A_exact[a, b]),
                            "kind": ("missing" if A_thesis[a, b] == 0.0 else
                                     "spurious" if A_exact[a, b] == 0.0 else "wrong value")})
    return out


def jacobian_comparison(x, u, params: QuadParams = QuadParams(), atol: float = 1e-12) -> dict:
    """Compare the printed Jacobian (4.77) with the exact dF/dX of (3.30) at ``(x, u)``.

    Returns a dict (JSON-able) with

    * ``max_abs_diff`` and ``differing_entries`` for (4.77) read in the state order of (3.24), each entry a
      dict ``{thesis_index (1-based), entry (e.g. "d(xdot')/d(theta)" for the row-xdot derivative of
      (3.30) with respect to theta), thesis, exact, kind}`` with kind ``missing`` / ``spurious`` /
      ``wrong value``;
    * the same under the reading that (4.77) swapped the angles and the rates
      (``THESIS_4_77_APPARENT_ORDER``): ``max_abs_diff_reordered``, ``differing_entries_reordered``;
    * ``A_thesis``, ``A_exact`` as nested lists.

    Choose a generic point (nonzero angles, rates and thrust): at hover many entries vanish on both sides.
    """
    A_thesis = thesis_jacobian_4_77(x, params)
    A_exact = exact_continuous_jacobian(x, u, params)
    natural = tuple(State)
    perm = list(THESIS_4_77_APPARENT_ORDER)
    A_exact_reordered = A_exact[np.ix_(perm, perm)]  # exact Jacobian written in the thesis's apparent order
    diff = _differences(A_thesis, A_exact, atol, natural)
    diff_r = _differences(A_thesis, A_exact_reordered, atol, THESIS_4_77_APPARENT_ORDER)
    return {
        "max_abs_diff": float(np.max(np.abs(A_thesis - A_exact))),
        "n_differing": len(diff),
        "differing_entries": diff,
        "max_abs_diff_reordered": float(np.max(np.abs(A_thesis - A_exact_reordered))),
        "n_differing_reordered": len(diff_r),
        "differing_entries_reordered": diff_r,
        "A_thesis": A_thesis.tolist(),
        "A_exact": A_exact.tolist(),
    }


