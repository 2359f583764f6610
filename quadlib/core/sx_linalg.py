"""Small dense linear algebra on CasADi SX matrices, written out (no pivoting, no branches), so that the
expressions can be differentiated, code-generated and compiled with the kernels that use them: the Riccati
stage of the NMPC (:mod:`quadlib.control.nmpc.riccati`) and the EKF's gain and covariance check
(:mod:`quadlib.estimation.ekf_steps`)."""
from __future__ import annotations

import casadi as ca


def cholesky_forward(M: ca.SX, rhs: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Explicit Cholesky ``M = L L'`` of a small SPD SX matrix; returns ``(L, L^{-1} rhs)``.

    A matrix that is not positive definite gives NaN (square root of a negative number), which the
    caller detects numerically.
    """
    n = M.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = ca.sqrt(s)
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s / L[j][j]
    cols = []
    for c in range(rhs.shape[1]):
        y = [None] * n
        for i in range(n):
            s = rhs[i, c]
            for k in range(i):
                s = s - L[i][k] * y[k]
            y[i] = s / L[i][i]
        cols.append(ca.vertcat(*y))
    Lm = ca.SX(n, n)
    for i in range(n):
        for j in range(i + 1):
            Lm[i, j] = L[i][j]
    return Lm, ca.horzcat(*cols)


def back_substitute(L: ca.SX, Y: ca.SX) -> ca.SX:
    """Solve ``L' X = Y`` for a lower-triangular SX ``L`` (explicit back substitution)."""
    n = L.shape[0]
    cols = []
    for c in range(Y.shape[1]):
        z = [None] * n
        for i in reversed(range(n)):
            s = Y[i, c]
            for k in range(i + 1, n):
                s = s - L[k, i] * z[k]
            z[i] = s / L[i, i]
        cols.append(ca.vertcat(*z))
    return ca.horzcat(*cols)
