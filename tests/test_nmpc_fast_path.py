"""Tests of the cheap RTI solve (issue 15, item 4): what the Riccati kernel computes for the caller, and that
the reused numbers are exactly the ones the NumPy/CasADi code they replace gives; the checks stay in place.

Bit for bit (``==``), not approximately: the closed loops must not change by one bit.  No timing assertions
(speed: ``python -m quadlib bench --only solve``).
"""
import json

import numpy as np
import pytest

from quadlib.cli import main as cli_main
from quadlib.control.nmpc import NMPC, BackendResult, Iterate, NMPCController, NMPCSettings
from quadlib.control.nmpc.core import unwrap_yaw_reference
from quadlib.control.nmpc.ocp import AS_TOL, strided_view
from quadlib.reproduction import bench_solve
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.vehicle.model import State
from quadlib.vehicle.reference import chapter4_reference

DT, N = 0.05, 20


@pytest.fixture(scope="module")
def reference():
    return chapter4_reference()


def far_start(offset=(4.0, -3.0, 2.0), phi=0.5) -> np.ndarray:
    """A start far from the helix: input bounds become active, the active set changes."""
    x0 = chapter4_x0().copy()
    x0[[State.X, State.Y, State.Z]] += offset
    x0[State.PHI] = phi
    return x0


class Recorder:
    """Wraps an NMPC's solve: keeps (solution, accepted iterate, parameter vector) of every call."""

    def __init__(self, nmpc: NMPC) -> None:
        self.nmpc, self.calls, self._solve = nmpc, [], nmpc.solve
        nmpc.solve = self

    def __call__(self, x0, x_ref, neighbours=None):
        sol = self._solve(x0, x_ref, neighbours)
        p = self.nmpc.parameter_vector(x0, unwrap_yaw_reference(x_ref, x0[State.PSI]))
        self.calls.append((sol, self.nmpc.iterate, p))
        return sol


def bits(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=float).view(np.int64)


def test_kernel_outputs_are_the_numpy_numbers_bit_for_bit(reference):
    """cost, lam_g, max_tilt and beyond of the kernel are what ocp.cost, lam_g_of_costates, max_tilt and the
    bound test compute from the kernel's w_new / costate, at every call of a closed loop with active bounds."""
    nmpc = NMPC(NMPCSettings(horizon=N, dt=DT))
    k, ocp = nmpc.backend.kernel, nmpc.ocp
    checked = []
    call = k._call

    def checking_call():
        ok = call()
        if ok and np.isfinite(k.w_new).all():
            U = k.w_new[ocp.layout.u]
            lo, hi = np.tile(ocp.limits.u_min, (N, 1)) - AS_TOL, np.tile(ocp.limits.u_max, (N, 1)) + AS_TOL
            checked.append((k.cost[0] == ocp.cost(k.w_new, k.p),
                            np.array_equal(bits(k.lam_g), bits(ocp.lam_g_of_costates(k.costate))),
                            k.max_tilt[0] == ocp.max_tilt(k.w_new),
                            k.beyond[0] == np.count_nonzero(U < lo) + np.count_nonzero(U > hi),
                            k.beyond[0] > 0))
        return ok

    k._call = checking_call
    run_closed_loop(NMPCController(nmpc, reference), reference, far_start(), 40 * DT, DT)
    checked = np.array(checked)
    assert len(checked) > 40 and checked[:, :4].all(), np.flatnonzero(~checked[:, :4].all(axis=1))
    assert checked[:, 4].any() and not checked[:, 4].all()     # both branches of the active-set test ran
    assert nmpc.backend.stats["riccati_solves"] > 40


@pytest.mark.parametrize("spec", ["rti", "sqp", "rti:piqp"])
def test_reported_cost_and_tilt_are_those_of_the_applied_plan(reference, spec):
    """Whether the backend hands over the kernel's cost and tilt (Riccati steps) or the core computes them
    (general QP, IPOPT backup), the solution reports exactly ocp.cost and ocp.tilt_violation of its plan."""
    backend, _, qp = spec.partition(":")
    settings = NMPCSettings(horizon=N, dt=DT, backend=backend, **({"rti_qp_solver": qp} if qp else {}))
    nmpc = NMPC(settings)
    rec = Recorder(nmpc)
    run_closed_loop(NMPCController(nmpc, reference), reference, far_start((3.0, 0.0, 0.0), 1.2), 25 * DT, DT)
    statuses = set()
    for sol, it, p in rec.calls:
        assert sol.success and not sol.fallback
        assert sol.cost == nmpc.cost(it.w, p) and sol.tilt_violation == nmpc.ocp.tilt_violation(it.w)
        statuses.add(sol.status)
    assert any(s != "QP solved (riccati)" for s in statuses) and nmpc.counters["nmpc_tilt_violations"] >= 1
    if qp != "piqp":
        assert "QP solved (riccati)" in statuses


def test_an_accepted_riccati_step_costs_no_second_cost_evaluation(reference, monkeypatch):
    nmpc = NMPC(NMPCSettings(horizon=N, dt=DT))
    x0 = chapter4_x0()
    first = nmpc.solve(x0, reference.states(DT * np.arange(N + 1)))
    assert first.success

    def no_call(w, p):
        raise AssertionError("ocp.cost called although the Riccati kernel computed the cost")

    monkeypatch.setattr(nmpc.ocp, "cost", no_call)
    sol = nmpc.solve(x0, reference.states(DT + DT * np.arange(N + 1)))
    assert sol.success and sol.status == "QP solved (riccati)" and np.isfinite(sol.cost)


def test_non_finite_kernel_output_still_goes_to_the_general_qp(reference):
    """The kernel's finite check (one pass over [w_new, lam_g]) still sends a NaN step to the general QP."""
    nmpc = NMPC(NMPCSettings(horizon=N, dt=DT))
    xr = reference.states(DT * np.arange(N + 1))
    assert nmpc.solve(chapter4_x0(), xr).success
    k = nmpc.backend.kernel
    call = k._call

    def nan_call():
        ok = call()
        k.costate[3, 4] = np.nan                          # as the compiled code would write it ...
        k.lam_g[nmpc.layout.costate[3, 4]] = np.nan       # ... into both outputs
        return ok

    k._call = nan_call
    sol = nmpc.solve(chapter4_x0(), reference.states(DT + DT * np.arange(N + 1)))
    assert sol.success and "piqp fallback" in sol.status and nmpc.backend.stats["conic_fallbacks"] == 1
    assert nmpc.counters["nmpc_failures"] == 0


def test_the_core_still_checks_an_iterate_the_backend_did_not_check(reference, monkeypatch):
    """A backend's iterate with a NaN multiplier, not checked by the backend (``finite=False``, e.g. the
    general QP's or IPOPT's), is a counted failure: the shifted plan is applied."""
    nmpc = NMPC(NMPCSettings(horizon=N, dt=DT))
    xr = reference.states(DT * np.arange(N + 1))
    assert nmpc.solve(chapter4_x0(), xr).success
    it = nmpc.iterate
    lam_x = it.lam_x.copy()
    lam_x[5] = np.nan
    bad = BackendResult(True, "forced", 1, Iterate(it.w.copy(), lam_x, it.lam_g.copy()), cost=1.0, max_tilt=0.0)
    monkeypatch.setattr(nmpc.backend, "solve", lambda p, x, warm: bad)
    sol = nmpc.solve(chapter4_x0(), xr)
    assert sol.fallback and not sol.success and np.isnan(sol.cost)
    assert nmpc.counters == {"nmpc_failures": 1, "nmpc_fallbacks": 1, "nmpc_tilt_violations": 0}


def test_strided_view_is_a_view_of_the_layout_blocks():
    nmpc = NMPC(NMPCSettings(horizon=5, dt=DT))
    lay = nmpc.layout
    w = np.arange(lay.n_w, dtype=float)
    for index in (lay.u, lay.x, lay.s, lay.x[1:, 6:8]):
        view = strided_view(w, index)
        assert np.array_equal(view, w[index]) and np.shares_memory(view, w)
    view = strided_view(w, lay.u)
    view[2, 1] = -1.0
    assert w[lay.u[2, 1]] == -1.0
    with pytest.raises(ValueError, match="fixed stride"):
        strided_view(w, lay.x[:, [6, 8]])
    with pytest.raises(ValueError, match="fixed stride"):
        strided_view(w, lay.u + lay.n_w)                  # beyond the array
    with pytest.raises(ValueError, match="1-D"):
        strided_view(w.reshape(1, -1), lay.u)


def test_solve_overhead_section_is_written_by_the_cli(tmp_path):
    out = tmp_path / "bench.json"
    out.write_text(json.dumps({"single": {"kept": True}}))
    assert cli_main(["bench", "--only", "solve", "--quick", "--output", str(out)]) == 0
    data = json.loads(out.read_text())
    s = data["solve_overhead"]
    assert data["single"] == {"kept": True} and s["mode"] == "quick" and s["backend"] == "rti"
    assert s["horizon"] == bench_solve.QUICK["horizon"] and s["identical_repeats"] is True
    assert 0 < s["kernel_us"] < s["solve_us"] and s["overhead_us"] == pytest.approx(s["solve_us"] - s["kernel_us"])
    assert s["solve_over_kernel"] == pytest.approx(s["solve_us"] / s["kernel_us"])


def test_bench_solve_rejects_bad_sizes_and_folders(tmp_path):
    with pytest.raises(ValueError, match="quadlib package"):
        bench_solve.compare_checkouts(tmp_path)
    with pytest.raises(ValueError, match="rounds"):
        bench_solve.benchmark_solve(horizon=N, rounds=0)
    with pytest.raises(ValueError, match="calls"):
        bench_solve.benchmark_solve(horizon=N, calls=2.5)


def test_shifted_iterate_shifts_its_multipliers_when_read_with_the_same_numbers(reference, monkeypatch):
    nmpc = NMPC(NMPCSettings(horizon=N, dt=DT))
    ocp = nmpc.ocp
    assert nmpc.solve(far_start(), reference.states(DT * np.arange(N + 1))).success
    it = nmpc.iterate
    shifted = ocp.shift(it)
    assert "_lam_x" not in vars(shifted) and "_lam_g" not in vars(shifted)     # not shifted yet
    assert np.array_equal(bits(shifted.w), bits(it.w[ocp._shift_w_index]))
    assert np.array_equal(bits(shifted.lam_x), bits(it.lam_x[ocp._shift_w_index]))
    assert np.array_equal(bits(shifted.lam_g), bits(it.lam_g[ocp._shift_g_index]))
    assert np.array_equal(shifted.active, np.concatenate([it.active[1:], it.active[-1:]]))
    # an RTI step solved by the Riccati kernel never reads the warm start's multipliers
    made = []
    shift = ocp.shift
    monkeypatch.setattr(ocp, "shift", lambda i: made.append(shift(i)) or made[-1])
    sol = nmpc.solve(chapter4_x0(), reference.states(DT + DT * np.arange(N + 1)))
    assert sol.status == "QP solved (riccati)" and "_lam_x" not in vars(made[-1]) and "_lam_g" not in vars(made[-1])
    # fallbacks in a row follow shifted plans; each keeps at most one source iterate alive
    monkeypatch.setattr(nmpc.backend, "solve", lambda p, x, warm: BackendResult(False, "forced", 0, None))
    for _ in range(3):
        assert nmpc.solve(chapter4_x0(), reference.states(DT * np.arange(N + 1))).fallback
    assert isinstance(nmpc.iterate._source, type(nmpc.iterate)) and nmpc.iterate._source._source is None
