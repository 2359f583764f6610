"""Structure-exploiting QP of the RTI / SQP backends: one Riccati solve of the SQP step, as ONE function.

Why: the general sparse QP solvers spend most of an RTI step in the QP, and CasADi's HPIPM interface
bounds every variable with +-1e8, allocates per call and takes no dual warm start.  The Riccati kernel
exploits what the generic solvers cannot: A_j has 38 and B_j 6 nonzeros out of 144 and 48, Q and R are
diagonal, and in the closed loop almost no input bound is active, so one solve is one backward and one
forward sweep, compiled once (:func:`~quadlib.core.jit.compile_function`) and called through
CasADi's buffer interface.  ``python -m quadlib bench`` measures it against the general QP solver
(``'rti:piqp'``).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from quadlib.control.nmpc.ocp import AS_TOL, OCP, TILT_STATES, strided_view
from quadlib.core.casadi_buffer import BufferedCall
from quadlib.core.jit import compile_function
from quadlib.core.sx_linalg import back_substitute, cholesky_forward
from quadlib.vehicle.model import N_INPUTS, N_STATES


class RiccatiKernel:
    """One Riccati solve of the RTI/SQP quadratic program of the multiple-shooting NLP, as ONE function.

    The QP of an SQP step at the linearisation point ``w`` (stage-wise ``X_j, U_j``) is, in step form
    ``dX_j, dU_j``::

        min  sum_j 1/2 [dX;dU]' H_j [dX;dU] + [q_j; r_j]' [dX; dU]
        s.t. dX_0 = X(k) - X_0,   dX_{j+1} = A_j dX_j + B_j dU_j + d_j,   some dU_j components fixed

    with A_j, B_j the Jacobians of f of (4.47) at (X_j, U_j), d_j = f(X_j, U_j) - X_{j+1} (minus the gap),
    [q_j; r_j] the gradient of the stage cost (4.40) and ``H_j`` its Hessian (the Gauss-Newton Hessian,
    ``exact_hessian=False``) or the exact Hessian of the Lagrangian, plus ``d2(lambda_{j+1}' f)/d(X_j, U_j)^2``
    (``exact_hessian=True``, costates ``lambda`` as input).  Inputs on an active bound are fixed
    (``free = 0``, step ``fix``) by masking, which keeps every matrix's structure fixed.

    It is solved by the backward Riccati recursion (a ``mapaccum`` of one stage function, P_N = 0: no
    terminal cost) and a forward roll-out (another ``mapaccum``), which also returns the costates
    ``lambda_j = P_j dX_j + p_j`` (the multipliers of the linearised dynamics) and the multipliers of the
    fixed inputs.  The stage functions are CasADi SX (structural zeros of A_j, B_j and the diagonal
    weights are exploited symbolically).

    The tilt bounds (4.62) are not part of this QP: its step sets every tilt slack to 0, and the caller
    checks the new tilts (a step that violates them is solved by the general QP solver instead).

    ``w``/``p``/``free``/``fix``/``lam`` are NumPy input buffers (``u_lower``/``u_upper``, the input bounds
    (4.61) widened by ``AS_TOL``, constant ones); ``w_new`` (= w + dw), ``costate`` (N+1, 12), ``lam_g`` (the
    multipliers of g of these costates, :meth:`~quadlib.control.nmpc.ocp.OCP.lam_g_of_costates`), ``nu`` (N, 4)
    (minus the gradient of the Lagrangian w.r.t. U: the bound multipliers of the fixed inputs, CasADi's sign
    convention), ``cost`` (the objective at ``w_new``: J_N of (4.42), its slacks being 0), ``max_tilt``
    (:meth:`~quadlib.control.nmpc.ocp.OCP.max_tilt` of ``w_new``) and ``beyond`` (how many inputs of
    ``w_new`` lie below ``u_lower`` or above ``u_upper``) are output buffers, ``u_new`` (N, 4) a view of the
    U_j of ``w_new``.  ``w_new`` and ``lam_g`` are two parts of one buffer, so that one pass checks them.
    """

    def __init__(self, ocp: OCP, exact_hessian: bool, jit: bool, tag: str) -> None:
        nx, nu, N = N_STATES, N_INPUTS, ocp.horizon
        self.horizon, self.exact_hessian = N, exact_hessian
        f_d, stage_cost = ocp.f_d, ocp.stage_cost

        # --- backward stage: (P_{j+1}, p_{j+1}) -> (P_j, p_j), feedback K_j, k_j ------------------
        x, xn, xr = (ca.SX.sym(s, nx) for s in ("x", "xn", "xr"))
        u, free, fix = (ca.SX.sym(s, nu) for s in ("u", "free", "fix"))
        lam1 = ca.SX.sym("lam1", nx)
        acc = ca.SX.sym("acc", nx * nx + nx)
        P, p = ca.reshape(acc[:nx * nx], nx, nx), acc[nx * nx:]
        fx = f_d(x, u)
        A, B = ca.jacobian(fx, x), ca.jacobian(fx, u)
        d = fx - xn
        H, grad = ca.hessian(stage_cost(x, u, xr), ca.vertcat(x, u))          # of (4.40)
        q, r = grad[:nx], grad[nx:]
        Qh, Sh, Rh = H[:nx, :nx], H[nx:, :nx], H[nx:, nx:]
        if exact_hessian:
            Hl = ca.hessian(ca.dot(lam1, fx), ca.vertcat(x, u))[0]
            S_lag, R_lag = Hl[nx:, :nx], Hl[nx:, nx:]
            Qh, Sh, Rh = Qh + Hl[:nx, :nx], Sh + S_lag, Rh + R_lag
        F, Fc = ca.diag(free), ca.diag(1 - free)
        fixed_step = (1 - free) * fix
        Bm = ca.mtimes(B, F)
        d_eff = d + ca.mtimes(B, fixed_step)
        r_eff = r + ca.mtimes(Rh, fixed_step)
        q_eff = q + ca.mtimes(Sh.T, fixed_step)
        s_vec = ca.mtimes(P, d_eff) + p
        PA = ca.mtimes(P, A)
        Quu = ca.mtimes([F, Rh, F]) + Fc + ca.mtimes([Bm.T, P, Bm])
        Qux = ca.mtimes(F, Sh) + ca.mtimes(Bm.T, PA)
        Qxx = Qh + ca.mtimes(A.T, PA)
        qu = free * (r_eff + ca.mtimes(B.T, s_vec)) - fixed_step
        qx = q_eff + ca.mtimes(A.T, s_vec)
        L, Y = cholesky_forward(Quu, ca.horzcat(Qux, qu))
        Yx, yq = Y[:, :nx], Y[:, nx]
        P_new = ca.densify(ca.tril2symm(ca.tril(Qxx - ca.mtimes(Yx.T, Yx))))   # lower triangle only
        p_new = qx - ca.mtimes(Yx.T, yq)
        KK = -back_substitute(L, ca.horzcat(Yx, yq))                           # [K_j, k_j]
        ins = [acc, x, u, xn, xr, free, fix] + ([lam1] if exact_hessian else [])
        outs = [ca.vertcat(ca.vec(P_new), p_new), ca.vec(A), ca.vec(B), d, ca.vec(KK), acc]
        if exact_hessian:
            outs.append(ca.vec(ca.densify(ca.horzcat(S_lag, R_lag))))
        backward = ca.Function(f"{tag}_bw", ins, outs)

        # --- forward stage: dX_j -> dX_{j+1}, dU_j, lambda_{j+1}, multipliers of the inputs ----------
        dx = ca.SX.sym("dx", nx)
        Av, Bv, dv = ca.SX.sym("A", nx * nx), ca.SX.sym("B", nx * nu), ca.SX.sym("d", nx)
        KKv, acc1 = ca.SX.sym("KK", nu * (nx + 1)), ca.SX.sym("acc1", nx * nx + nx)
        SRv = ca.SX.sym("SR", nu * (nx + nu))
        A_, B_ = ca.reshape(Av, nx, nx), ca.reshape(Bv, nx, nu)
        KK_ = ca.reshape(KKv, nu, nx + 1)
        P1, p1 = ca.reshape(acc1[:nx * nx], nx, nx), acc1[nx * nx:]
        du = ca.mtimes(KK_[:, :nx], dx) + KK_[:, nx]
        dxn = ca.mtimes(A_, dx) + ca.mtimes(B_, du) + dv
        lam_next = ca.mtimes(P1, dxn) + p1
        H_f, grad_f = ca.hessian(stage_cost(x, u, xr), ca.vertcat(x, u))
        S_f, R_f = H_f[nx:, :nx], H_f[nx:, nx:]
        if exact_hessian:
            SR = ca.reshape(SRv, nu, nx + nu)
            S_f, R_f = S_f + SR[:, :nx], R_f + SR[:, nx:]
        grad_u = grad_f[nx:] + ca.mtimes(S_f, dx) + ca.mtimes(R_f, du)        # linearised stage gradient
        grad_u = grad_u + ca.mtimes(B_.T, lam_next)
        f_ins = [dx, Av, Bv, dv, KKv, acc1, x, u, xr] + ([SRv] if exact_hessian else [])
        forward = ca.Function(f"{tag}_fw", f_ins, [dxn, du, lam_next, -grad_u])

        # --- the whole solve (MX): stage data from w and p, backward then forward sweep -------------
        lay = ocp.layout
        W, Pp = ca.MX.sym("w", lay.n_w), ca.MX.sym("p", lay.n_p)
        FREE, FIX, LAM = ca.MX.sym("free", nu * N), ca.MX.sym("fix", nu * N), ca.MX.sym("lam", nx * N)
        X, U, S = ocp.stages(W)
        XR = ocp.parameters(Pp)[1][:, :N]
        rev = list(range(N - 1, -1, -1))
        b_args = [ca.MX.zeros(nx * nx + nx, 1), X[:, rev], U[:, rev], X[:, 1:][:, rev], XR[:, rev],
                  ca.reshape(FREE, nu, N)[:, rev], ca.reshape(FIX, nu, N)[:, rev]]
        if exact_hessian:
            b_args.append(ca.reshape(LAM, nx, N)[:, rev])
        b_out = backward.mapaccum(f"{tag}_bwN", N)(*b_args)
        acc_all, Am, Bm_, dm, KKm, acc_in = (b_out[i][:, rev] for i in range(6))
        P0 = ca.reshape(acc_all[:nx * nx, 0], nx, nx)
        p0 = acc_all[nx * nx:, 0]
        dx0 = ocp.parameters(Pp)[0] - X[:, 0]                        # linearised (4.49), first row
        f_args = [dx0, Am, Bm_, dm, KKm, acc_in, X[:, :N], U, XR] + ([b_out[6][:, rev]] if exact_hessian else [])
        DXn, DU, LAMn, NU = forward.mapaccum(f"{tag}_fwN", N)(*f_args)
        X_new, U_new = X + ca.horzcat(dx0, DXn), U + DU
        W_new = ocp.join(X_new, U_new, ca.MX.zeros(S.shape))            # tilt slacks -> 0
        costate = ca.horzcat(ca.mtimes(P0, dx0) + p0, LAMn)
        # what the caller tests next, computed here while the numbers are at hand (the same operations as in NumPy):
        lam_g = ca.MX.zeros(lay.n_g, 1)                                # ocp.lam_g_of_costates(costate)
        lam_g[lay.costate.ravel().tolist()] = -ca.vec(costate)
        max_tilt = ca.mmax(ca.fabs(X_new[list(TILT_STATES), 1:]))        # ocp.max_tilt(W_new)
        LO, HI = ca.MX.sym("lower", nu * N), ca.MX.sym("upper", nu * N)   # the bounds -+ AS_TOL
        beyond = ca.sum1(ca.sum2((U_new < ca.reshape(LO, nu, N)) + (U_new > ca.reshape(HI, nu, N))))
        m_ins = [W, Pp, FREE, FIX, LO, HI] + ([LAM] if exact_hessian else [])
        fn = ca.Function(tag, m_ins, [W_new, ca.densify(lam_g), ca.vec(costate), ca.vec(NU), ocp.objective(W_new, Pp),
                                      max_tilt, beyond])
        self.instructions = {"backward_stage": backward.n_instructions(), "forward_stage": forward.n_instructions()}
        self.function, self.how = compile_function(fn) if jit else (fn, "vm: jit=False")

        # --- buffers (the compiled function reads and writes these arrays in place) ---------------
        self.w, self.p = np.zeros(lay.n_w), np.zeros(lay.n_p)
        self.free, self.fix = np.ones((N, nu)), np.zeros((N, nu))
        self.lam = np.zeros((N, nx))
        self.u_lower = np.tile(ocp.limits.u_min, (N, 1)) - AS_TOL           # constant inputs
        self.u_upper = np.tile(ocp.limits.u_max, (N, 1)) + AS_TOL
        self._checked = np.zeros(lay.n_w + lay.n_g)                     # [w_new, lam_g]: checked by __call__
        self.w_new, self.lam_g = self._checked[:lay.n_w], self._checked[lay.n_w:]
        self.costate, self.nu = np.zeros((N + 1, nx)), np.zeros((N, nu))
        self.cost, self.max_tilt, self.beyond = np.zeros(1), np.zeros(1), np.zeros(1)
        self.u_new = strided_view(self.w_new, lay.u)
        self._call = BufferedCall(self.function, [self.w, self.p, self.free, self.fix, self.u_lower, self.u_upper]
                                  + ([self.lam] if exact_hessian else []),
                                  [self.w_new, self.lam_g, self.costate, self.nu, self.cost, self.max_tilt,
                                   self.beyond])

    def __call__(self) -> bool:
        """Solve with the current input buffers; ``True`` if the outputs ``w_new`` and ``lam_g`` (so ``costate``) are
        finite."""
        return self._call() and bool(np.isfinite(self._checked).all())
