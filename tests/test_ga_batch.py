"""The GA's batch cost (:func:`quadlib.tuning.ga.batch_costs`) gives, bit for bit, the numbers of the plain
bisection it replaced: a failing batch split in halves, each half simulated again from t = 0 by the general
closed loop, down to the diverging gain sets alone.  The batches here are drawn so that several gain sets
diverge at different times."""
from __future__ import annotations

import numpy as np
import pytest

from quadlib.control.pd import CascadePD
from quadlib.simulation.closed_loop import run_closed_loop
from quadlib.simulation.scenarios import chapter4_x0
from quadlib.tuning import follower, ga
from quadlib.vehicle.model import SingularityError
from quadlib.vehicle.params import InputLimits, QuadParams
from quadlib.vehicle.reference import chapter4_reference


def bisect(simulate, g):
    """The former algorithm: ``simulate(g) -> (B, 6)`` raising on divergence, halves re-simulated."""
    try:
        with np.errstate(over="raise", invalid="raise"):
            return simulate(g)
    except (SingularityError, FloatingPointError):
        if g.shape[0] == 1:
            return np.full((1, 6), ga.DIVERGED_COST)
        half = g.shape[0] // 2
        return np.vstack([bisect(simulate, g[:half]), bisect(simulate, g[half:])])


def random_gains(config, n, seed):
    lo, hi = np.array(config.lower), np.array(config.upper)
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, lo.size)) ** 0.5


@pytest.mark.parametrize("seed", [1, 2])
def test_leader_batch_costs_equal_the_bisection_over_the_general_closed_loop(seed):
    reference, x0, config = chapter4_reference(), chapter4_x0(), ga.GAConfig(t_final=20.0)
    params, limits = QuadParams(), InputLimits()

    def simulate(g):
        pd = CascadePD(g, reference, config.dt, params, limits)
        s = run_closed_loop(pd, reference, np.broadcast_to(x0, (g.shape[0], 12)).copy(), config.t_final,
                            config.dt, params, record_signals=True).signals
        return ga.ise_isc_terms(tuple(s[n] for n in ga.LEADER_COST_SIGNALS), s["u"], config.dt, config.w1,
                                config.w2, params.hover_thrust)

    g = random_gains(config, 15, seed)
    expected = bisect(simulate, g)
    diverged = (expected == ga.DIVERGED_COST).all(axis=1)
    assert 1 <= diverged.sum() <= 13                   # the case under test: some diverge, some do not
    got = ga.cost_terms(g, reference, x0, config)
    assert np.array_equal(got, expected)
    assert np.array_equal(got[diverged], expected[diverged])


def test_follower_batch_costs_equal_the_bisection():
    case, config = follower.FollowerTuningCase(), follower.FollowerGAConfig(t_final=20.0)
    leader = follower.leader_trajectory(case, config.t_final, config.dt)
    geometry = case.geometry

    def simulate(g):
        s = follower.simulate_pd_followers(g, leader, case.follower_x0, geometry.offsets_array[0], config.dt,
                                           geometry.K_array[0], geometry.yaw_offsets_array[0])
        return ga.ise_isc_terms(tuple(s[n] for n in follower.FOLLOWER_COST_SIGNALS), s["u"], config.dt, config.w1,
                                config.w2, QuadParams().hover_thrust)

    g = random_gains(config, 15, 1)
    expected = bisect(simulate, g)
    assert 1 <= (expected == ga.DIVERGED_COST).all(axis=1).sum() <= 13
    assert np.array_equal(follower.follower_cost_terms(g, leader, case, config), expected)


def test_bisection_groups():
    assert ga.bisection_groups(15, set()) == [(0, 15)]
    # 15 -> [0, 7) + [7, 15); [7, 15) -> [7, 11) + [11, 15); [7, 11) -> [7, 9) + [9, 11); [9, 11) -> 9 | 10
    assert ga.bisection_groups(15, {10}) == [(0, 7), (7, 9), (9, 10), (11, 15)]
    assert ga.bisection_groups(2, {0, 1}) == []


def test_sampled_reference_returns_the_references_own_numbers():
    reference = chapter4_reference()
    sampled = ga.SampledReference(reference)
    for t in (0.0, 0.01, 12.34, 0.01):
        assert np.array_equal(sampled.states(np.float64(t)), reference.states(np.float64(t)))
    t = np.linspace(0, 5, 7)
    assert np.array_equal(sampled.states(t), reference.states(t)) and sampled.yaw is reference.yaw
    with pytest.raises(ValueError, match="states"):
        ga.SampledReference(object())
