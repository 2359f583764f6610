"""The one agent step (quadlib.simulation.agent) shared by the single-vehicle loop and the formation engine, and the
simulation layer's refusals: fault values the actuators cannot produce, runs whose arrays cannot fit in memory."""
from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest

from quadlib.control.nmpc import NMPCSettings
from quadlib.control.pd import CascadePD, PDGains
from quadlib.estimation.ekf import EKF
from quadlib.estimation.noise import NoiseModel
from quadlib.simulation.agent import MEMORY_FRACTION, Trace, memory_limit_bytes
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.simulation.faults import StuckActuator, ThrustLoss
from quadlib.simulation.formation import FormationScenario, recorded_bytes, run_formation
from quadlib.simulation.scenarios import chapter4_x0, run_chapter4_pd
from quadlib.vehicle.model import Input
from quadlib.vehicle.params import InputLimits
from quadlib.vehicle.reference import chapter4_reference


def test_a_formation_leader_flies_exactly_as_a_single_vehicle():
    """Same agent step in both engines: the EKF-based PD leader of a formation, given its own noise stream,
    flies bit for bit as ``run_closed_loop`` with that stream (the followers do not act on the leader)."""
    sc = FormationScenario.thesis("pd", estimator=True, t_final=2.0, seed=5)
    formation = run_formation(sc)
    leader = sc.leader
    single = run_closed_loop(CascadePD(sc.leader_gains, sc.reference, sc.dt, sc.params, sc.limits), sc.reference,
                             np.asarray(leader.x0), sc.t_final, sc.dt, sc.params,
                             estimator=EKF(sc.ekf, sc.params, np.asarray(leader.x0)), noise=sc.noise,
                             rng=np.random.default_rng(sc.seed).spawn(len(sc.agents))[0])
    one = formation.agent_result("L")
    for name in ("x", "u", "x_hat", "P_diag", "z", "x_ref"):
        np.testing.assert_array_equal(getattr(one, name), getattr(single, name), err_msg=name)
    assert one.counters == single.counters


def test_nmpc_followers_read_their_guidance_as_a_reference():
    """NMPC leader and followers are NMPCControllers (one signature); each follower's reference horizon is
    R_i,X(k) of (5.60)-(5.64), recorded, and its predicted first state is its own feedback state."""
    n = 10
    r = run_formation(FormationScenario.thesis("nmpc", t_final=0.5, nmpc=NMPCSettings(horizon=n)))
    assert r.reference_horizons.shape == (10, 3, n + 1, 12) and np.all(np.isfinite(r.reference_horizons))
    np.testing.assert_array_equal(r.reference_horizons[:, 1:, 0], r.x_ref[:-1, 1:])
    np.testing.assert_allclose(r.predictions[:, :, 0], r.x[:-1], atol=1e-6)
    assert np.all(r.solve_success == 1)
    assert all(sum(v for k, v in c.items() if k.startswith("nmpc_status_")) == 10 for c in r.counters.values())


def test_the_formation_reference_covers_only_the_current_horizon():
    from quadlib.formation.geometry import FormationGeometry
    from quadlib.simulation.formation.followers import FollowerGuidance, FormationSlots
    slots = FormationSlots(FormationGeometry(offsets=((-1.0, -1.0),)))
    guidance = FollowerGuidance(None, slots, 0, (1.0, 1.0, 1.0), 0.0, 0.05, rows=11, use_prediction=False,
                                injector=None, x_ref=None, v_ref=None, errors=None)
    with pytest.raises(ValueError, match=r"covers the 11 samples of the current horizon, asked for times of "
                                         r"shape \(\)"):
        guidance.states(0.0)


# --- physically impossible fault values ---------------------------------------------------------------------

@pytest.mark.parametrize("fault, match", [
    (StuckActuator(1.0, "T", value=1e6), r"StuckActuator.value must lie within the actuator's limits \[0.0, 2.1\] N "
                                         r"of input 'T', got 1000000.0"),
    (StuckActuator(1.0, "T", value=-0.5), r"\[0.0, 2.1\] N of input 'T', got -0.5"),
    (StuckActuator(1.0, Input.M_THETA, value=2.5), r"\[-2.0, 2.0\] N m of input 'M_theta', got 2.5"),
])
def test_stuck_values_the_actuator_cannot_produce_are_rejected(fault, match):
    ref = chapter4_reference()
    with pytest.raises(ValueError, match=match):
        run_closed_loop(CascadePD(PDGains.thesis_table_4_3(), ref, 0.01), ref, chapter4_x0(), 2.0, 0.01, faults=fault)
    with pytest.raises(ValueError, match=match.replace("of input", "of input") + r"|agent 'F1'"):
        FormationScenario.thesis("pd", t_final=2.0, faults=(replace(fault, agent="F1"),))


def test_fault_values_are_checked_against_the_run_s_own_limits():
    strong = InputLimits(thrust_max=3.0)
    r = run_chapter4_pd(PDGains.thesis_table_4_3(), 0.3, limits=strong, faults=StuckActuator(0.1, "T", value=2.5))
    np.testing.assert_array_equal(r.u[10:, Input.T], 2.5)
    with pytest.raises(ValueError, match=r"limits \[0.0, 2.1\] N of input 'T' \(agent 'L'\), got 2.5"):
        FormationScenario.thesis("pd", t_final=1.0, faults=(StuckActuator(0.1, "T", value=2.5, agent="L"),))
    ok = FormationScenario.thesis("pd", t_final=1.0, limits=strong,
                                  faults=(StuckActuator(0.1, "T", value=2.5, agent="L"), ThrustLoss(0.2, agent="F1")))
    assert len(ok.faults) == 2


# --- simulation lengths that cannot fit in memory -----------------------------------------------------------

def test_runs_whose_arrays_cannot_fit_in_memory_are_refused_before_allocating():
    limit = memory_limit_bytes()
    assert limit is not None and 0 < limit
    ref = chapter4_reference()
    pd = CascadePD(PDGains.thesis_table_4_3(), ref, 0.01)
    with pytest.raises(ValueError, match=r"a closed loop of t_final=100000000.0 s at dt=0.01 s \(10000000000 control "
                                         r"periods\) would record .* GiB of arrays, more than 50% of this machine"):
        run_closed_loop(pd, ref, chapter4_x0(), 1e8, 0.01)
    batch = np.tile(chapter4_x0(), (100_000, 1))
    gains = np.tile(PDGains.thesis_table_4_3().as_array(), (100_000, 1))
    with pytest.raises(ValueError, match=r"100000 vehicles\) would record"):
        run_closed_loop(CascadePD(gains, ref, 0.01), ref, batch, 1e4, 0.01)
    with pytest.raises(ValueError, match=r"the formation run of 3 agents with t_final=100000000.0 s at dt=0.01 s "
                                         r"\(10000000000 control periods, record_horizons=True\) would record"):
        run_formation(FormationScenario.thesis("pd", t_final=1e8))
    assert MEMORY_FRACTION == 0.5


@pytest.mark.parametrize("controller, estimator", [("pd", True), ("nmpc", False)])
def test_the_memory_estimate_is_what_the_run_keeps(controller, estimator):
    """The formation estimate against the arrays the result holds (+ the NMPC plans NMPCController keeps)."""
    sc = FormationScenario.thesis(controller, estimator=estimator, t_final=0.5,
                                  **({"nmpc": NMPCSettings(horizon=8)} if controller == "nmpc" else {}))
    r = run_formation(sc)
    kept = sum(getattr(r, f.name).nbytes for f in fields(r) if isinstance(getattr(r, f.name), np.ndarray))
    if controller == "nmpc":
        kept += 3 * sc.n_steps * 8 * (9 * 12 + 8 * 4)           # X (N+1, 12) and U (N, 4) per agent and step
    assert abs(recorded_bytes(sc) - kept) < 0.05 * kept
    layout = Trace.layout(100, (), estimator=True, noise=True, commands=True)
    assert Trace.nbytes(layout) == sum(a.nbytes for a in Trace.arrays(layout).values())


def test_single_vehicle_noise_needs_its_generator():
    ref = chapter4_reference()
    with pytest.raises(ValueError, match="rng must be a numpy.random.Generator when a noise model is given"):
        run_closed_loop(CascadePD(PDGains.thesis_table_4_3(), ref, 0.01), ref, chapter4_x0(), 0.1, 0.01,
                        noise=NoiseModel())
