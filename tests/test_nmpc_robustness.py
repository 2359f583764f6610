"""The NMPC under hostile or careless input (issue 12, items 2, 4 and 6).

* settings that cannot work are refused with the field's name (N = 1, absurd horizons, wrong types, complex
  numbers); building the NLP needs memory linear in N (the layout self-check is sparse);
* the tilt bounds (4.62) are soft: the NLP is feasible from a tilt beyond the bound and the vehicle
  recovers, the violations are counted;
* the yaw reference is unwrapped onto the current yaw: the NMPC turns the short way;
* a 100 m initial error converges;
* no backend returns a non-finite input or one outside the bounds, for random states in the NMPC's range.
"""
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quadlib.control.nmpc import (
    BACKENDS,
    MAX_HORIZON,
    NMPC,
    STATE_RANGE,
    NMPCController,
    NMPCSettings,
    unwrap_yaw_reference,
)
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.vehicle.model import N_STATES, State, hover_state
from quadlib.vehicle.params import InputLimits
from quadlib.vehicle.reference import chapter4_reference

DT = 0.05
LIM = InputLimits()
TILT = [State.PHI, State.THETA]


class Hover:
    """A constant reference: hover at ``position`` with yaw ``yaw`` [rad] (``states(t)`` like the helix)."""

    def __init__(self, position=(0.0, 0.0, 0.0), yaw=0.0):
        self.state = hover_state(position, yaw)

    def states(self, t):
        return np.broadcast_to(self.state, np.shape(t) + (N_STATES,)).copy()


def plan(nmpc, x0, reference, t=0.0):
    return nmpc.solve(x0, reference.states(t + DT * np.arange(nmpc.settings.horizon + 1)))


# --- settings that cannot work ----------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    ({"horizon": 1}, r"NMPCSettings.horizon must be an integer >= 2, got 1"),
    ({"horizon": MAX_HORIZON + 1}, rf"NMPCSettings.horizon must be <= {MAX_HORIZON} .*got {MAX_HORIZON + 1}"),
    ({"horizon": 10.0}, r"NMPCSettings.horizon must be an integer >= 2, got 10.0"),
    ({"dt": "0.05"}, r"NMPCSettings.dt must be a real number, got '0.05' \(str\)"),
    ({"dt": 0.05 + 0j}, r"NMPCSettings.dt must be a real number, got \(0.05\+0j\) \(complex\)"),
    ({"tol": 1j}, r"NMPCSettings.tol must be a real number"),
    ({"Q": "1" * 12}, r"NMPCSettings.Q must be the 12 diagonal entries of a weight matrix, got '111111111111'"),
    ({"Q": ("a",) * 12}, r"NMPCSettings.Q\[0\] must be a real number, got 'a' \(str\)"),
    ({"Q": (1.0,) * 11 + (1j,)}, r"NMPCSettings.Q\[11\] must be a real number, got 1j \(complex\)"),
    ({"Q": np.ones(12) * (1 + 0j)}, r"NMPCSettings.Q\[0\] must be a real number, .*\(complex128\)"),
    ({"R": (1.0, 1.0, 1.0, 1 + 1j)}, r"NMPCSettings.R\[3\] must be a real number, got \(1\+1j\) \(complex\)"),
    ({"R": None}, r"NMPCSettings.R must be the 4 diagonal entries of a weight matrix, got None"),
    ({"Q": {"x": 1.0}}, r"NMPCSettings.Q must be the 12 diagonal entries"),
    ({"max_iter": "5"}, r"NMPCSettings.max_iter must be an integer >= 1, got '5'"),
    ({"backend": ["rti"]}, r"NMPCSettings.backend must be one of"),
    ({"tilt_penalty": 0.0}, r"NMPCSettings.tilt_penalty must be > 0, got 0.0"),
    ({"tilt_penalty": "1e4"}, r"NMPCSettings.tilt_penalty must be a real number"),
])
def test_settings_that_cannot_work_are_refused_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NMPCSettings(**kwargs)


def test_settings_hold_plain_python_numbers():
    s = NMPCSettings(horizon=np.int64(12), dt=np.float64(0.05), Q=np.ones(12), max_iter=np.int32(9))
    assert type(s.horizon) is int and type(s.dt) is float and type(s.max_iter) is int
    assert all(type(q) is float for q in s.Q)


def test_building_the_nlp_needs_memory_linear_in_the_horizon():
    """The layout self-check used a dense Jacobian of g: 4812 x 6412 doubles (247 MB) at N = 400."""
    tracemalloc.start()
    try:
        NMPC(NMPCSettings(horizon=400, backend="ipopt"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 40 * 2**20, f"peak traced allocation {peak / 2**20:.0f} MB"


# --- soft tilt bounds (4.62) ------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_a_tilt_beyond_the_bound_gives_a_feasible_nlp(backend):
    """theta_0 = 1.5 rad > 1.05: with the hard bounds every solve was infeasible.  Now the first predicted
    tilt (which X_0 fixes, Euler (4.47)) exceeds the bound by 0.45 rad and the plan brings it back."""
    reference = chapter4_reference()
    nmpc = NMPC(NMPCSettings(horizon=20, backend=backend))
    x0 = reference.states(np.array([0.0]))[0].copy()
    x0[State.THETA] = 1.5
    sol = plan(nmpc, x0, reference)
    assert sol.success and not sol.fallback, sol.status
    # (abs 1e-4: with multipliers of the order of the penalty IPOPT stops within its constr_viol_tol)
    assert sol.tilt_violation == pytest.approx(1.5 - LIM.tilt_ref_max, abs=1e-4)
    assert np.all(np.abs(sol.X[-5:, TILT]) <= LIM.tilt_ref_max + 1e-6)          # back within the bound
    assert np.all(sol.U >= LIM.u_min - 1e-7) and np.all(sol.U <= LIM.u_max + 1e-7)
    assert nmpc.counters == {"nmpc_failures": 0, "nmpc_fallbacks": 0, "nmpc_tilt_violations": 1}


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_vehicle_recovers_from_a_tilt_of_1_5_rad(backend):
    """Closed loop from theta_0 = 1.5 rad on the chapter-4 reference: no failure, a few counted violations,
    the tilt within the bound after 1 s, the position error shrinking (with the hard bounds every solve
    failed, the hover fallback was applied for the whole run and the vehicle drifted 668 m in 10 s)."""
    reference = chapter4_reference()
    x0 = reference.states(np.array([0.0]))[0].copy()
    x0[State.THETA] = 1.5
    ctrl = NMPCController(NMPC(NMPCSettings(horizon=20, backend=backend)), reference)
    res = run_closed_loop(ctrl, reference, x0, 10.0, DT)
    assert res.counters["nmpc_failures"] == 0 and 1 <= res.counters["nmpc_tilt_violations"] <= 5
    assert np.all(np.abs(res.x[res.t >= 1.0][:, TILT]) <= LIM.tilt_ref_max)
    err = np.linalg.norm(res.x[:, :3] - res.x_ref[:, :3], axis=1)
    assert err[-1] < 1.0 and err[-1] < 0.2 * err.max(), (err[-1], err.max())


# --- yaw ----------------------------------------------------------------------------------------------------

def test_unwrap_yaw_reference_keeps_the_headings_and_takes_the_short_way():
    ref = np.zeros((6, N_STATES))
    ref[:, State.PSI] = [3.0, 3.1, -3.1, -3.0, 3.1, 3.0]          # wrapped to [-pi, pi] twice
    out = unwrap_yaw_reference(ref, psi=3.0 + 4 * np.pi)
    assert np.allclose(np.cos(out[:, State.PSI]), np.cos(ref[:, State.PSI]))
    assert np.allclose(np.sin(out[:, State.PSI]), np.sin(ref[:, State.PSI]))
    assert np.max(np.abs(np.diff(out[:, State.PSI]))) < 0.2                 # continuous
    assert out[0, State.PSI] == pytest.approx(3.0 + 4 * np.pi)
    assert np.array_equal(np.delete(out, State.PSI, axis=1), np.delete(ref, State.PSI, axis=1))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("psi0, psi_ref, turn", [(np.pi - 0.01, -np.pi + 0.01, 0.02),
                                                 (-np.pi + 0.01, np.pi - 0.01, -0.02),
                                                 (6 * np.pi, 0.0, 0.0), (0.3, 0.3 - 8 * np.pi, 0.0)])
def test_the_nmpc_turns_the_short_way(backend, psi0, psi_ref, turn):
    nmpc = NMPC(NMPCSettings(horizon=20, backend=backend))
    sol = plan(nmpc, hover_state(yaw=psi0), Hover(yaw=psi_ref))
    assert sol.success
    yaw = sol.X[:, State.PSI] - psi0                  # (the plan overshoots a little: Q = 0 on the yaw rate)
    assert np.max(np.abs(yaw)) <= 1.5 * abs(turn) + 1e-3, (yaw.min(), yaw.max())
    assert yaw[-1] == pytest.approx(turn, abs=0.5 * abs(turn) + 1e-3)


def test_closed_loop_yaw_across_pi_turns_0_02_rad():
    ctrl = NMPCController(NMPC(NMPCSettings(horizon=20)), Hover(yaw=-np.pi + 0.01))
    res = run_closed_loop(ctrl, ctrl.reference, hover_state(yaw=np.pi - 0.01), 5.0, DT)
    yaw = res.x[:, State.PSI]
    assert res.counters["nmpc_failures"] == 0
    assert np.max(np.abs(yaw - (np.pi - 0.01))) < 0.025 and yaw[-1] == pytest.approx(np.pi + 0.01, abs=2e-3)


# --- a large initial error ----------------------------------------------------------------------------------

def test_a_100_m_initial_error_converges():
    """Table 4.4's N = 100, default backend, 100 m behind the helix in x: before, the RTI lost the vehicle
    (SingularityError after 65 fallbacks).  The region of attraction measured along x ends between 200 and
    300 m, and 100 m above the reference does not converge (see the README's 'What happens when ...')."""
    reference = chapter4_reference()
    x0 = reference.states(np.array([0.0]))[0].copy()
    x0[State.X] += 100.0
    nmpc = NMPC(NMPCSettings())
    res = run_closed_loop(NMPCController(nmpc, reference), reference, x0, 40.0, DT)
    err = np.linalg.norm(res.x[:, :3] - res.x_ref[:, :3], axis=1)
    assert res.counters["nmpc_failures"] == 0
    assert err[-1] < 0.01 and np.all(err[res.t >= 35.0] < 0.05), err[-1]
    assert np.max(np.abs(res.x[:, TILT])) < np.pi / 2 - 0.3


# --- property: whatever the state, a finite input within the bounds ----------------------------------------

def _state_in_range():
    """States anywhere in the NMPC's validated range STATE_RANGE (each component strictly inside)."""
    parts = []
    for idx, limit in STATE_RANGE.values():
        parts += [(i, st.floats(-0.999 * limit, 0.999 * limit, allow_nan=False)) for i in idx]
    return st.tuples(*[s for _, s in sorted(parts)]).map(np.array)


@pytest.fixture(scope="module")
def short_nmpcs():
    return {b: NMPC(NMPCSettings(horizon=5, backend=b)) for b in BACKENDS}


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(x0=_state_in_range(), t=st.floats(0.0, 60.0))
def test_no_backend_returns_a_non_finite_or_unbounded_input(short_nmpcs, backend, x0, t):
    nmpc = short_nmpcs[backend]
    nmpc.reset()
    for k in range(2):                                # a cold and a warm-started solve
        sol = plan(nmpc, x0, chapter4_reference(), t + k * DT)
        assert np.all(np.isfinite(sol.u)), (sol.status, sol.u)
        assert np.all(sol.u >= LIM.u_min) and np.all(sol.u <= LIM.u_max), sol.u
        assert LIM.thrust_min <= sol.u[0] <= LIM.thrust_max


# --- a solve that never returns -----------------------------------------------------------------------------

def test_a_solve_that_never_returns_is_stopped_by_the_watchdog(monkeypatch):
    """FATROP 1.1.8 can loop forever on far-off-nominal problems; isolated backends run in a child process
    and a call that has not returned after ``solve_timeout`` kills the child and counts as a failure."""
    import os
    from pathlib import Path

    from quadlib.control.nmpc.ocp import OCP
    from quadlib.vehicle.params import InputLimits, QuadParams

    here = str(Path(__file__).parent)                       # the child imports tests/hanging_backend.py
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")])))
    monkeypatch.syspath_prepend(here)
    from hanging_backend import HangingIpopt

    settings = NMPCSettings(horizon=5, backend="ipopt")
    ocp = OCP(settings, QuadParams(), InputLimits())
    backend = HangingIpopt(ocp, settings)
    x0 = chapter4_reference().states(np.array([0.0]))[0]
    p = ocp.parameter_vector(x0, np.zeros(ocp.layout.p_ref.shape))
    for n in (1, 2):                                        # the second call starts a new child, and is stopped too
        result = backend.solve(p, x0, None)
        assert not result.success and "did not return within 2 s (stopped)" in result.detail
        assert backend.stats["timeouts"] == n and backend._remote._proc is None
