"""Tests of the multiple-shooting NMPC (thesis section 4.3) and its backends.

Short horizons (N = 20) where the thesis's N = 100 is not the point; the backend-agreement tests use N = 100.
No wall-clock thresholds (speed is measured by ``python -m quadlib bench``); iteration counts are asserted
where they are the point (warm starts).
"""
import casadi as ca
import numpy as np
import pytest

from quadlib.control.nmpc import (
    BACKENDS,
    BackendResult,
    Iterate,
    NMPC,
    Q_TABLE_4_4,
    NMPCController,
    NMPCSettings,
    RiccatiKernel,
    available_backends,
    shift_stages,
)
from quadlib.control.pd import CascadePD, PDGains
from quadlib.core.jit import compile_function
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.simulation.scenarios import chapter4_x0 as x0_chapter4
from quadlib.vehicle.model import N_INPUTS, N_STATES, State, discrete_dynamics, hover_input, plant_step
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import chapter4_reference

DT = 0.05
N_SHORT = 20
LIM = InputLimits()
POSITION = [State.X, State.Y, State.Z]
TILT = [State.PHI, State.THETA]


def ref_horizon(reference, t: float, N: int) -> np.ndarray:
    return reference.states(t + DT * np.arange(N + 1))


@pytest.fixture(scope="module")
def reference():
    return chapter4_reference()


@pytest.fixture(scope="module")
def nmpc_short():
    return NMPC(NMPCSettings(horizon=N_SHORT))


# --- the NLP ---------------------------------------------------------------------------------------------

def test_defaults_are_table_4_4():
    s = NMPCSettings()
    assert (s.dt, s.horizon, s.horizon_s) == (0.05, 100, pytest.approx(5.0))
    assert s.Q == (1.0,) * 11 + (0.0,) and s.Q[State.R] == 0.0 and s.Q == Q_TABLE_4_4
    assert s.R == (1.0,) * 4 and s.integrator == "euler"
    # the default backend is the fastest whose closed loop reproduces IPOPT's (see the module docstring and
    # test_rti_is_stable_and_tracks_close_to_ipopt); the thesis's IPOPT is one parameter away
    assert s.backend == "rti" and s.rti_qp_solver == "riccati" and NMPCSettings(backend="ipopt").backend == "ipopt"


def test_layout_sizes_and_stagewise_order(nmpc_short):
    lay, N = nmpc_short.layout, N_SHORT
    assert lay.n_w_thesis == N_INPUTS * N + N_STATES * (N + 1)   # dimension of W, section 4.3.4
    assert lay.n_w == lay.n_w_thesis + 2 * N                      # + the slacks of the soft tilt bounds (4.62)
    assert lay.n_g_equality == N_STATES * (N + 1) and lay.n_g == lay.n_g_equality + 4 * N
    assert lay.n_p == N_STATES * (N + 2)
    # stage-wise [X0, U0, S0, X1, U1, S1, ..., XN]: every index used once, stages contiguous and increasing
    all_idx = np.sort(np.concatenate([lay.x.ravel(), lay.u.ravel(), lay.s.ravel()]))
    assert np.array_equal(all_idx, np.arange(lay.n_w))
    assert np.all(lay.u[:, 0] == lay.x[:-1, -1] + 1) and np.all(lay.s[:, 0] == lay.u[:, -1] + 1)
    assert np.all(lay.x[1:, 0] == lay.s[:, -1] + 1)
    # g per stage: the gap to the next stage, then the stage's path rows (stage 0: init, then tilt)
    all_rows = np.sort(np.concatenate([lay.g_init, lay.g_gap.ravel(), lay.g_tilt.ravel()]))
    assert np.array_equal(all_rows, np.arange(lay.n_g))
    assert np.all(lay.g_init == lay.g_gap[0, -1] + 1 + np.arange(N_STATES)) and lay.g_tilt[0, 0] == lay.g_init[-1] + 1
    assert np.all(lay.g_tilt[1:, 0] == lay.g_gap[1:, -1] + 1) and np.all(lay.g_gap[1:, 0] == lay.g_tilt[:-1, -1] + 1)
    assert nmpc_short.ocp.lbw.shape == (lay.n_w,) and nmpc_short.ocp.lbg.shape == (lay.n_g,)


@pytest.mark.parametrize("backend, integrator", [("ipopt", "euler"), ("ipopt", "rk4"), ("rti", "euler"),
                                                  ("sqp", "euler"), ("sqp", "rk4"), ("fatrop", "euler")])
def test_first_solution_satisfies_constraints_and_bounds(reference, backend, integrator):
    nmpc = NMPC(NMPCSettings(horizon=N_SHORT, integrator=integrator, backend=backend))
    x0 = x0_chapter4()
    sol = nmpc.solve(x0, ref_horizon(reference, 0.0, N_SHORT))
    assert sol.success and not sol.fallback and sol.iterations > 0 and sol.solve_time > 0
    assert sol.X.shape == (N_SHORT + 1, N_STATES) and sol.U.shape == (N_SHORT, N_INPUTS)
    # equality constraints (4.49), recomputed independently of the NLP with the model's discretisation
    f = discrete_dynamics(QuadParams(), DT, integrator, 1)
    assert np.max(np.abs(sol.X[0] - x0)) <= 1e-6
    for j in range(N_SHORT):
        gap = sol.X[j + 1] - np.asarray(f(sol.X[j], sol.U[j])).ravel()
        assert np.max(np.abs(gap)) <= 1e-6, f"gap-closing constraint {j} violated by {np.max(np.abs(gap))}"
    # bounds (4.61)-(4.62) (IPOPT relaxes bounds by at most ~1e-8), the applied control exactly
    assert np.all(sol.U >= LIM.u_min - 1e-7) and np.all(sol.U <= LIM.u_max + 1e-7)
    assert np.all(np.abs(sol.X[1:, TILT]) <= LIM.tilt_ref_max + 1e-7)
    assert np.all(sol.u >= LIM.u_min) and np.all(sol.u <= LIM.u_max)
    # the cost is J_N of (4.42): no terminal term, the last control only pays ||U||_R^2 -> T = 0
    xr = ref_horizon(reference, 0.0, N_SHORT)
    e = sol.X[:-1] - xr[:-1]
    J = np.sum(e**2 * np.array(Q_TABLE_4_4)) + np.sum(sol.U**2)
    assert sol.cost == pytest.approx(J, rel=1e-9)
    # (the unconstrained optimum T = 0 lies on the bound with a zero multiplier: an interior point
    # approaches such a degenerate bound only like sqrt(mu), hence the looser tolerance on T)
    assert sol.U[-1, 0] == pytest.approx(LIM.thrust_min, abs=1e-3)
    assert np.max(np.abs(sol.U[-1, 1:])) <= 1e-6


@pytest.mark.parametrize("backend", ["ipopt", "sqp", "rti"])
def test_tilt_thrust_and_moment_bounds_become_active_far_from_the_reference(reference, backend):
    nmpc = NMPC(NMPCSettings(horizon=N_SHORT, backend=backend))
    x0 = np.zeros(N_STATES)
    x0[State.X], x0[State.XDOT] = -5.0, -10.0   # 5 m behind the reference and flying away at 10 m/s
    sol = nmpc.solve(x0, ref_horizon(reference, 0.0, N_SHORT))
    assert sol.success
    assert np.max(np.abs(sol.X[1:, State.THETA])) == pytest.approx(LIM.tilt_ref_max, abs=1e-6)
    assert np.max(sol.U[:, 0]) == pytest.approx(LIM.thrust_max, abs=1e-6)
    assert np.max(np.abs(sol.U[:, 1:])) == pytest.approx(LIM.moment_max, abs=1e-6)
    assert np.all(np.abs(sol.X[1:, TILT]) <= LIM.tilt_ref_max + 1e-7)
    assert np.all(sol.U >= LIM.u_min - 1e-7) and np.all(sol.U <= LIM.u_max + 1e-7)


def test_shift_doubles_the_last_stage():
    P = np.arange(12.0).reshape(4, 3)
    S = shift_stages(P)                                             # (4.58)-(4.59)
    assert np.array_equal(S[:-1], P[1:]) and np.array_equal(S[-1], P[-1])


# --- closed loop ----------------------------------------------------------------------------------------

def test_closed_loop_respects_input_bounds_and_records_predictions(reference):
    ctrl = NMPCController(NMPC(NMPCSettings(horizon=N_SHORT)), reference)
    res = run_closed_loop(ctrl, reference, x0_chapter4(), 1.0, DT)
    K = len(res.u)
    assert K == 20
    assert np.all(res.u >= LIM.u_min) and np.all(res.u <= LIM.u_max)
    assert res.info["prediction"].shape == (K, N_SHORT + 1, N_STATES) and len(ctrl.predictions) == K
    assert np.all(res.info["success"]) and not np.any(res.info["fallback"])
    assert res.counters == {"nmpc_failures": 0, "nmpc_fallbacks": 0, "nmpc_tilt_violations": 0}
    # the prediction starts at the state fed back, and the applied input is the plan's first control
    assert np.allclose(res.info["prediction"][:, 0], res.x[:-1], atol=1e-6)
    ctrl.reset()
    assert ctrl.predictions == [] and ctrl.nmpc.iterate is None


@pytest.mark.parametrize("backend", ["ipopt", "fatrop", "rti"])
def test_warm_start_reduces_iterations(reference, backend):
    # (not 'sqp': its Newton steps converge from the cold guess in as few steps at N = 20 -- 4 -- as from the
    # shifted plan, whose tail (the doubled last stage) is far from the new optimum; at N = 100 warm takes 3)
    x0 = x0_chapter4()
    iters = {}
    for warm in (True, False):
        nmpc = NMPC(NMPCSettings(horizon=N_SHORT, warm_start=warm, backend=backend))
        first = nmpc.solve(x0, ref_horizon(reference, 0.0, N_SHORT))
        x1 = plant_step(x0, first.u, DT, QuadParams())
        second = nmpc.solve(x1, ref_horizon(reference, DT, N_SHORT))
        assert first.success and second.success
        iters[warm] = (first.iterations, second.iterations)
    assert iters[True][0] == iters[False][0]             # the first solve is cold in both cases
    assert iters[True][1] < iters[False][1], iters


def test_fatrop_matches_ipopt_on_the_first_solve(reference):
    assert ca.has_nlpsol("fatrop") and "fatrop" in available_backends()
    N = 100                                              # Table 4.4
    x0, xr = x0_chapter4(), ref_horizon(reference, 0.0, N)
    sols = {b: NMPC(NMPCSettings(horizon=N, backend=b)).solve(x0, xr) for b in ("ipopt", "fatrop")}
    assert sols["ipopt"].success and sols["fatrop"].success
    assert np.max(np.abs(sols["fatrop"].u - sols["ipopt"].u)) <= 1e-5
    assert sols["fatrop"].cost == pytest.approx(sols["ipopt"].cost, rel=1e-7)


@pytest.fixture(scope="module")
def closed_loops(reference):
    """40 periods of the chapter-4 loop (N = 20) per backend (and the RTI with the general QP solver)."""
    runs = {}
    for name, kw in (("ipopt", {}), ("rti", {}), ("sqp", {}), ("fatrop", {}), ("rti:piqp", {"rti_qp_solver": "piqp"})):
        nmpc = NMPC(NMPCSettings(horizon=N_SHORT, backend=name.split(":")[0], **kw))
        runs[name] = (run_closed_loop(NMPCController(nmpc, reference), reference, x0_chapter4(), 40 * DT, DT), nmpc)
    return runs


@pytest.mark.parametrize("name", ["rti", "rti:piqp"])
def test_rti_is_stable_and_tracks_close_to_ipopt(closed_loops, name):
    assert "rti" in available_backends()
    (rti, nmpc), ipopt = closed_loops[name], closed_loops["ipopt"][0]
    assert rti.counters["nmpc_failures"] == 0 and np.all(rti.info["success"])
    assert np.all(rti.info["iterations"][1:] == 1)      # one SQP step per control period after the first
    assert np.all(rti.u >= LIM.u_min) and np.all(rti.u <= LIM.u_max)
    assert np.max(np.abs(rti.x[:, POSITION] - ipopt.x[:, POSITION])) < 1e-3      # well within 1 cm
    assert np.max(np.abs(rti.u - ipopt.u)) < 5e-2
    err = np.linalg.norm(rti.x[:, POSITION] - rti.x_ref[:, POSITION], axis=1)
    assert np.max(err) <= err[0] + 1e-9 and err[-1] < 0.6 * err[0]   # converging, not drifting away
    if name == "rti":                                   # the Riccati QP did every step, no general QP needed
        assert nmpc.backend.kernel is not None and nmpc.backend.stats["conic_fallbacks"] == 0
        assert nmpc.backend.stats["riccati_solves"] >= 40


def test_riccati_and_general_qp_give_the_same_rti_closed_loop(closed_loops):
    a, b = closed_loops["rti"][0], closed_loops["rti:piqp"][0]
    assert np.max(np.abs(a.x - b.x)) < 1e-6 and np.max(np.abs(a.u - b.u)) < 1e-5


@pytest.mark.parametrize("name", ["sqp", "fatrop"])
def test_exact_backends_reproduce_the_ipopt_closed_loop(closed_loops, name):
    (r, nmpc), ipopt = closed_loops[name], closed_loops["ipopt"][0]
    assert r.counters["nmpc_failures"] == 0 and np.all(r.info["success"])
    assert np.max(np.abs(r.x[:, POSITION] - ipopt.x[:, POSITION])) < 1e-6
    assert np.max(np.abs(r.u - ipopt.u)) < 1e-5
    assert np.max(r.info["iterations"][1:]) <= 5        # warm started: a few Newton / interior-point steps
    if name == "sqp":
        assert nmpc.backend.stats["nlp_backups"] == 0 and nmpc.backend.stats["conic_fallbacks"] == 0
    else:
        assert nmpc.backend.stats["warm_retries"] == 0


def test_sqp_matches_ipopt_optimum_and_multipliers_at_n100(reference):
    N = 100
    x0, xr = x0_chapter4(), ref_horizon(reference, 0.0, N)
    ip, sq = NMPC(NMPCSettings(horizon=N, backend="ipopt")), NMPC(NMPCSettings(horizon=N, backend="sqp"))
    a, b = ip.solve(x0, xr), sq.solve(x0, xr)
    assert a.success and b.success and b.status == "QP solved (riccati)"
    assert np.max(np.abs(a.u - b.u)) <= 1e-5 and b.cost == pytest.approx(a.cost, rel=1e-7)
    # the Riccati costates are the NLP's multipliers of the dynamics (CasADi sign convention)
    assert np.max(np.abs(sq.iterate.lam_g - ip.iterate.lam_g)) <= 1e-4 * (1 + np.max(np.abs(ip.iterate.lam_g)))


def test_riccati_step_equals_a_general_qp_solver_with_active_input_bounds(reference):
    """One SQP step from the cold guess far below and yawed away from the reference: thrust and yaw moment
    saturate (the active set is non-trivial), tilt stays free.  The Riccati step with its active-set loop and
    the exact active-set QP solver QRQP (same Gauss-Newton QP) give the same step and multipliers."""
    nmpc = NMPC(NMPCSettings(horizon=N_SHORT, backend="rti"))
    x0 = x0_chapter4()
    x0[State.Z], x0[State.PSI] = -3.0, 2.5
    p = nmpc.parameter_vector(x0, ref_horizon(reference, 0.0, N_SHORT))
    w = nmpc.cold_guess(x0)
    no_active = np.zeros((N_SHORT, N_INPUTS), np.int8)
    lam_g0, lam_x0 = np.zeros(nmpc.layout.n_g), np.zeros(nmpc.layout.n_w)
    ric = nmpc.backend.solver.qp_step(Iterate(w, lam_x0, lam_g0, no_active), p, False)
    assert ric.ok and ric.status == "QP solved (riccati)" and ric.qp_iterations > 1
    assert np.count_nonzero(ric.active) > 0
    ref = NMPC(NMPCSettings(horizon=N_SHORT, backend="rti", rti_qp_solver="qrqp"))
    qr = ref.backend.solver.qp_step(Iterate(w, lam_x0, lam_g0, no_active), p, False)
    assert qr.ok
    assert np.max(np.abs(ric.w - qr.w)) < 1e-8
    assert np.array_equal(ric.active, qr.active)
    costate, costate_qr = nmpc.ocp.costates(ric.lam_g), ref.ocp.costates(qr.lam_g)
    assert np.max(np.abs(costate - costate_qr)) < 1e-6 * (1 + np.max(np.abs(costate_qr)))
    assert np.max(np.abs(ric.lam_x[nmpc.layout.u] - qr.lam_x[nmpc.layout.u])) < 1e-6


def test_sqp_with_an_active_tilt_bound_is_solved_by_the_ipopt_backup(reference):
    x0 = np.zeros(N_STATES)
    x0[State.X], x0[State.XDOT] = -5.0, -10.0
    xr = ref_horizon(reference, 0.0, N_SHORT)
    a = NMPC(NMPCSettings(horizon=N_SHORT, backend="ipopt")).solve(x0, xr)
    nmpc = NMPC(NMPCSettings(horizon=N_SHORT, backend="sqp"))
    b = nmpc.solve(x0, xr)
    assert b.success and "ipopt backup" in b.status and nmpc.backend.stats["nlp_backups"] == 1
    assert np.max(np.abs(a.u - b.u)) < 1e-6


def test_compiled_and_virtual_machine_kernels_agree(reference):
    nmpc = NMPC(NMPCSettings(horizon=10, backend="sqp"))
    x0 = x0_chapter4()
    nmpc.solve(x0, ref_horizon(reference, 0.0, 10))
    assert nmpc.settings.Q == Q_TABLE_4_4 and nmpc.settings.R == (1.0,) * 4 and np.all(nmpc.ocp.u_ref == 0)
    kernels = [RiccatiKernel(nmpc.ocp, True, jit, "test_kernel") for jit in (True, False)]
    assert kernels[1].how == "vm: jit=False"
    rng = np.random.default_rng(3)
    free, fix = rng.random((10, 4)) > 0.2, 0.01 * rng.standard_normal((10, 4))
    for k in kernels:
        k.w[:] = nmpc.iterate.w
        k.p[:] = nmpc.parameter_vector(x0, ref_horizon(reference, 0.0, 10))
        k.lam[:] = nmpc.ocp.costates(nmpc.iterate.lam_g)[1:]
        k.free[:], k.fix[:] = free, fix
        assert k()
    a, b = kernels
    for name in ("w_new", "costate", "nu", "cost"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)   # same operations, same order


def test_compilation_falls_back_cleanly_and_caches(reference, tmp_path, monkeypatch):
    import casadi as ca

    x = ca.SX.sym("x", 3)
    fn = ca.Function("quadlib_test_fn", [x], [ca.sin(x) * 2])
    monkeypatch.setenv("QUADLIB_JIT_DIR", str(tmp_path / "jit"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    f, how = compile_function(fn)
    assert how.startswith("vm:") and f is fn
    monkeypatch.setenv("QUADLIB_NO_JIT", "1")
    assert compile_function(fn)[1] == "vm: QUADLIB_NO_JIT is set"
    # the controller still works without a compiler (CasADi's virtual machine), with the same result
    nmpc = NMPC(NMPCSettings(horizon=N_SHORT, backend="rti"))
    assert nmpc.backend.kernel.how.startswith("vm:")
    sol = nmpc.solve(x0_chapter4(), ref_horizon(reference, 0.0, N_SHORT))
    assert sol.success and sol.status == "QP solved (riccati)"
    monkeypatch.delenv("QUADLIB_NO_JIT")
    monkeypatch.delenv("CC")
    f1, how1 = compile_function(fn)
    f2, how2 = compile_function(fn)
    if how1.startswith("vm:"):
        pytest.skip(f"no working C compiler here: {how1}")
    assert (how1, how2) == ("compiled", "cached")
    assert np.allclose(np.asarray(f2([0.1, 0.2, 0.3])).ravel(), 2 * np.sin([0.1, 0.2, 0.3]))
    assert [p.suffix for p in (tmp_path / "jit").iterdir()] == [".jit"]     # no build leftovers
    assert ((tmp_path / "jit").stat().st_mode & 0o077) == 0                 # private cache folder
    assert nmpc.solve(x0_chapter4(), ref_horizon(reference, DT, N_SHORT)).success


def test_nmpc_beats_cascade_pd_on_x_y_and_shows_the_thrust_penalty_offset_on_z(reference):
    """Thesis headline (Table 4.5): NMPC tracks better than the cascade PD.

    Measured as the RMS error over the last 3 s of a 10 s run (after the initial transient).  It holds on
    x and y.  On z it does not with the thesis's cost: ||U||_R^2 of (4.40) penalises the total thrust and
    (4.42) leaves the end state free, so every plan cuts the thrust at the end of the horizon and the
    closed loop settles at a constant offset above the altitude ramp, while the PD (gravity feed-forward,
    exact ramp velocity) tracks z almost exactly.  With ``input_reference='hover'`` the offset vanishes.
    """
    t_final, window = 10.0, 3.0
    x0 = x0_chapter4()

    def steady(res):
        m = res.t >= t_final - window - 1e-9
        err = res.x[m][:, POSITION] - res.x_ref[m][:, POSITION]
        return np.sqrt(np.mean(err**2, axis=0)), err

    pd = run_closed_loop(CascadePD(PDGains.thesis_table_4_3(), reference, 0.01), reference, x0, t_final, 0.01)
    nm = {}
    for u_ref in ("zero", "hover"):
        ctrl = NMPCController(NMPC(NMPCSettings(horizon=40, input_reference=u_ref)), reference)
        nm[u_ref] = run_closed_loop(ctrl, reference, x0, t_final, DT)
        assert nm[u_ref].counters["nmpc_failures"] == 0
    e_pd, _ = steady(pd)
    e_nm, err_nm = steady(nm["zero"])
    e_hover, _ = steady(nm["hover"])
    assert e_nm[0] < 0.5 * e_pd[0] and e_nm[1] < 0.5 * e_pd[1], (e_nm, e_pd)
    assert e_hover[0] < 0.5 * e_pd[0] and e_hover[1] < 0.5 * e_pd[1], (e_hover, e_pd)
    z_err = err_nm[:, 2]
    assert np.all(z_err > 0) and np.ptp(z_err) < 0.1 * np.mean(z_err)   # a constant offset above the ramp
    assert e_nm[2] > e_pd[2]                              # the documented deviation from the thesis
    assert e_hover[2] < 0.01 * e_nm[2]                    # ... and it is the thrust penalty's


# --- failures -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["ipopt", "rti", "sqp"])
def test_solver_failure_falls_back_to_the_shifted_plan_and_is_counted(reference, backend, monkeypatch):
    """With the soft tilt bounds (4.62) no feedback state makes the NLP infeasible any more (before, theta = 1
    rad with q = 10 rad/s did); so the backend's failure is forced here, and the core's fallback -- the same
    for every backend -- is what is tested.  Genuine failures: test_max_iter_failure_..., the IPOPT backup."""
    nmpc = NMPC(NMPCSettings(horizon=N_SHORT, backend=backend))
    x0 = x0_chapter4()
    good = nmpc.solve(x0, ref_horizon(reference, 0.0, N_SHORT))
    assert good.success
    with monkeypatch.context() as m:
        m.setattr(nmpc.backend, "solve", lambda p, x, warm: BackendResult(False, "forced failure", 7, None))
        sol = nmpc.solve(x0, ref_horizon(reference, DT, N_SHORT))
    assert not sol.success and sol.fallback and np.all(np.isfinite(sol.u))
    assert sol.status == "forced failure" and sol.iterations == 7
    assert np.allclose(sol.u, np.clip(good.U[1], LIM.u_min, LIM.u_max))       # shifted plan, (4.59)
    assert np.allclose(sol.X[:-1], good.X[1:]) and np.allclose(sol.X[-1], good.X[-1])
    assert nmpc.counters == {"nmpc_failures": 1, "nmpc_fallbacks": 1, "nmpc_tilt_violations": 0}
    # a non-finite feedback state (e.g. a diverged estimator) is a failure too, and walks the plan on
    sol2 = nmpc.solve(np.full(N_STATES, np.nan), ref_horizon(reference, 2 * DT, N_SHORT))
    assert sol2.fallback and np.allclose(sol2.u, np.clip(good.U[2], LIM.u_min, LIM.u_max))
    assert sol2.status == "non-finite feedback state"
    # so is one outside the states the NMPC solves for (a solver may never return from there)
    far = x0.copy()
    far[State.X] = 1e5
    sol3 = nmpc.solve(far, ref_horizon(reference, 3 * DT, N_SHORT))
    assert sol3.fallback and np.allclose(sol3.u, np.clip(good.U[3], LIM.u_min, LIM.u_max))
    assert sol3.status == "feedback state out of range: position [m] beyond 10000"
    # a solver that raises is caught the same way
    with monkeypatch.context() as m:
        m.setattr(nmpc.backend, "solve", lambda p, x, warm: (_ for _ in ()).throw(RuntimeError("boom")))
        sol4 = nmpc.solve(x0, ref_horizon(reference, 4 * DT, N_SHORT))
    assert sol4.fallback and sol4.status == "solver exception" and sol4.detail == "boom"
    assert nmpc.counters == {"nmpc_failures": 4, "nmpc_fallbacks": 4, "nmpc_tilt_violations": 0}
    # and it recovers as soon as the problem is solvable again
    assert nmpc.solve(x0, ref_horizon(reference, 5 * DT, N_SHORT)).success
    nmpc.reset()
    assert nmpc.counters == {"nmpc_failures": 0, "nmpc_fallbacks": 0, "nmpc_tilt_violations": 0}


@pytest.mark.parametrize("backend", ["ipopt", "rti", "sqp"])
def test_max_iter_failure_without_plan_applies_clipped_hover_in_closed_loop(reference, backend):
    ctrl = NMPCController(NMPC(NMPCSettings(horizon=N_SHORT, max_iter=1, backend=backend)), reference)
    res = run_closed_loop(ctrl, reference, x0_chapter4(), 3 * DT, DT)
    assert res.counters == {"nmpc_failures": 3, "nmpc_fallbacks": 3, "nmpc_tilt_violations": 0}
    assert not np.any(res.info["success"]) and np.all(res.info["fallback"])
    assert np.all(np.isfinite(res.u))
    assert np.allclose(res.u[0], np.clip(hover_input(QuadParams()), LIM.u_min, LIM.u_max))


# --- bad input ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    ({"horizon": 0}, r"horizon must be an integer >= 2"),
    ({"dt": 0.0}, r"dt must be > 0"),
    ({"dt": -0.05}, r"dt must be > 0"),
    ({"Q": (1.0,) * 11 + (-1.0,)}, r"Q must be positive semi-definite"),
    ({"Q": (1.0,) * 11}, r"Q must be the 12 diagonal entries"),
    ({"R": (1.0, 1.0, 1.0, 0.0)}, r"R must be positive definite"),
    ({"backend": "acados"}, r"backend must be one of \['ipopt', 'fatrop', 'rti', 'sqp'\] \(available"),
    ({"integrator": "rk45"}, r"integrator must be one of"),
    ({"max_iter": 0}, r"max_iter must be an integer >= 1"),
    ({"rti_qp_solver": "gurobi"}, r"rti_qp_solver must be one of"),
    ({"fallback_qp_solver": "riccati"}, r"fallback_qp_solver must be one of"),
    ({"jit": 1}, r"jit must be a bool"),
])
def test_bad_settings_raise_helpful_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NMPCSettings(**kwargs)


def test_all_backends_available_in_the_pinned_casadi():
    assert available_backends() == BACKENDS


def test_bad_reference_shape_raises(nmpc_short, reference):
    with pytest.raises(ValueError, match=r"x_ref must have shape \(N\+1, 12\) = \(21, 12\)"):
        nmpc_short.solve(x0_chapter4(), ref_horizon(reference, 0.0, N_SHORT - 1))
    with pytest.raises(ValueError, match=r"x0 must have shape \(12,\)"):
        nmpc_short.solve(np.zeros(10), ref_horizon(reference, 0.0, N_SHORT))


# --- benchmark helper -----------------------------------------------------------------------------------

def test_benchmark_single_returns_plain_json():
    import json

    from quadlib.reproduction.bench import benchmark_single

    out = benchmark_single(backends=("fatrop", "rti"), steps=4, horizon=10)
    assert list(out["backends"]) == ["ipopt", "fatrop", "rti"]          # IPOPT always run as reference
    json.dumps(out)                                                       # plain JSON-able
    for name, row in out["backends"].items():
        assert row["failures"] == 0 and row["median_ms"] > 0 and row["speedup_vs_ipopt"] > 0, name
        assert row["rms_position_diff_vs_ipopt_m"] < 1e-3, name
    assert out["backends"]["ipopt"]["rms_position_diff_vs_ipopt_m"] == 0.0
    assert out["backends"]["rti"]["max_iterations"] == 1


# --- the reference evaluated ahead (HorizonTable) -------------------------------------------------------------

def test_a_tabulated_reference_gives_the_same_horizons_and_falls_back_off_the_grid():
    """HorizonTable: every horizon t_k + jT of the sample grid equals the reference evaluated for that call alone
    (bit for bit, across block boundaries); times off the grid go to the reference itself."""
    from quadlib.control.nmpc.controller import HorizonTable
    ref, dt, N = chapter4_reference(), 0.05, 30
    offsets, t = dt * np.arange(N + 1), dt * np.arange(201)
    calls = []

    class Counting:
        def states(self, times):
            calls.append(np.shape(times))
            return ref.states(times)
    table = HorizonTable(Counting(), t, offsets, block=64)
    for tk in t:
        np.testing.assert_array_equal(table.states(float(tk) + offsets), ref.states(float(tk) + offsets))
    assert calls == [(64, N + 1)] * 3 + [(9, N + 1)]           # 201 periods, four blocks
    off_grid = 0.0123 + offsets
    np.testing.assert_array_equal(table.states(off_grid), ref.states(off_grid))
    assert calls[-1] == (N + 1,)
    record = np.full((200, N + 1, 12), np.nan)                 # the horizons handed out, recorded per sample
    recording = HorizonTable(ref, t, offsets, record=record)
    for tk in t:
        recording.states(float(tk) + offsets)
    np.testing.assert_array_equal(record, ref.states(t[:-1, None] + offsets))
    with pytest.raises(ValueError, match=r"record must have shape \(K', 31, 12\)"):
        HorizonTable(ref, t, offsets, record=np.zeros((200, N, 12)))


def test_the_closed_loop_tabulates_the_reference_and_a_new_reference_drops_the_table():
    ref = chapter4_reference()
    nmpc = NMPC(NMPCSettings(horizon=10))
    ctrl = NMPCController(nmpc, ref)
    tabulated = run_closed_loop(ctrl, ref, x0_chapter4(), 1.0, 0.05)
    assert ctrl._table is not None
    ctrl.reference = ref
    assert ctrl._table is None
    plain = run_closed_loop(ctrl, chapter4_reference(), x0_chapter4(), 1.0, 0.05)   # another object: no table
    assert ctrl._table is None
    np.testing.assert_array_equal(tabulated.x, plain.x)
