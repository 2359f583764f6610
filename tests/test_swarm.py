"""Beyond the thesis (issue 15): shape schedules flown by the formation engine, collision avoidance between
followers (soft neighbour-distance constraints in the NMPC), leader loss and election."""
from __future__ import annotations

import numpy as np
import pytest

from quadlib.control.nmpc import NMPC, NMPCSettings, NeighbourAvoidance
from quadlib.formation.geometry import FormationGeometry, desired_position
from quadlib.formation.schedule import ShapeSchedule
from quadlib.formation.shapes import FormationShape, diamond, line_abreast, v_shape
from quadlib.simulation.faults import LinkLoss
from quadlib.simulation.formation import AgentSpec, FormationResult, FormationScenario, run_formation
from quadlib.simulation.formation.election import LeaderElection
from quadlib.simulation.formation.swarm import (
    D_MIN,
    LOSS_OFFSETS,
    SWAP_FROM as SIDES,
    SWAP_TO as SWAPPED,
    leader_loss_scenario,
    summary,
    swap_scenario,
)

#: Tolerance [m] below D_MIN allowed in the closed loop (the constraint binds on the one-period-old plans of the
#: neighbours, and the plant's RK4 differs from the NMPC's Euler prediction).
D_MIN_TOLERANCE = 0.02

def _x0(position) -> tuple:
    x = np.zeros(12)
    x[:3] = position
    return tuple(x)


def _scenario(offsets0, controller="pd", t_final=8.0, dt=None, **kw) -> FormationScenario:
    dt = dt or (0.05 if controller == "nmpc" else 0.01)
    followers = tuple(AgentSpec(f"F{j + 1}", _x0(o), controller) for j, o in enumerate(offsets0))
    return FormationScenario(leader=AgentSpec("L", _x0((0.0, 0.0, 0.0)), controller), followers=followers,
                             t_final=t_final, dt=dt, **kw)


# --- 1. the engine flies a schedule -----------------------------------------------------------------------------

@pytest.mark.parametrize("controller", ["pd", "nmpc"])
def test_followers_fly_the_shape_schedule_in_3d(controller):
    """V -> line abreast (climbing 1 m) -> diamond behind a leader on the helix: the recorded references follow
    lambda^d(t) (5.64) and the followers end on the last shape's slots."""
    n = 3
    line = FormationShape("line_up", line_abreast(n, 2.0).offsets_array + [0.0, 0.0, 1.0])
    schedule = ShapeSchedule(((0.0, v_shape(n, 2.0)), (1.0, line, 3.0), (5.0, diamond(n, 2.0), 3.0)))
    sc = _scenario(v_shape(n, 2.0).offsets, controller, t_final=12.0, geometry=FormationGeometry(schedule=schedule))
    r = run_formation(sc)
    assert r.desired_offsets.shape == (len(r.t), n, 3) and r.formation_error.shape[-1] == 4
    np.testing.assert_allclose(r.desired_offsets, schedule.offsets(r.t))
    # PD followers' recorded reference is (5.64) at lambda^d(t_k), about the leader's feedback (= true state)
    if controller == "pd":
        want = np.stack([desired_position(r.x[:, 0], schedule.offsets(r.t)[:, j]) for j in range(n)], axis=1)
        np.testing.assert_allclose(r.x_ref[:-1, 1:, :3], want[:-1], atol=1e-9)
    final = desired_position(r.x[-1, 0], schedule.phase_offsets[-1])
    np.testing.assert_allclose(r.x[-1, 1:, :3], final, atol=0.15)
    # during the shape changes the formation error stays small (the offsets' rates are fed forward)
    # (measured: 0.12 m PD, 0.13 m NMPC; without the feed-forward 1.25 m and 0.61 m)
    assert np.max(np.abs(r.formation_error[r.t > 1.0][..., [0, 1, 3]])) < 0.3
    assert r.min_distance()[0] > 0.9 * schedule.min_separation


def test_a_fixed_3d_shape_runs_without_a_schedule():
    sc = _scenario(diamond(4, 2.0).offsets, geometry=FormationGeometry(offsets=diamond(4, 2.0).offsets), t_final=3.0)
    r = run_formation(sc)
    assert r.desired_offsets is None and r.formation_error.shape == (len(r.t), 4, 4)
    assert np.max(np.abs(r.formation_error[-1][..., :2])) < 0.05


# --- bad input, refused before the run ---------------------------------------------------------------------------

def test_bad_formations_are_refused_before_the_run():
    avoid = NMPCSettings(dt=0.05, horizon=10, rti_qp_solver="piqp", avoidance=NeighbourAvoidance(2, 2.5))
    v = v_shape(2, 2.0)
    with pytest.raises(ValueError, match=r"avoidance.min_distance = 2.5 m is violated by the desired shape itself: "
                                         r"FormationGeometry.offsets\[0\] = \(-1.414, -1.414, 0\) puts follower 0 "
                                         r"2 m from the leader"):
        _scenario(v.offsets, "nmpc", geometry=FormationGeometry(offsets=v.offsets), follower_nmpc=avoid)
    schedule = ShapeSchedule(((0.0, SIDES), (1.0, SWAPPED, 3.0)), min_separation=0.2, assignment="index")
    with pytest.raises(ValueError, match=r"ShapeSchedule.phases\[0\] shape 'sides': offsets\[0\] = \(-2, -2, 0.15\)"
                                         r" puts follower 0 2.83 m from the leader"):
        _scenario(SIDES.offsets, "nmpc", geometry=FormationGeometry(schedule=schedule),
                  follower_nmpc=NMPCSettings(dt=0.05, horizon=10, rti_qp_solver="piqp",
                                             avoidance=NeighbourAvoidance(2, 3.0)))
    with pytest.raises(ValueError, match=r"during the transition from phases\[0\] 'sides' to phases\[1\] 'swapped' "
                                         r".* followers 0 and 1 come 0.3 m apart at t = 2.5 s, closer than "
                                         r"min_separation = 1 m"):
        ShapeSchedule(((0.0, SIDES), (1.0, SWAPPED, 3.0)), min_separation=1.0, assignment="index")
    with pytest.raises(ValueError, match=r"its transition t = 1..4 s overlaps phases\[2\]"):
        ShapeSchedule(((0.0, SIDES), (1.0, SWAPPED, 3.0), (3.0, SIDES)), min_separation=0.2, assignment="index")
    with pytest.raises(ValueError, match=r"needs every follower on NMPC, but \['F1', 'F2'\] are not"):
        _scenario(v_shape(2).offsets, "pd", geometry=FormationGeometry(offsets=v_shape(2).offsets),
                  follower_nmpc=avoid)
    with pytest.raises(ValueError, match=r"avoidance needs a QP solver that handles path constraints: with "
                                         r"backend='rti', rti_qp_solver must be one of .*got 'riccati'"):
        NMPCSettings(avoidance=NeighbourAvoidance(2, 1.0))
    with pytest.raises(ValueError, match=r"NeighbourAvoidance.min_distance must be > 0, got 0.0"):
        NeighbourAvoidance(2, 0.0)
    with pytest.raises(ValueError, match=r"LeaderElection.rule must be one of \('lowest_index', 'closest'\), "
                                         r"got 'oldest'"):
        LeaderElection("oldest")


# --- 2. collision avoidance -------------------------------------------------------------------------------------

def test_soft_neighbour_constraint_in_the_nlp():
    """One NLP (IPOPT): a vehicle flying at 1.5 m/s along x, 0.1 m to the side of a static neighbour, passes it at
    >= d_min when the neighbour is active and 0.1 m away when it is switched off; a neighbour ON the vehicle (the
    hard problem infeasible) still gives a solution, through the slacks."""
    N = 30
    nmpc = NMPC(NMPCSettings(dt=0.05, horizon=N, backend="ipopt", avoidance=NeighbourAvoidance(2, D_MIN)))
    lay = nmpc.layout
    assert lay.neighbours == 2 and lay.s.shape == (N, 4) and lay.g_dist.shape == (N, 2)
    assert lay.n_p == 12 * (N + 2) + 3 * 2 * N + 2
    x0, x_ref = np.zeros(12), np.zeros((N + 1, 12))
    x0[[0, 1, 3]] = -1.5, 0.1, 1.5
    x_ref[:, [0, 1, 3]] = np.column_stack([-1.5 + 1.5 * 0.05 * np.arange(N + 1), np.full(N + 1, 0.1),
                                           np.full(N + 1, 1.5)])
    q = np.zeros((1, N + 1, 3))                                # the neighbour hovers at the origin

    def closest(sol):
        return np.min(np.linalg.norm(sol.X[1:, :3] - q[0, 1:], axis=-1))

    free = nmpc.solve(x0, x_ref, (q, np.array([False])))
    nmpc.reset()
    assert free.success and np.allclose(free.X, nmpc.solve(x0, x_ref).X, atol=1e-6)   # inactive = no neighbour
    assert closest(free) < 0.2
    nmpc.reset()
    sol = nmpc.solve(x0, x_ref, (q, np.array([True])))
    assert sol.success and closest(sol) >= D_MIN - 1e-6
    assert np.max(nmpc.iterate.w[lay.s_dist]) < 1e-6          # feasible: the slacks stay at zero
    nmpc.reset()
    q[0] = x0[:3]
    stuck = nmpc.solve(x0, x_ref, (q, np.array([True])))
    assert stuck.success and np.all(np.isfinite(stuck.X)) and np.max(nmpc.iterate.w[lay.s_dist]) > 0.0
    with pytest.raises(ValueError, match=r"neighbours must be \(positions \(M, N\+1, 3\) = \(M, 31, 3\)"):
        nmpc.ocp.parameter_vector(x0, x_ref, (np.zeros((3, N + 1, 3)), np.ones(3, bool)))


def test_the_swap_collides_without_avoidance_and_keeps_d_min_with_it():
    plain, avoiding = run_formation(swap_scenario(False)), run_formation(swap_scenario(True))
    d_plain = plain.distances[:, 1, 2]
    assert d_plain.min() < 0.5 * D_MIN                       # the desired paths pass 0.3 m apart
    assert avoiding.min_distance()[0] >= D_MIN - D_MIN_TOLERANCE
    assert avoiding.min_distance_series().shape == avoiding.t.shape
    for r in (plain, avoiding):                              # both complete the swap
        np.testing.assert_allclose(r.x[-1, 1:, :3], np.array(SWAPPED.offsets), atol=0.1)
        assert r.counters["F1"]["nmpc_failures"] == r.counters["F2"]["nmpc_failures"] == 0
    row = summary("swap", avoiding, D_MIN)
    assert row["min_distance_m"] == avoiding.min_distance()[0] and row["min_distance_pair"] == ["F1", "F2"]


# --- 3. leader loss ----------------------------------------------------------------------------------------------

OFFSETS_3 = LOSS_OFFSETS


@pytest.mark.parametrize("rule, elected", [("lowest_index", "F1"), ("closest", "F2")])
def test_a_failed_leader_is_replaced_and_the_formation_reforms(rule, elected, tmp_path):
    sc = leader_loss_scenario("failure", rule)
    r = run_formation(sc)
    assert r.elections == [{"t": pytest.approx(3.25), "lost": "L", "elected": elected, "cause": "leader failure"}]
    a = r.index(elected)
    assert np.all(r.leader_index[r.t < 3.25 - 1e-9] == 0) and np.all(r.leader_index[r.t >= 3.25 - 1e-9] == a)
    lam = np.asarray(OFFSETS_3)
    for j in range(3):
        if j + 1 == a:
            continue
        np.testing.assert_allclose(r.x[-1, j + 1, :3] - r.x[-1, a, :3], lam[j] - lam[a - 1], atol=0.05)
    # the new leader took over the mission reference translated by its slot at the election (psi_ref = 0)
    np.testing.assert_allclose(r.x[-1, a, :3], sc.reference.states(r.t[-1])[:3] + lam[a - 1], atol=0.1)
    assert r.x[-1, 0, 2] < -10.0                             # the old leader fell
    loaded = FormationResult.load(r.save(tmp_path / "run.npz"))
    assert loaded.elections == r.elections and np.array_equal(loaded.leader_index, r.leader_index)


def test_a_lost_leader_link_elects_a_new_leader_for_the_nmpc_formation():
    nmpc = NMPCSettings(dt=0.05, horizon=20)
    r = run_formation(leader_loss_scenario("link"))
    assert [(e["elected"], e["cause"]) for e in r.elections] == [("F1", "link loss")]
    assert r.elections[0]["t"] == pytest.approx(3.25)
    lam = np.asarray(OFFSETS_3)
    for j in (1, 2):
        np.testing.assert_allclose(r.x[-1, j + 1, :3] - r.x[-1, 1, :3], lam[j] - lam[0], atol=0.1)
    # a link lost for less than the timeout is not a leader loss
    short = run_formation(_scenario(OFFSETS_3, "nmpc", geometry=FormationGeometry(offsets=OFFSETS_3), t_final=5.0,
                                    nmpc=nmpc, faults=(LinkLoss(1.0, start=3.0, duration=0.2),),
                                    election=LeaderElection(), record_horizons=False))
    assert short.elections == [] and np.all(short.leader_index == 0)
