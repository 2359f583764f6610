"""Repeated leader elections (issue 15): every lost leader -- the original one or an elected follower -- is
replaced by the rule, the formation re-forms around the newest leader, the case of no healthy candidate, and the
fault flags of the original leader's links after an election."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from quadlib.formation.geometry import FormationGeometry, desired_position
from quadlib.simulation.faults import ThrustLoss
from quadlib.simulation.formation import AgentSpec, FormationScenario, run_formation
from quadlib.simulation.formation.election import NO_CANDIDATE_COUNTER, LeaderElection, lost_leaders
from quadlib.simulation.formation.swarm import LOSS_OFFSETS, leader_loss_scenario

LAM = np.asarray(LOSS_OFFSETS)
DT_PD = 0.01


def _k(t: float, dt: float = DT_PD) -> int:
    return int(round(t / dt))


# rule, the follower elected first (it fails at 6 s), the one elected second, the one left following
@pytest.mark.parametrize("rule, first, second, left", [("lowest_index", "F1", "F2", "F3"),
                                                       ("closest", "F2", "F3", "F1")])
def test_two_successive_losses_give_two_elections_and_the_formation_reforms_around_the_second(
        rule, first, second, left):
    """L loses its thrust at 3 s, the follower elected then loses its own at 6 s: two elections by the same rule
    ('closest': F3 is the closest to F2), leader_index switches twice, the remaining follower re-forms around the
    second new leader, and the lost leaders have no slot any more."""
    sc = leader_loss_scenario("failure", rule, t_final=12.0, then_fails=(first, 6.0))
    r = run_formation(sc)
    assert r.elections == [
        {"t": pytest.approx(3.25), "lost": "L", "elected": first, "cause": "leader failure"},
        {"t": pytest.approx(6.25), "lost": first, "elected": second, "cause": "leader failure"}]
    a1, a2, f = r.index(first), r.index(second), r.index(left)
    k1, k2 = _k(3.25), _k(6.25)
    assert np.all(r.leader_index[:k1] == 0) and np.all(r.leader_index[k1:k2] == a1)
    assert np.all(r.leader_index[k2:] == a2)
    # the second leader took over its slot relative to the first elected leader's reference (no jump)
    want = desired_position(r.x_ref[k2, a1], LAM[a2 - 1] - LAM[a1 - 1])
    np.testing.assert_allclose(r.x_ref[k2, a2, :2], want[:2], atol=1e-9)
    assert np.all(np.isfinite(r.x_ref))                      # the lost elected leader records its reference too
    # the follower left re-forms around the second new leader (planar; the climb is thrust-limited)
    j = f - 1
    np.testing.assert_allclose(r.x[-1, f, :2] - r.x[-1, a2, :2], LAM[j, :2] - LAM[a2 - 1, :2], atol=0.05)
    planar = np.linalg.norm(r.formation_error[:, j, :2], axis=-1)        # about the leader of each sample
    assert planar[k2:].max() < 0.05
    assert np.linalg.norm(r.x[-1, f] - r.x[-1, a1]) > 50.0               # the first elected leader fell
    # a leader has no slot, nor has a lost one: NaN desired offsets and formation errors from its election on
    lost = lost_leaders(r.leader_index, r.n_agents)
    assert lost[k2:, a1].all() and not lost[:k2, a1].any() and lost[k1:, 0].all()
    assert np.all(np.isnan(r.desired_offsets[k1:, a1 - 1])) and np.all(np.isfinite(r.desired_offsets[:k1, a1 - 1]))
    assert np.all(np.isnan(r.formation_error[k1:, a1 - 1])) and np.all(np.isfinite(r.formation_error[:k1]))
    assert all(c[NO_CANDIDATE_COUNTER] == 0 for c in r.counters.values())


def _two_followers(faults, t_final: float, n_followers: int = 2) -> FormationScenario:
    followers = tuple(AgentSpec(f"F{j + 1}", tuple(np.r_[LAM[j], np.zeros(9)]), "pd") for j in range(n_followers))
    return FormationScenario(leader=AgentSpec("L", tuple(np.zeros(12)), "pd"), followers=followers,
                             geometry=FormationGeometry(offsets=LOSS_OFFSETS[:n_followers]), t_final=t_final,
                             dt=DT_PD, faults=faults, election=LeaderElection())


def test_no_healthy_candidate_means_no_election_counted_logged_and_retried(caplog):
    """F1 (elected at 3.25 s) fails at 5 s while F2 has a thrust fault until 6 s: from its loss at 5.25 s until
    F2 is healthy again nobody is elected (76 periods counted, one warning), then F2 is elected."""
    faults = (ThrustLoss(start=3.0, fraction=1.0, agent="L"), ThrustLoss(start=5.0, fraction=1.0, agent="F1"),
              ThrustLoss(start=4.5, duration=1.5, fraction=0.2, agent="F2"))
    with caplog.at_level(logging.WARNING, logger="quadlib.simulation.formation.election"):
        r = run_formation(_two_followers(faults, 7.0))
    assert [(e["lost"], e["elected"]) for e in r.elections] == [("L", "F1"), ("F1", "F2")]
    assert r.elections[1]["t"] == pytest.approx(6.01)        # after period k = 600 (t = 6.0), F2 healthy again
    assert r.counters["F1"][NO_CANDIDATE_COUNTER] == 600 - _k(5.24) and r.counters["L"][NO_CANDIDATE_COUNTER] == 0
    assert np.all(r.leader_index[_k(3.25):_k(6.01)] == 1) and np.all(r.leader_index[_k(6.01):] == 2)
    warnings = [m for m in caplog.messages if "no healthy follower left" in m]
    assert len(warnings) == 1 and "F1" in warnings[0]


def test_the_last_leader_lost_with_nobody_left_stays_the_leader():
    """One follower: once the elected F1 fails too there is no candidate until the end; the run completes."""
    faults = (ThrustLoss(start=3.0, fraction=1.0, agent="L"), ThrustLoss(start=5.0, fraction=1.0, agent="F1"))
    r = run_formation(_two_followers(faults, 6.0, n_followers=1))
    assert [e["elected"] for e in r.elections] == ["F1"]
    assert np.all(r.leader_index[_k(3.25):] == 1)
    # lost from period k = 524 (0.25 s of failure) to the last period k = 599
    assert r.counters["F1"][NO_CANDIDATE_COUNTER] == 600 - 524


def test_link_loss_flags_end_with_the_original_leaders_links_and_an_elected_nmpc_leader_is_replaced():
    """The original leader's links are lost from 3 s (LinkLoss p = 1, every follower): F1 is elected at 3.25 s,
    the link-loss flags stop there (nobody listens to L any more) and count exactly the lost broadcasts; the
    elected F1's new links are not hit.  F1 (an NMPC leader) then loses its thrust at 4.5 s: F2 is elected."""
    r = run_formation(leader_loss_scenario("link", t_final=6.0, then_fails=("F1", 4.5)))
    k3, k_e = _k(3.0, 0.05), _k(3.25, 0.05)
    flags = r.fault_flags["link_loss"]
    assert np.all(flags[k3:k_e, 1:]) and not np.any(flags[:k3]) and not np.any(flags[k_e:])
    for name in ("F1", "F2", "F3"):
        assert r.counters[name]["fault_link_loss_steps"] == flags[:, r.index(name)].sum() == k_e - k3
    assert [(e["lost"], e["elected"], e["cause"]) for e in r.elections] == [
        ("L", "F1", "link loss"), ("F1", "F2", "leader failure")]
    assert r.elections[0]["t"] == pytest.approx(3.25) and r.elections[1]["t"] == pytest.approx(4.75)
    # the thrust loss is the elected leader's own failure: flagged to the end
    assert np.all(r.fault_flags["thrust_loss"][_k(4.5, 0.05):, 1]) and r.fault_active[-1, 1]
    assert not r.fault_active[-1, 2:].any()


def test_a_second_failure_of_the_loss_scenario_is_validated():
    with pytest.raises(ValueError, match=r"then_fails must be None or \(agent name, time \[s\]\), got 'F1'"):
        leader_loss_scenario(then_fails="F1")
    with pytest.raises(ValueError, match=r"ThrustLoss.agent must be one of \['L', 'F1', 'F2', 'F3'\], got 'F9'"):
        leader_loss_scenario(then_fails=("F9", 6.0))
